# SPDX-License-Identifier: BSD-3-Clause
"""The paper's three experiments in the direct closed loop (controller + pybullet, no DDS).

The same runs go through ROS processes in test_experiment.py; here many wall positions are cheap.
The paper's figures are those of its nominal form (``robust=False``, a perfect model); the
robust default gets its own 20-seed test.
"""

import numpy as np
import pytest

from impact_qp.core.config import ControllerConfig, load_param_file
from impact_qp.direct import run_direct
from impact_qp.core.impact_model import max_normal_velocity_closed_form
from impact_qp.paths import config_file
from impact_qp.summary import BOUND_TOLERANCE, max_static_normal_force

# The robust default on a perfect model: 1/(1.9/1.8 × 1.17) = 0.8097 of the bound, plus the
# 0.3 % the nominal form's impacts reach above their bound.
ROBUST_RATIO_MAX = 0.8097 * BOUND_TOLERANCE


def scenario_config(name, **overrides):
    params = load_param_file(str(config_file(name)), 'impact_qp_controller')
    params['robust'] = False
    params.update(overrides)
    return ControllerConfig(**params)


def worst_ratio(run, bound=200.0):
    """Whole arm: every contacting link's impulse, Σ_l J_lᵀ Π_l / δt, over every impact."""
    return max((float(np.max(np.abs(ev['whole_arm_impulsive_torque_Nm']))) / bound
                for ev in run.impacts), default=0.0)


def test_generic_hits_fast_and_breaks_the_impulsive_bounds():
    run = run_direct(scenario_config('feasibility.yaml', formulation='generic'), 1.0,
                     world_options=dict(seed=3))
    assert run.impacts, 'no impact'
    assert run.impacts[0]['normal_velocity_pre_mps'] >= 0.5
    assert worst_ratio(run) > 1.0


def test_generic_breaks_the_whole_arm_bound_and_fails_after_the_impact_over_20_seeds():
    """The paper's claim for (10): it crashes into the wall and the QP becomes infeasible."""
    cfg = scenario_config('feasibility.yaml', formulation='generic')
    broken, ratio_min = 0, np.inf
    for seed in range(20):
        run = run_direct(cfg, 1.6, world_options=dict(seed=seed))
        t_first = run.impacts[0]['t_s'] if run.impacts else np.inf
        failed_after = any(not s.startswith('ok') and t > t_first
                           for t, s in zip(run.t, run.status))
        ratio = worst_ratio(run)
        ratio_min = min(ratio_min, ratio)
        broken += ratio > 2.0 and failed_after
    print(f'generic: whole-arm ratio > 2 with a QP failure after the impact in {broken}/20 '
          f'seeds (smallest ratio {ratio_min:.3f})')
    assert broken >= 18


def test_impact_aware_keeps_bounds_over_20_wall_positions_at_near_maximal_speed():
    cfg = scenario_config('feasibility.yaml', formulation='impact-aware')
    worst, speed_errors = 0.0, []
    for seed in range(20):
        run = run_direct(cfg, 1.6, world_options=dict(seed=seed))
        assert run.impacts, f'seed {seed}: no impact'
        assert run.controller.counters['qp_failures'] == 0, f'seed {seed}'
        assert run.world_stats['other_contact_steps'] == 0, f'seed {seed}'
        assert max(run.world_stats['max_dq_ratio']) <= 1.002, f'seed {seed}'
        worst = max(worst, worst_ratio(run))
        ev = run.impacts[0]
        m = run.controller.model
        st = m.update(np.asarray(ev['q']), np.zeros(m.n))
        v_max = max_normal_velocity_closed_form(st.J, st.M_inv, run.controller.normal, 0.8,
                                                0.005, run.controller.dtau_max)
        speed_errors.append(abs(ev['normal_velocity_pre_mps'] - v_max) / v_max)
    print(f'worst whole-arm impulsive-torque ratio over 20 seeds: {worst:.4f}; first-contact '
          f'speed vs closed form: max error {max(speed_errors):.4f}')
    # The README's "within 0.3 % of the bound" (measured 1.0010 here; the direct loop is
    # deterministic, so the claim itself is the tolerance).
    assert worst <= BOUND_TOLERANCE
    # A consistency check (the closed form uses the controller's own model and code): the
    # docs' 0.1 % (measured 0.07 %).
    assert max(speed_errors) <= 0.001


