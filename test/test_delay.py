# SPDX-License-Identifier: BSD-3-Clause
"""A control delay the controller knows: it plans from the state its command will act on."""

import numpy as np
import pinocchio as pin
import pytest

from impact_qp.core.config import ControllerConfig, load_param_file
from impact_qp.core.delay import state_after_delay
from impact_qp.core.errors import ConfigurationError
from impact_qp.core.robot_model import RobotModel
from impact_qp.direct import run_direct
from impact_qp.experiment import CONTROLLER, SCENARIOS, config_file
from impact_qp.study.runner import _check_known

DT = 0.005
WALL_M = 0.188


def _config(scenario, **extra):
    values = load_param_file(str(config_file(SCENARIOS[scenario])), CONTROLLER)
    values.pop('use_sim_time', None)
    values.update(extra)
    return ControllerConfig(**values)


def _run(scenario, sim_delay, assumed, robust=False):
    cfg = _config(scenario, control_delay_steps=assumed, robust=robust)
    run = run_direct(cfg, 3.0, world_options=dict(wall_distance=WALL_M,
                                                  control_delay_steps=sim_delay))
    worst = max((float(np.max(np.abs(ev['whole_arm_impulsive_torque_Nm']) / 200.0))
                 for ev in run.impacts), default=0.0)
    return run, worst


def test_free_flight_roll_forward_is_the_models_forward_dynamics():
    model = RobotModel.from_name('ur5')
    rng = np.random.default_rng(0)
    q, dq = model.neutral() + rng.normal(0, 0.1, 6), rng.normal(0, 0.3, 6)
    taus = [rng.normal(0, 5.0, 6), rng.normal(0, 5.0, 6)]
    got_q, got_dq, _ = state_after_delay(model, q, dq, taus, DT, np.array([-1.0, 0, 0]),
                                         None)
    # The same two periods with Pinocchio's ABA, the trapezoidal rule on q.
    data = model.model.createData()
    for tau in taus:
        ddq = pin.aba(model.model, data, q, dq, tau)
        dq_next = dq + ddq * DT
        q, dq = q + 0.5 * (dq + dq_next) * DT, dq_next
    assert np.abs(got_dq - dq).max() < 1e-9 and np.abs(got_q - q).max() < 1e-12


def test_on_the_wall_the_roll_forward_does_not_enter_it():
    model = RobotModel.from_name('ur5')
    n = np.array([-1.0, 0.0, 0.0])
    q = model.neutral()
    st = model.update(q, np.zeros(6))
    wall = float(-n @ st.p)
    # A torque that pushes the tip into the wall and along it.
    push = st.J.T @ np.array([30.0, 0.0, 10.0]) + st.N
    q1, dq1, _ = state_after_delay(model, q, np.zeros(6), [push], DT, n, wall)
    st1 = model.update(q1, dq1)
    assert float(-n @ st1.v) <= 1e-9                        # no velocity into the wall
    assert abs(float(st1.v[2])) > 1e-3                       # the slide along it is kept
    q2, dq2, reach = state_after_delay(model, q, np.zeros(6), [push], DT, n, None)
    assert float(-n @ model.update(q2, dq2).v) > 1e-3        # unknown wall: free flight
    assert reach is None
    # Touching: the reach is the measured contact point's, never lowered.
    *_, reach = state_after_delay(model, q, np.zeros(6), [push], DT, n, None, touching=True)
    assert reach == wall
    *_, reach = state_after_delay(model, q, np.zeros(6), [push], DT, n, wall + 0.01, True)
    assert reach == wall + 0.01


@pytest.mark.parametrize('scenario', ['feasibility', 'stabilization'])
def test_a_known_delay_keeps_the_bound_and_the_force(scenario):
    # The paper's nominal form: planned from the measured state, then from the rolled one.
    blind, blind_worst = _run(scenario, sim_delay=1, assumed=0)
    known, known_worst = _run(scenario, sim_delay=1, assumed=1)
    print(f'{scenario}: one period late, whole-arm ratio {blind_worst:.4f} planned from the '
          f'measured state, {known_worst:.4f} from the rolled-forward one')
    assert known.impacts and known.impacts[0]['tip_impact']
    assert known_worst <= 1.01
    assert sum(s != 'ok' for s in known.status) == 0
    if scenario == 'feasibility':
        assert blind_worst > 1.5                             # the failure it fixes
        assert len(known.impacts) == 1
    else:
        assert not blind.impacts or blind.normal_force[-100:].mean() < 0.9 * 57.0
        last = known.normal_force[known.t >= known.t[-1] - 0.5]
        assert abs(last.mean() - 57.0) <= 0.01 * 57.0


def test_the_study_gives_the_controller_only_drawn_controller_parameters():
    dists = {'control_delay_steps': object(), 'restitution': object()}
    _check_known(['control_delay_steps'], dists)
    with pytest.raises(ConfigurationError, match='does not draw wall_tilt_deg'):
        _check_known(['wall_tilt_deg'], dists)
    with pytest.raises(ConfigurationError, match='no parameter restitution'):
        _check_known(['restitution'], dists)


@pytest.mark.parametrize('scenario', ['feasibility', 'stabilization'])
@pytest.mark.parametrize('known', [0, 1])
def test_the_robust_form_needs_no_known_delay(scenario, known):
    """The robust default with a delay of one period it is not told of (known = 0), and with a
    known one on top of which one more may come (known = 1, the arm has 1): it identifies
    the delay, keeps the bound and, in stabilization, the force."""
    run, worst = _run(scenario, sim_delay=1, assumed=known, robust=True)
    print(f'{scenario}, known {known}: whole-arm ratio {worst:.4f}, delay identified '
          f'{run.controller.counters["delay_identified"]}')
    assert run.impacts and run.impacts[0]['tip_impact']
    assert worst <= 0.9                   # measured 0.81-0.86: the robust bound is 0.85 x
    assert sum(s != 'ok' for s in run.status) == 0
    assert run.controller.counters['delay_identified'] == 1 - known
    if scenario == 'stabilization':
        last = run.normal_force[run.t >= run.t[-1] - 0.5]
        assert abs(last.mean() - 57.0) <= 0.01 * 57.0
