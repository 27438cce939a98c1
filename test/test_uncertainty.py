# SPDX-License-Identifier: BSD-3-Clause
"""The simulator-side errors of sim_bridge.uncertainty: each drawn value really changes the
simulated world (pybullet's dynamics info, the wall's pose, the sensors' statistics, the torque
the arm gets), and bad values are refused with the parameter's name."""

import math

import numpy as np
import pytest

from impact_qp.core.errors import ConfigurationError
from sim_bridge.uncertainty import scaled_com_urdf_text, tilted_normal
from sim_bridge.world import SimWorld, WorldConfig


def _dynamics(world, link):
    return world._p.getDynamicsInfo(world.robot, link, physicsClientId=world._cid)


def test_link_mass_inertia_and_com_errors_are_in_pybullets_dynamics():
    with SimWorld(WorldConfig()) as nominal, SimWorld(WorldConfig(
            link_mass_error=0.1, link_inertia_error=-0.2, link_com_error=0.5)) as wrong:
        checked = 0
        for link in range(nominal._p.getNumJoints(nominal.robot,
                                                  physicsClientId=nominal._cid)):
            a, b = _dynamics(nominal, link), _dynamics(wrong, link)
            if a[0] <= 0:
                continue
            assert b[0] == pytest.approx(1.1 * a[0], rel=1e-9)
            assert np.allclose(b[2], 0.8 * np.asarray(a[2]), rtol=1e-9)
            assert np.allclose(b[3], 1.5 * np.asarray(a[3]), rtol=1e-9, atol=1e-12)
            checked += np.linalg.norm(a[3]) > 1e-6
        assert checked >= 2      # links whose CoM is off their origin
        q = nominal.q0
        # pybullet's own mass matrix moved with them
        assert not np.allclose(nominal.mass_matrix(q), wrong.mass_matrix(q), rtol=1e-3)


def test_com_error_scales_inertial_origins_only():
    text = ('<robot name="r"><link name="a"><inertial><origin xyz="0 0.1 -0.2" rpy="0 0 1"/>'
            '<mass value="1"/></inertial><visual><origin xyz="1 1 1"/></visual></link></robot>')
    out = scaled_com_urdf_text(text, 2.0)
    assert 'xyz="0.0 0.2 -0.4"' in out and 'rpy="0 0 1"' in out and 'xyz="1 1 1"' in out


def test_wall_tilt_turns_the_wall_face_and_not_the_controllers_normal():
    with SimWorld(WorldConfig(wall_tilt_deg=4.0, wall_tilt_azimuth_deg=90.0,
                              wall_distance=0.1)) as world:
        nominal = np.array([-1.0, 0.0, 0.0])
        angle = math.degrees(math.acos(float(world.n_vec @ nominal)))
        assert angle == pytest.approx(4.0, abs=1e-9)
        assert np.allclose(world.wall_normal_nominal, nominal)
        # the box's face normal (its local +x axis) is the tilted normal
        _pos, quat = world._p.getBasePositionAndOrientation(world.wall,
                                                            physicsClientId=world._cid)
        R = np.array(world._p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        assert np.allclose(R[:, 0], world.n_vec, atol=1e-9)
    n = tilted_normal([-1.0, 0.0, 0.0], 10.0, 0.0)
    assert n[2] == pytest.approx(math.sin(math.radians(10.0)))   # azimuth 0: towards +z


def test_compliant_wall_has_pybullets_contact_stiffness_and_damping():
    with SimWorld(WorldConfig(wall_stiffness=2e5, wall_damping=3e3)) as world:
        info = world._p.getDynamicsInfo(world.wall, -1, physicsClientId=world._cid)
        # (..., contactDamping, contactStiffness, bodyType, collisionMargin)
        assert info[9] == pytest.approx(2e5) and info[8] == pytest.approx(3e3)
    with pytest.raises(ConfigurationError, match='wall_stiffness and wall_damping'):
        WorldConfig(wall_stiffness=1e5).validate()


def test_wrench_noise_and_bias_have_the_configured_statistics():
    with SimWorld(WorldConfig(wrench_noise_std=2.0, wrench_bias=3.0, wall_distance=0.3,
                              noise_seed=7)) as world:
        forces = []
        for _ in range(2000):
            world.step(world.gravity_torques(world.true_state()[0]), 1)
            first, _ = world.contact_wrench()
            again, _ = world.contact_wrench()
            assert np.array_equal(first, again)        # one reading per state
            forces.append(first)
            exact, _ = world.contact_wrench(last_physics_step=True)
            assert not exact.any()                      # no contact: the truth is zero
        forces = np.array(forces)
        assert np.allclose(forces.mean(axis=0), 3.0 * world.wall_normal_nominal, atol=0.15)
        assert np.allclose(forces.std(axis=0), 2.0, rtol=0.06)


def test_joint_noise_has_the_configured_statistics_and_is_reproducible():
    def readings(seed):
        with SimWorld(WorldConfig(joint_position_noise_std=1e-3, joint_velocity_noise_std=0.01,
                                  wall_distance=0.3, noise_seed=seed)) as world:
            out = []
            for _ in range(1500):
                world.step(world.gravity_torques(world.true_state()[0]), 1)
                (q, dq), (q0, dq0) = world.state(), world.true_state()
                out.append(np.concatenate([q - q0, dq - dq0]))
            return np.array(out)
    a = readings(3)
    assert np.allclose(a[:, :6].std(axis=0), 1e-3, rtol=0.08)
    assert np.allclose(a[:, 6:].std(axis=0), 0.01, rtol=0.08)
    assert np.array_equal(a, readings(3)) and not np.array_equal(a, readings(4))


def test_exact_sensors_by_default():
    with SimWorld(WorldConfig(wall_distance=0.3)) as world:
        world.step(world.gravity_torques(world.q0) + 1.0, 5)
        assert all(np.array_equal(a, b) for a, b in zip(world.state(), world.true_state()))


def test_control_delay_applies_each_command_k_periods_late():
    k = 2
    with SimWorld(WorldConfig(control_delay_steps=k, wall_distance=0.3)) as world:
        g = world.gravity_torques(world.q0)
        commands = [g + 0.5 * i for i in range(6)]
        applied = [world.step(tau, 5).tau_applied for tau in commands]
        for i in range(k, len(commands)):
            assert np.array_equal(applied[i], commands[i - k])
        # while the line fills the arm is held (gravity and damping), not driven
        assert np.allclose(applied[0], g, atol=1.0) and not np.allclose(applied[1], commands[1])
        world.reset()
        assert np.allclose(world.step(commands[5], 5).tau_applied, g, atol=1.0)


def test_bridge_parameters_refuse_out_of_range_errors():
    from impact_qp.study.samples import bridge_values
    with pytest.raises(ConfigurationError, match='link_mass_error'):
        bridge_values({'link_mass_error': 5.0})
    with pytest.raises(ConfigurationError, match='control_delay_steps'):
        bridge_values({'control_delay_steps': -1})
    values = bridge_values({'wall_tilt_deg': 2.0})
    assert values['wall_tilt_deg'] == 2.0 and values['noise_seed'] == 0
