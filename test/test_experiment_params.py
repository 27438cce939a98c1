# SPDX-License-Identifier: BSD-3-Clause
"""The experiment's parameters: one description of the robot reaches both nodes."""

import pytest

from impact_qp.core.errors import ConfigurationError
from impact_qp.experiment import BRIDGE, CONTROLLER, build_parameters


@pytest.mark.parametrize('side', ['controller', 'bridge'])
def test_contact_frame_and_offset_given_once_reach_both_nodes(side):
    given = {'contact_frame': 'wrist_3_link', 'contact_offset': [0.0, 0.0, 0.1]}
    params = build_parameters('feasibility', 'impact-aware', **{side: given})
    for node in (CONTROLLER, BRIDGE):
        assert params[node]['contact_frame'] == 'wrist_3_link', node
        assert params[node]['contact_offset'] == [0.0, 0.0, 0.1], node


def test_params_file_for_one_node_reaches_the_other(tmp_path):
    path = tmp_path / 'arm.yaml'
    path.write_text(f'{CONTROLLER}:\n  ros__parameters:\n    contact_frame: wrist_3_link\n')
    params = build_parameters('stabilization', 'impact-aware', params_file=str(path))
    assert params[BRIDGE]['contact_frame'] == 'wrist_3_link'


def test_two_different_descriptions_are_refused():
    with pytest.raises(ConfigurationError, match='contact_frame differs'):
        build_parameters('feasibility', 'impact-aware',
                         controller={'contact_frame': 'tool0'},
                         bridge={'contact_frame': 'wrist_3_link'})
