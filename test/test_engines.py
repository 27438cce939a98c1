# SPDX-License-Identifier: BSD-3-Clause
"""The bridge's three physics engines (sim_bridge/engines), each measured the same way.

Per engine: the arm of the same URDF (UR5 and Panda) with the model Pinocchio reads, the
rebound ratio against c, torques applied as commanded, the contact impulses against M δq̇,
and one closed-loop stabilization and feasibility run in-process (impact_qp/direct.py) with
the whole-arm impulsive torque against the bound. Each world is a fraction of a second to
build; the closed-loop runs take a few seconds each.
"""

import numpy as np
import pytest

from impact_qp.core.config import ControllerConfig, load_param_file
from impact_qp.core.robot_model import RobotModel
from impact_qp.direct import run_direct
from impact_qp.names import ENGINES
from impact_qp.paths import config_file
from sim_bridge.world import SimWorld, WorldConfig

BOUND = 200.0
RESTITUTION = 0.8


def scenario_config(name, **overrides):
    params = load_param_file(str(config_file(name)), 'impact_qp_controller')
    params.update(overrides)
    return ControllerConfig(**params)


def whole_arm_ratios(run):
    return [float(np.max(np.abs(ev['whole_arm_impulsive_torque_Nm']))) / BOUND
            for ev in run.impacts]


def launch(world, v_n, tangential=0.0, steps=200):
    """Put the contact point 4 mm from the wall moving at ``v_n`` towards it (gravity off,
    zero torque) and return the first impact."""
    n = world.n
    world.reset(wall_distance=0.004)
    tangent = np.cross(n, [0.0, 0.0, 1.0])
    tangent /= np.linalg.norm(tangent)
    velocity = -n * v_n + tangent * tangential * v_n
    world.set_state(world.q0, np.linalg.pinv(world.contact_jacobian()) @ velocity)
    for _ in range(steps):
        result = world.step(np.zeros(world.dof), 1)
        if result.new_impacts:
            return result.new_impacts[0]
    raise AssertionError(f'no impact within {steps} steps at {v_n} m/s')


@pytest.fixture(scope='module', params=ENGINES)
def engine(request):
    return request.param


@pytest.fixture(scope='module')
def world(engine):
    w = SimWorld(WorldConfig(engine=engine, robot='ur5', gravity=False, wall_distance=0.1))
    yield w
    w.close()


@pytest.mark.parametrize('robot', ['ur5', 'panda'])
def test_loads_the_arm_pinocchio_reads(engine, robot):
    """The same joints, M(q) and g(q) as the controller's model (which lacks the 1 g tip)."""
    with SimWorld(WorldConfig(engine=engine, robot=robot)) as w:
        model = RobotModel.from_name(robot)
        assert w.joint_names == list(model.joint_names)
        assert not w.warnings
        rng = np.random.default_rng(0)
        for _ in range(3):
            q = w.q0 + rng.uniform(-0.3, 0.3, w.dof)
            state = model.update(q, np.zeros(w.dof))
            M = w.mass_matrix(q)
            assert np.linalg.norm(M - state.M) <= 1e-3 * np.linalg.norm(state.M)
            g = w.gravity_torques(q)
            assert np.linalg.norm(g - state.g) <= 1e-3 * np.linalg.norm(state.g)
            w.set_state(q)
            assert np.allclose(w.contact_point(), state.p, atol=1e-9)


def test_torques_are_applied_as_commanded(world):
    """From rest without gravity, one physics step of τ gives q̇ = dt M⁻¹ τ."""
    rng = np.random.default_rng(1)
    world.reset(wall_distance=0.3)
    tau = rng.uniform(-5.0, 5.0, world.dof)
    expected = world.dt * np.linalg.solve(world.mass_matrix(), tau)
    result = world.step(tau, 1)
    np.testing.assert_array_equal(result.tau_applied, tau)
    _q, dq = world.true_state()
    assert np.linalg.norm(dq - expected) <= 1e-6 * np.linalg.norm(expected)
    over = world.effort_limits * 2.0
    assert np.array_equal(world.step(over, 1).tau_applied, world.effort_limits)


@pytest.mark.parametrize('v_n', [0.2, 0.3, 0.7])
def test_rebound_ratio_is_c(world, v_n):
    """Every engine realises c = 0.8 within 10 % at impact speeds the controller reaches."""
    event = launch(world, v_n)
    print(f'{world.engine.name} {v_n} m/s: rebound {event.restitution_ratio:.4f} over '
          f'{event.window_steps} steps')
    assert event.restitution_ratio == pytest.approx(RESTITUTION, rel=0.10)
    assert event.links == ('impact_qp_tip',)


def test_slow_impacts(world):
    """Below restitution_velocity_threshold (0.08 m/s) pybullet applies no restitution, nor
    does MuJoCo's tip contact (critically stopped: the penetration of its first step pushes
    back at most a few % of v_n); DART none when c v_n < 0.1 m/s."""
    event = launch(world, 0.06, steps=400)
    assert abs(event.restitution_ratio) < (0.05 if world.engine.name == 'mujoco' else 0.02)
    assert event.restitution == world.engine.restitution_applied(0.06) == 0.0


