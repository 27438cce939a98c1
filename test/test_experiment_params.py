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


class _Started(Exception):
    """Raised where the experiment would start its processes, with their environment."""


def test_an_experiment_runs_on_a_leased_domain_no_other_run_holds(tmp_path, monkeypatch):
    """Without --domain-id, a domain no other run on this host holds, released at the end (a
    random one once fell on a concurrent test run's domain: the controller answered that run's
    states and the arm hit the wall at 0.71 m/s); with it, the one given."""
    import fcntl
    import os

    from impact_qp import experiment as E
    from impact_qp.study.engine import DOMAIN_LOCK_DIR, ROS_DOMAINS
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        monkeypatch.setenv(name, os.environ.get(name, ''))   # the run sets both: restored

    class Processes:
        def __init__(self, log_dir, env):
            raise _Started(env['ROS_DOMAIN_ID'])
    monkeypatch.setattr(E, 'Processes', Processes)

    def lock(domain):
        fh = open(os.path.join(DOMAIN_LOCK_DIR, f'{domain}.lock'), 'w')
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            fh.close()
            return None
        return fh
    os.makedirs(DOMAIN_LOCK_DIR, exist_ok=True)
    held = [fh for fh in (lock(d) for d in ROS_DOMAINS) if fh is not None]
    try:
        assert held, 'every domain is held by other runs'
        free = int(os.path.basename(held[0].name).split('.')[0])
        held.pop(0).close()            # the one domain left free by this test
        with pytest.raises(_Started) as started:
            E.run_experiment('stabilization', 'impact-aware', str(tmp_path), check=False,
                             quiet=True)
        assert int(str(started.value)) == free
        again = lock(free)             # released when the run ended
        assert again is not None
        again.close()
        with pytest.raises(_Started) as started:
            E.run_experiment('stabilization', 'impact-aware', str(tmp_path), check=False,
                             quiet=True, domain_id=free + 1000)
        assert int(str(started.value)) == free + 1000
    finally:
        for fh in held:
            fh.close()
