# SPDX-License-Identifier: BSD-3-Clause
"""Any arm a user brings: a URDF unlike example-robot-data's runs with nothing edited by hand.

The URDF (test/foreign_urdf.py) has a root link rotated for a y-up world, relative mesh paths,
effort 0 on every joint and a tool facing +x of a frame without an inertial. It is run from
another folder, with its description given once on the command line.
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import foreign_urdf as F
import numpy as np
import pinocchio as pin
import pytest

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController
from impact_qp.core.errors import ConfigurationError
from impact_qp.core.robot_model import RobotModel
from impact_qp.core.robots import mount_warning, resolve_robot
from impact_qp.summary import BOUND_TOLERANCE
from sim_bridge.world import SimWorld, WorldConfig

DESCRIPTION = dict(contact_frame=F.TOOL_FRAME, contact_offset=F.CONTACT_OFFSET,
                   tool_axis=F.TOOL_AXIS, gravity=F.Y_UP_GRAVITY)


@pytest.fixture(scope='module')
def urdf(tmp_path_factory):
    return F.write_foreign_ur5(tmp_path_factory.mktemp('lab_arm'))


def _world(urdf, **extra):
    opts = dict(robot=str(urdf), q0=F.UR5_Q0, torque_limit=F.UR5_TORQUE, wall_distance=0.1,
                **DESCRIPTION)
    opts.update(extra)
    return SimWorld(WorldConfig(**opts))


def test_a_rotated_base_is_named_with_the_gravity_to_give(urdf):
    spec = resolve_robot(str(urdf), F.TOOL_FRAME)
    message = mount_warning(spec)
    assert message is not None
    assert "'base_link'" in message and 'world_joint' in message
    assert 'gravity:=[0.0, -9.81, 0.0]' in message
    # Given explicitly, gravity silences it; an unrotated base never warns.
    assert mount_warning(resolve_robot(str(urdf), F.TOOL_FRAME,
                                       gravity=F.Y_UP_GRAVITY)) is None
    assert mount_warning(resolve_robot('ur5')) is None
    # Both nodes say it at start-up.
    ctl = ImpactController(ControllerConfig(robot=str(urdf), contact_frame=F.TOOL_FRAME,
                                            torque_limit=F.UR5_TORQUE, link_clearance=False))
    assert any('gravity:=[0.0, -9.81, 0.0]' in w for w in ctl.warnings)
    world = _world(urdf, gravity=True)
    try:
        assert any('gravity:=[0.0, -9.81, 0.0]' in w for w in world.warnings)
    finally:
        world.close()


def test_effort_0_is_reported_the_same_way_by_both_nodes(urdf):
    expected = 'no torque limit in the URDF for joint(s) shoulder_pan_joint'
    with pytest.raises(ConfigurationError, match='give torque_limit') as ctl_error:
        ImpactController(ControllerConfig(robot=str(urdf), **DESCRIPTION))
    with pytest.raises(ConfigurationError, match='give torque_limit') as sim_error:
        _world(urdf, torque_limit=None)
    assert expected in str(ctl_error.value) and expected in str(sim_error.value)
    # An override above a limit the URDF gives is refused by both (UR5 says 150 Nm).
    with pytest.raises(ConfigurationError, match=r'above the URDF limit 150 Nm'):
        ImpactController(ControllerConfig(robot='ur5', torque_limit=[1e3] * 6))
    with pytest.raises(ConfigurationError, match=r'above the URDF limit 150 Nm'):
        SimWorld(WorldConfig(robot='ur5', torque_limit=[1e3] * 6))


def test_the_simulated_arm_is_the_model_and_the_tip_faces_the_tool_axis(urdf):
    model = RobotModel.from_name(str(urdf), **DESCRIPTION)
    world = _world(urdf)
    try:
        q = np.array(F.UR5_Q0)
        world.set_state(q, np.zeros(6))
        st = model.update(q, np.zeros(6))
        # The contact point and its Jacobian agree (pybullet's tip vs Pinocchio's frame).
        assert np.linalg.norm(world.contact_point() - st.p) < 1e-6
        assert np.abs(world.contact_jacobian(q) - st.J).max() < 1e-6
        # The tip's axis is the tool axis mapped to the world, and it faces the wall.
        assert np.linalg.norm(world.tool_axis_world() - st.R @ np.array(F.TOOL_AXIS)) < 1e-6
        assert world.tool_facing_angle() < 1.0
        assert not any('tool axis points' in w for w in world.warnings)
        # No hidden kilogram: the frame without an inertial is massless in pybullet too, and
        # the simulated mass matrix is the model's (the 1 g tip aside).
        p, body = world._p, world.robot
        masses = {p.getJointInfo(body, j)[12].decode(): p.getDynamicsInfo(body, j)[0]
                  for j in range(p.getNumJoints(body))}
        assert masses[F.TOOL_FRAME] == 0.0
        assert np.abs(world.mass_matrix(q) - st.M).max() < 2e-3
        # Gravity is along the root's -y in both.
        g_model = pin.computeGeneralizedGravity(model.model, model.data, q)
        assert np.abs(world.gravity_torques(q) - g_model).max() < 0.05
        assert np.abs(g_model).max() > 10.0
    finally:
        world.close()


def test_a_tool_axis_away_from_the_wall_is_named(urdf):
    world = _world(urdf, tool_axis=[0.0, 0.0, 1.0], contact_offset=[0.0, 0.0, 0.02])
    try:
        assert world.tool_facing_angle() > 60.0
        assert any('tool axis points' in w and 'set tool_axis' in w for w in world.warnings)
    finally:
        world.close()


def test_the_foreign_arm_hits_the_wall_and_holds_the_force(urdf, tmp_path):
    elsewhere = tmp_path / 'elsewhere'
    elsewhere.mkdir()
    out = tmp_path / 'run'
    cmd = [sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario', 'stabilization',
           '--robot', str(urdf), '--contact-frame', F.TOOL_FRAME,
           '--contact-offset', *map(str, F.CONTACT_OFFSET), '--tool-axis',
           *map(str, F.TOOL_AXIS), '--gravity', *map(str, F.Y_UP_GRAVITY),
           '--torque-limit', *map(str, F.UR5_TORQUE), '--q0', *map(str, F.UR5_Q0),
           '--duration', '3.0', '--seed', '0', '--out', str(out), '--no-plots', '--quiet']
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(Path(__file__).resolve().parents[1])] + sys.path))
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=elsewhere,
                          env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['outcome'] == 'ok'
    assert summary['impacts'][0]['tip_impact']
    assert summary['other_link_impacts'] == 0
    assert summary['qp_failures'] == 0
    print(f'foreign arm: ratio {summary["max_impulsive_torque_ratio"]:.4f}, '
          f'{summary["post_impact_force_mean_N"]:.4f} N, first contact '
          f'{summary["first_contact_velocity_mps"]:.4f} m/s (closed form '
          f'{summary["closed_form_max_normal_velocity_controller_mps"]:.4f})')
    assert summary['max_impulsive_torque_ratio'] <= BOUND_TOLERANCE
    assert abs(summary['post_impact_force_mean_N'] - 57.0) <= 0.01
    # The first contact is the closed form of (19)-(20) from the controller's model, with the
    # robust default's c_max and bound.
    v = summary['first_contact_velocity_mps']
    v_max = summary['closed_form_max_normal_velocity_controller_mps']
    assert abs(v - v_max) <= 0.001 * v_max     # the docs' 0.1 %
    for log in ('sim_bridge.log', 'controller.log'):
        text = (out / 'logs' / log).read_text()
        assert 'is rotated in the world' not in text
        assert 'tool axis points' not in text