def test_contact_impulse_agrees_with_the_velocity_jump(world):
    """Σ_l J_lᵀ Π_l from the engine's contact forces against M δq̇, with a tangential
    velocity (friction acts): within 1 % of the bound, as for pybullet today."""
    for v_n, tangential in ((0.2, 0.0), (0.5, 0.3)):
        event = launch(world, v_n, tangential)
        whole = np.asarray(event.whole_arm_impulsive_torque_Nm)
        jump = np.asarray(event.impulsive_torque_from_jump_Nm)
        assert np.max(np.abs(whole - jump)) <= 0.01 * BOUND
        assert np.max(np.abs(whole)) > 0.2 * BOUND


def test_closed_loop_stabilization(engine):
    """The first command's scenario in-process: contact at the closed form, the bound held,
    the force regulated to f* = 57 N on average over the last 0.5 s."""
    run = run_direct(scenario_config('stabilization.yaml'), 2.5,
                     world_options=dict(seed=0, engine=engine))
    worst = max(whole_arm_ratios(run))
    first = next(ev for ev in run.impacts if ev['tip_impact'])
    force = run.normal_force[-100:]
    print(f'{engine}: first contact {first["normal_velocity_pre_mps"]:.4f} m/s, whole arm '
          f'{worst:.4f}, {len(run.impacts)} impacts, force {force.mean():.3f} N '
          f'(std {force.std():.3f})')
    assert all(s == 'ok' for s in run.status)
    assert worst <= 1.02
    assert first['normal_velocity_pre_mps'] == pytest.approx(0.151, abs=0.003)
    assert force.mean() == pytest.approx(57.0, rel=0.02)


def test_closed_loop_feasibility(engine):
    """Seed 3: the impact-aware QP holds the bound over every impact of every link; the
    generic QP (10) breaks it several times over and becomes infeasible."""
    aware = run_direct(scenario_config('feasibility.yaml'), 1.2,
                       world_options=dict(seed=3, engine=engine))
    generic = run_direct(scenario_config('feasibility.yaml', formulation='generic'), 1.2,
                         world_options=dict(seed=3, engine=engine))
    worst_aware, worst_generic = max(whole_arm_ratios(aware)), max(whole_arm_ratios(generic))
    failures = sum(s != 'ok' for s in generic.status)
    print(f'{engine}: impact-aware {worst_aware:.4f}, generic {worst_generic:.3f} with '
          f'{failures} QP failures')
    assert all(s == 'ok' for s in aware.status)
    assert worst_aware <= 1.02
    assert worst_generic > 2.0 and failures > 0
    # Crashes of several links at once: Σ_l J_lᵀ Π_l against M δq̇, within 1 % of the
    # larger of the bound and the impact.
    for ev in generic.impacts:
        whole = np.asarray(ev['whole_arm_impulsive_torque_Nm'])
        jump = np.asarray(ev['impulsive_torque_from_jump_Nm'])
        assert np.max(np.abs(whole - jump)) <= 0.01 * max(BOUND, np.max(np.abs(jump)))


def test_model_errors_of_the_study(engine):
    """link_mass_error and link_inertia_error together scale M(q) (uncertainty.py's errors);
    link_com_error moves g(q)."""
    q = np.array([0.1, -1.7, 1.9, -0.2, 1.5, 0.1])
    with SimWorld(WorldConfig(engine=engine)) as nominal, SimWorld(WorldConfig(
            engine=engine, link_mass_error=0.1, link_inertia_error=0.1)) as heavy, \
            SimWorld(WorldConfig(engine=engine, link_com_error=0.1)) as shifted:
        np.testing.assert_allclose(heavy.mass_matrix(q), 1.1 * nominal.mass_matrix(q),
                                   rtol=1e-9, atol=1e-12)
        assert np.linalg.norm(shifted.gravity_torques(q) - nominal.gravity_torques(q)) > 0.1


def test_engine_option_reaches_the_bridge():
    """``--engine`` is the bridge's parameter ``engine`` for experiment and sweep; study takes
    it repeated; the bridge refuses an unknown engine."""
    from impact_qp.cli import _param_options, build_parser
    from impact_qp.core.errors import ConfigurationError
    from sim_bridge.params import BRIDGE_PARAMS_BY_NAME
    parser = build_parser()
    for command in ('experiment', 'sweep'):
        args = parser.parse_args([command, '--scenario', 'feasibility', '--out', 'x',
                                  '--engine', 'mujoco'])
        assert _param_options(args)['bridge'] == {'engine': 'mujoco'}
    args = parser.parse_args(['study', '--scenario', 'feasibility', '--uncertainty', 'u.yaml',
                              '--out', 'x', '--engine', 'dart', '--engine', 'mujoco'])
    assert args.engine == ['dart', 'mujoco']
    assert BRIDGE_PARAMS_BY_NAME['engine'].default == 'pybullet'
    with pytest.raises(ConfigurationError):
        WorldConfig(engine='ode').validate()
