# SPDX-License-Identifier: BSD-3-Clause
"""Tests of the ROS-free pybullet world (sim_bridge.world): impacts, dynamics, wall, clipping."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from impact_qp.core.impact_model import JUMP_MODELS, joint_velocity_jump_eq22  # noqa: E402
from impact_qp.core.robot_model import RobotModel  # noqa: E402
from sim_bridge.world import SimWorld, WorldConfig  # noqa: E402

RESTITUTION = 0.8


@pytest.fixture(scope='module')
def world_no_gravity():
    world = SimWorld(WorldConfig(robot='ur5', gravity=False, wall_distance=0.004,
                                 restitution=RESTITUTION))
    yield world
    world.close()


@pytest.fixture(scope='module')
def world_gravity():
    world = SimWorld(WorldConfig(robot='ur5', gravity=True, restitution=RESTITUTION))
    yield world
    world.close()


@pytest.fixture(scope='module')
def ur5_model():
    return RobotModel.from_name('ur5')


def launch(world: SimWorld, q, v_contact, max_steps: int = 200):
    """Teleport to q with q̇ = J⁺ v_contact and step until one impact.

    The torque is zero without gravity and gravity compensation g(q) with it (re-evaluated
    every physics step), so the arm keeps flying towards the wall.
    """
    J = world.contact_jacobian(q)
    world.set_state(q, np.linalg.pinv(J) @ v_contact)
    tau = (lambda q_, dq_: world.gravity_torques(q_)) if world.config.gravity else np.zeros(
        world.dof)
    for _ in range(max_steps):
        world.step(tau, 1)
        if world.impacts:
            return world.impacts[0]
    raise AssertionError(f'no impact within {max_steps} physics steps')


@pytest.mark.parametrize('speed', [0.1, 0.3, 0.7])
def test_rebound_ratio_matches_restitution(world_no_gravity, speed):
    """(a) Gravity off, zero torque, launched along -n: v_n⁺/v_n⁻ = -c within 10 %."""
    world = world_no_gravity
    # Default threshold (0.08 m/s) lies below the slowest impact here.
    assert world.config.restitution_velocity_threshold < 0.1
    world.reset(wall_distance=0.004)
    q = world.state()[0]
    event = launch(world, q, -world.n * speed)
    ratio = -event.normal_velocity_post_mps / event.normal_velocity_pre_mps
    print(f'v = {speed} m/s: v_pre {event.normal_velocity_pre_mps:.4f} m/s, ratio {ratio:.4f}')
    assert event.normal_velocity_pre_mps == pytest.approx(speed, rel=0.02)
    assert ratio == pytest.approx(RESTITUTION, rel=0.10)
    assert event.window_steps == 1
    assert event.impulse_Ns > 0
    assert event.average_force_N == pytest.approx(event.impulse_Ns / 0.005)
    record = event.to_dict()
    json.dumps(record, allow_nan=False)
    assert len(record['impulse_vector_Ns']) == 3
    assert len(record['measured_joint_velocity_jump']) == world.dof


def test_contact_coefficients_multiply_to_the_configured_ones():
    """docs/sim_bridge.md: the wall's restitution and friction are 1.0, so each robot link's
    times the wall's is the configured 0.8 and 0.7."""
    with SimWorld(WorldConfig(restitution=0.8, friction=0.7)) as world:
        p, cid = world._p, world._cid
        wall = p.getDynamicsInfo(world.wall, -1, physicsClientId=cid)
        assert wall[1] == 1.0 and wall[5] == 1.0       # lateral friction, restitution
        for link in range(-1, p.getNumJoints(world.robot, physicsClientId=cid)):
            info = p.getDynamicsInfo(world.robot, link, physicsClientId=cid)
            assert info[1] * wall[1] == pytest.approx(0.7)
            assert info[5] * wall[5] == pytest.approx(0.8)


def test_threshold_above_speed_makes_impact_inelastic(world_no_gravity):
    """Below the restitution velocity threshold Bullet applies no restitution (documented)."""
    world = world_no_gravity
    world.set_contact_parameters(restitution_velocity_threshold=0.15)
    try:
        world.reset(wall_distance=0.004)
        event = launch(world, world.state()[0], -world.n * 0.1)
        assert abs(event.normal_velocity_post_mps) < 0.01
    finally:
        world.set_contact_parameters(restitution_velocity_threshold=0.08)