def test_the_robust_default_keeps_bounds_over_20_wall_positions_at_its_own_speed():
    """The shipped default (robust form) on a perfect model: slower at contact by its c_max and
    inertia margins, 1.9/1.8 x 1.17 = 1.235, so every impact within 1/1.235 = 0.81 of the
    bound, and the first contact at the closed form of its own c_max and bound."""
    cfg = scenario_config('feasibility.yaml', formulation='impact-aware', robust=True)
    worst, speed_errors = 0.0, []
    for seed in range(20):
        run = run_direct(cfg, 2.2, world_options=dict(seed=seed))
        assert run.impacts and run.impacts[0]['tip_impact'], f'seed {seed}: no impact'
        assert run.controller.counters['qp_failures'] == 0, f'seed {seed}'
        assert run.world_stats['other_contact_steps'] == 0, f'seed {seed}'
        worst = max(worst, worst_ratio(run))
        ev = run.impacts[0]
        m, imp = run.controller.model, run.controller.impact_parameters()
        st = m.update(np.asarray(ev['q']), np.zeros(m.n))
        v_max = max_normal_velocity_closed_form(st.J, st.M_inv, run.controller.normal,
                                                imp.restitution_max, 0.005, imp.dtau_max)
        speed_errors.append(abs(ev['normal_velocity_pre_mps'] - v_max) / v_max)
    print(f'robust default: worst whole-arm ratio over 20 seeds {worst:.4f}; first contact vs '
          f'its closed form: max error {max(speed_errors):.4f}')
    # The README's 0.81 (0.8098-0.8110 in its rows; 0.8101 here): 1/1.235 = 0.8097 plus the
    # 0.3 % of the nominal form's tracking.
    assert worst <= ROBUST_RATIO_MAX
    assert max(speed_errors) <= 0.001


def test_stabilization_regulates_the_force_and_keeps_contact():
    cfg = scenario_config('stabilization.yaml')
    run = run_direct(cfg, 3.0, world_options=dict(seed=1))
    last = run.t > run.t[-1] - 0.5
    mean, std = run.normal_force[last].mean(), run.normal_force[last].std()
    print(f'force over the last 0.5 s: mean {mean:.4f} N, std {std:.5f} N (f* = 57 N)')
    # The README's 57.000 N, std 0.0001 N (measured the same here): 1 mN on each.
    assert abs(mean - 57.0) <= 0.001
    assert std <= 0.001
    assert np.all(run.normal_force[run.t > run.t[-1] - 1.0] > 1.0)
    assert worst_ratio(run) <= BOUND_TOLERANCE


@pytest.mark.parametrize('f_star', [30.0, 80.0])
def test_stabilization_follows_another_desired_force(f_star):
    run = run_direct(scenario_config('stabilization.yaml', desired_force=f_star), 2.5,
                     world_options=dict(seed=2))
    last = run.t > run.t[-1] - 0.5
    mean = run.normal_force[last].mean()
    print(f'f* = {f_star} N: {mean:.4f} N over the last 0.5 s')
    assert abs(mean - f_star) <= 0.001


def test_max_impulse_exceeds_what_statics_allows():
    run = run_direct(scenario_config('max_impulse.yaml'), 1.5, world_options=dict(seed=0))
    assert run.impacts
    ev = run.impacts[0]
    f_static = max_static_normal_force(run.controller.model, np.asarray(ev['q']),
                                       run.controller.normal)
    print(f'average impulsive force {ev["average_force_N"]:.1f} N vs static {f_static:.1f} N')
    assert ev['average_force_N'] > f_static
    assert worst_ratio(run) <= BOUND_TOLERANCE


def test_separation_gate_keeps_the_1khz_bouncing_arm_feasible():
    """feasibility at 1 kHz without link clearance (the paper's constraints only): the arm
    keeps driving into the wall and bounces. The paper's QP alone fails on receding steps
    (measured: 10 of 1600 with the rate-limited fallback); with the gate none fails and the
    tip's impulsive-torque bounds hold. (The wrist then strikes the wall too: see
    test_whole_arm.py.)"""
    runs = {}
    for gate in (False, True):
        cfg = scenario_config('feasibility.yaml', formulation='impact-aware',
                              control_rate_hz=1000.0, separation_gate=gate,
                              link_clearance=False)
        runs[gate] = run_direct(cfg, 1.6, world_options=dict(seed=3))
    paper, gated = runs[False].controller.counters, runs[True].controller.counters
    print(f'1 kHz feasibility: QP failures {paper["qp_failures"]} (paper) vs '
          f'{gated["qp_failures"]} (gate, {gated["separation_gate_steps"]} gated steps)')
    assert paper['qp_failures'] >= 5
    assert gated['qp_failures'] == 0 and gated['separation_gate_steps'] > 0
    tip = max(float(np.max(np.abs(ev['measured_impulsive_torque_Nm']))) / 200.0
              for ev in runs[True].impacts if ev['tip_impact'])
    assert tip <= 1.05


@pytest.mark.parametrize('seed', [7, 16])
def test_panda_feasibility_keeps_the_qp_feasible_after_the_rebound(seed):
    """docs/results.md's Panda sweep: at seeds 7 and 16 the impact-aware QP failed for 1-5
    steps 15-20 ms after the impact, each a feasible QP that proxsuite's infeasibility test
    declared infeasible. Same parameters as the sweep, on the direct path."""
    from impact_qp.experiment import build_parameters
    from impact_qp.study.samples import direct_summary
    params = build_parameters('feasibility', 'impact-aware', seed=seed, duration=1.6,
                              robot='panda')
    summary = direct_summary('feasibility', 'impact-aware', params, 1.6)
    assert summary['qp_failures'] == 0
    assert summary['fallback_steps'] == 0
    assert summary['max_impulsive_torque_ratio'] <= BOUND_TOLERANCE
    assert summary['outcome'] == 'ok', summary['failures']
