# SPDX-License-Identifier: BSD-3-Clause
"""When the controller moves its inputs to a new DDS participant (docs/reliability.md)."""

import pytest

from impact_qp.nodes.controller import (INTAKE_DISCOVERY_GRACE_S, INTAKE_REBUILD_PERIOD_S,
                                        intake_rebuild_due)

LIMIT = 1.0     # the stale-state limit [s]


@pytest.mark.parametrize('silent, age, writers, due', [
    (0.5, 10.0, 1, False),                               # states come: never
    (1.5, INTAKE_REBUILD_PERIOD_S - 0.1, 1, False),      # deaf, but rebuilt just now
    (1.5, INTAKE_REBUILD_PERIOD_S, 1, True),             # deaf to a matched writer: rebuild
    (1.5, INTAKE_REBUILD_PERIOD_S, 0, False),            # still discovering: let it finish
    (1.5, INTAKE_DISCOVERY_GRACE_S - 0.1, 0, False),
    (1.5, INTAKE_DISCOVERY_GRACE_S, 0, True),            # nothing found for that long
])
def test_a_participant_still_discovering_is_not_rebuilt(silent, age, writers, due):
    assert intake_rebuild_due(silent, LIMIT, age, writers) is due
    assert INTAKE_REBUILD_PERIOD_S < INTAKE_DISCOVERY_GRACE_S