def test_mass_matrix_and_gravity_match_pinocchio(world_gravity, ur5_model):
    """(b) pybullet M(q), g(q) agree with Pinocchio within 1 % on 20 random configurations."""
    rng = np.random.default_rng(7)
    worst_m = worst_g = 0.0
    for _ in range(20):
        q = rng.uniform(-np.pi, np.pi, world_gravity.dof)
        state = ur5_model.update(q, np.zeros(world_gravity.dof))
        M_bullet = world_gravity.mass_matrix(q)
        g_bullet = world_gravity.gravity_torques(q)
        worst_m = max(worst_m, np.linalg.norm(M_bullet - state.M) / np.linalg.norm(state.M))
        worst_g = max(worst_g, np.linalg.norm(g_bullet - state.g) / np.linalg.norm(state.g))
    print(f'worst relative error: M {worst_m:.2e}, g {worst_g:.2e}')
    assert worst_m < 0.01
    assert worst_g < 0.01


def test_joint_velocity_jump_prediction(world_gravity, ur5_model):
    """(c) eq. (22) at the measured pre-impact state predicts the measured jump.

    25 random impacts: configurations near q0, v_n 0.1-0.7 m/s, tangential speed up to
    0.4 v_n, gravity on with gravity compensation (the remaining free-motion drift, Coriolis,
    is removed by the world).
    """
    world = world_gravity
    rng = np.random.default_rng(3)
    n = world.n
    q_home = np.asarray(world.spec.q0)
    errors = {model: [] for model in JUMP_MODELS}
    ratios = []
    for _ in range(25):
        while True:  # configurations where only the tip can reach the wall
            q = q_home + rng.uniform(-0.15, 0.15, world.dof)
            world.reset(q0=q, wall_distance=0.005)
            if world.other_links_clearance() > 0.02:
                break
        v_n = rng.uniform(0.1, 0.7)
        tangent = rng.normal(size=3)
        tangent -= n * (n @ tangent)
        tangent /= np.linalg.norm(tangent)
        v = -n * v_n + tangent * rng.uniform(0.0, 0.4) * v_n
        event = launch(world, q, v)
        assert not event.other_links_in_contact
        ratios.append(-event.normal_velocity_post_mps / event.normal_velocity_pre_mps)
        state = ur5_model.update(event.q, event.dq_pre)
        measured = event.measured_joint_velocity_jump
        for model in JUMP_MODELS:
            predicted = joint_velocity_jump_eq22(state.J, state.M_inv, n, RESTITUTION,
                                                 event.dq_pre, model)
            errors[model].append(np.linalg.norm(measured - predicted) / np.linalg.norm(measured))
        # The generalised impulse matches Jᵀ Π at the contact point.
        np.testing.assert_allclose(event.impulsive_torque_from_jump_Nm,
                                   event.measured_impulsive_torque_Nm,
                                   atol=0.02 * np.abs(event.measured_impulsive_torque_Nm).max())
    for model in JUMP_MODELS:
        e = np.asarray(errors[model])
        print(f'jump model {model:12s}: median {np.median(e) * 100:5.1f} %, '
              f'90th percentile {np.percentile(e, 90) * 100:5.1f} %')
    print(f'rebound ratio: median {np.median(ratios):.4f}, range [{min(ratios):.4f}, '
          f'{max(ratios):.4f}]')
    assert np.median(errors['paper']) <= 0.15
    assert np.median(ratios) == pytest.approx(RESTITUTION, rel=0.05)


def test_wall_placement_by_seed(world_gravity):
    """(d) Different seeds give different distances in [min, max]; same seed, same distance."""
    world = world_gravity
    cfg = world.config
    world.reset(q0=np.asarray(world.spec.q0))
    distances = []
    for seed in range(8):
        d = world.reset(seed=seed, wall_distance=None)
        assert cfg.wall_distance_min <= d <= cfg.wall_distance_max
        # The wall face really is d away from the tip's contact point along -n.
        gap = float(world.n @ (world.contact_point() - world.wall_face_point))
        assert gap == pytest.approx(d, abs=1e-9)
        distances.append(d)
    assert len(set(np.round(distances, 12))) == len(distances)
    assert world.reset(seed=3) == pytest.approx(distances[3], abs=0)
    assert world.wall_distance_for_seed(5) == pytest.approx(distances[5], abs=0)
    # An explicit distance wins over the seed.
    assert world.reset(seed=3, wall_distance=0.123) == pytest.approx(0.123)
    world.reset(seed=0)


