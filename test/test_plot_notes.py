# SPDX-License-Identifier: BSD-3-Clause
"""The figures' notes count fallbacks as the summary does: the controller's fallback steps, and
apart from them the node's fallback commands outside the control steps (its watchdog's
stale_state at the end of a run), never as skipped messages."""

import json
from types import SimpleNamespace

import numpy as np

from impact_qp.plot.figures import _notes
from impact_qp.plot.series import _Collector, BagData


def _data(status, reduced, fallbacks):
    return BagData(joints=[], js_t=np.zeros(0), js_effort=np.zeros((0, 0)),
                   wrench_t=np.zeros(0), wrench_force=np.zeros((0, 3)), status=status,
                   status_reduced=reduced, impacts=[{'t_s': 1.0}], skipped={},
                   wall_normal=None, counts={}, fallbacks=fallbacks)


def test_watchdog_fallbacks_are_named_apart_from_the_fallback_steps():
    collector = _Collector()
    texts = [json.dumps({'t': 0.0, 'status': 'ok', 'counters': {'fallback_steps': 0}})]
    texts += [json.dumps({'status': 'fallback:stale_state', 'counters': {}})] * 31
    texts += ['not json']
    for text in texts:
        collector.add('/impact_qp_controller/status', SimpleNamespace(data=text))
    assert collector.fallbacks == {'stale_state': 31}
    assert collector.status.reduced == 32          # 31 fallbacks and the unreadable one
    data = _data(collector.status.records(), collector.status.reduced, collector.fallbacks)
    assert _notes(data) == ['31 stale_state fallback commands (not control steps)',
                            '1 unreadable status msgs skipped']
    # Fallback steps of the controller (a failed QP) are the summary's fallback_steps.
    steps = [{'t': 0.0, 'status': 'ok', 'counters': {'fallback_steps': 0}},
             {'t': 0.5, 'status': 'fallback:qp', 'counters': {'fallback_steps': 4}}]
    assert _notes(_data(steps, 0, {})) == ['4 fallback steps']
