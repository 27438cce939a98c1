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


def test_the_experiment_options_give_the_description_to_both_nodes():
    description = {'contact_frame': 'tool0', 'contact_offset': [0.02, 0.0, 0.0],
                   'tool_axis': [1.0, 0.0, 0.0], 'gravity': [0.0, -9.81, 0.0],
                   'torque_limit': [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]}
    params = build_parameters('stabilization', 'impact-aware', robot_description=description,
                              q0=[0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0])
    for node in (CONTROLLER, BRIDGE):
        for name, value in description.items():
            assert params[node][name] == value, (node, name)
    assert params[BRIDGE]['q0'] == [0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0]
    assert 'q0' not in params[CONTROLLER]
    # An option and a different -b value for the same parameter: refused, not one silently kept.
    with pytest.raises(ConfigurationError, match='tool_axis differs'):
        build_parameters('stabilization', 'impact-aware', robot_description=description,
                         bridge={'tool_axis': [0.0, 0.0, 1.0]})
    with pytest.raises(ConfigurationError, match='not a robot description parameter'):
        build_parameters('stabilization', 'impact-aware', robot_description={'seed': 3})


@pytest.mark.parametrize('side', ['controller', 'bridge'])
def test_the_wall_normal_given_for_one_node_reaches_the_other(side):
    params = build_parameters('feasibility', 'impact-aware',
                              **{side: {'wall_normal': [0.0, -1.0, 0.0]}})
    assert params[CONTROLLER]['wall_normal'] == params[BRIDGE]['wall_normal'] == [0.0, -1.0, 0.0]
    with pytest.raises(ConfigurationError, match='wall_normal differs'):
        build_parameters('feasibility', 'impact-aware', controller={'wall_normal': [0, -1, 0]},
                         bridge={'wall_normal': [-1, 0, 0]})