def test_torque_clipping_reported(world_gravity):
    """(e) Torques beyond the URDF effort limits are clipped and the joints named."""
    world = world_gravity
    world.reset(seed=0)
    limits = world.effort_limits
    np.testing.assert_allclose(limits, [150, 150, 150, 28, 28, 28])
    before = world.stats['clipped_per_joint'].copy()
    tau = world.gravity_torques()
    tau[0] = 2.0 * limits[0]
    tau[3] = -5.0 * limits[3]
    result = world.step(tau, 3)
    assert result.clipped_joints == ('shoulder_pan_joint', 'wrist_1_joint')
    assert result.clipped_steps == 3
    assert result.tau_applied[0] == pytest.approx(limits[0])
    assert result.tau_applied[3] == pytest.approx(-limits[3])
    np.testing.assert_allclose(result.tau_applied[[1, 2, 4, 5]], tau[[1, 2, 4, 5]])
    np.testing.assert_array_equal(world.stats['clipped_per_joint'] - before, [3, 0, 0, 3, 0, 0])
    ok = world.step(world.gravity_torques(), 2)
    assert ok.clipped_joints == () and ok.clipped_steps == 0


def test_pressed_contact_wrench(world_gravity):
    """A quasi-static push Jᵀ(-n f) reads back as a wrench n f (world axes, at the tip)."""
    world = world_gravity
    world.reset(q0=np.asarray(world.spec.q0), wall_distance=0.0)
    n, push = world.n, 30.0
    forces = []
    for _ in range(200):
        q, dq = world.state()
        tau = (world.gravity_torques(q) + world.contact_jacobian(q).T @ (-n * push)
               - world.mass_matrix(q) @ dq * 10.0)
        world.step(tau, 5)
        forces.append(world.contact_wrench()[0])
    forces = np.asarray(forces[100:])
    np.testing.assert_allclose(forces.mean(axis=0), n * push, atol=0.01 * push)
    assert forces.std(axis=0).max() < 0.01 * push
    force, torque = world.contact_wrench(last_physics_step=True)
    assert np.linalg.norm(torque) < 1e-3
    assert world.in_contact
    world.reset(seed=0)


def test_invalid_configuration_rejected():
    """Bad config values raise ConfigurationError naming the field."""
    from impact_qp.core.errors import ConfigurationError
    for kwargs, word in ((dict(tip='cube'), 'tip'), (dict(restitution=1.5), 'restitution'),
                         (dict(wall_normal=(0, 0, 0)), 'wall_normal'),
                         (dict(wall_distance_min=0.3, wall_distance_max=0.1), 'wall_distance'),
                         (dict(physics_rate_hz=0), 'physics_rate_hz')):
        with pytest.raises(ConfigurationError, match=word):
            WorldConfig(**kwargs).validate()


def test_report_wall_time_stops_with_the_loop():
    """The real-time factor is the loop's: time spent after the last step (the exit's flush
    waits up to 1 s per publisher for acknowledgements) is not part of the run."""
    import time
    from types import SimpleNamespace
    from sim_bridge.report import BridgeRecords
    world = SimpleNamespace(time=0.0, steps=0, wall_distance=0.3, in_contact=False)
    ledger = SimpleNamespace(counters={}, reject_reasons={}, ignore_reasons={},
                             last_reject_reason='')
    records = BridgeRecords(world, ledger, SimpleNamespace(source=None), None, None, {}, 4)
    world.time = 0.5                     # half a second of sim time, then the loop ends
    time.sleep(0.05)
    records.stop_clock()
    loop_wall = records.status('stopped', False, 0)['wall_time_s']
    time.sleep(0.3)                      # the exit flush
    status = records.status('stopped', False, 0)
    assert status['wall_time_s'] == loop_wall
    assert 0.05 <= loop_wall < 0.3
    assert status['real_time_factor'] == pytest.approx(0.5 / loop_wall)
