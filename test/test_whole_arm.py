# SPDX-License-Identifier: BSD-3-Clause
"""The safety claim on the whole arm: every link's impacts, measured in the simulator.

The paper's model has one contact point. Its bound (20) says nothing of other links; these
tests measure what every link receives (Σ_l J_lᵀ Π_l from pybullet's contact points, and
M(q) δq̇ from the velocity jump) and check the link-clearance departure that keeps the wrist
off the wall (docs/departures.md).
"""

import numpy as np
import pytest
from test_closed_loop import scenario_config

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController
from impact_qp.direct import run_direct
from impact_qp.summary import BOUND_TOLERANCE

BOUND = 200.0      # |δτ| ≤ 200 Nm in every scenario file


def ratios(run, key):
    return [float(np.max(np.abs(ev[key]))) / BOUND for ev in run.impacts]


def test_support_point_rows_and_drift_match_finite_differences():
    ctl = ImpactController(ControllerConfig())
    model, data, n = ctl.model.model, ctl.model.data, ctl.normal
    rng = np.random.default_rng(0)
    q = ctl.model.neutral() + 0.3 * rng.standard_normal(ctl.n)
    dq, ddq = rng.standard_normal(ctl.n), rng.standard_normal(ctl.n)

    def reach(qq, vv):
        ctl.model.update(qq, vv)
        return ctl.link_geometry.support(model, data, n, qq, vv).copy()   # reused arrays

    h = 1e-5
    s0 = reach(q, dq)
    sp = reach(q + dq * h + 0.5 * ddq * h * h, dq + ddq * h)
    sm = reach(q - dq * h + 0.5 * ddq * h * h, dq - ddq * h)
    velocity = (sp.advance - sm.advance) / (2 * h)
    acceleration = (sp.advance - 2 * s0.advance + sm.advance) / h ** 2
    assert len(s0.names) == 6 and 'wrist_1_link' in s0.names
    assert np.max(np.abs(velocity - s0.rows @ dq)) < 1e-7
    assert np.max(np.abs(acceleration - (s0.rows @ ddq + s0.drift))) < 1e-3 * (
        1 + np.max(np.abs(acceleration)))


@pytest.fixture(scope='module')
def without_clearance():
    """The paper's constraints only: feasibility, seed 3 (the wrist strikes from t ≈ 0.68 s)."""
    cfg = scenario_config('feasibility.yaml', link_clearance=False)
    return run_direct(cfg, 1.2, world_options=dict(seed=3))


def test_other_links_impacts_are_measured_and_the_two_measures_agree(without_clearance):
    run = without_clearance
    other = [ev for ev in run.impacts if not ev['tip_impact']]
    assert other, 'no impact of another link'
    assert 'wrist_1_link' in {name for ev in other for name in ev['links']}
    whole = np.array([ev['whole_arm_impulsive_torque_Nm'] for ev in run.impacts])
    jump = np.array([ev['impulsive_torque_from_jump_Nm'] for ev in run.impacts])
    err = np.max(np.abs(whole - jump)) / BOUND
    worst_whole, worst_tip = max(ratios(run, 'whole_arm_impulsive_torque_Nm')), max(
        ratios(run, 'measured_impulsive_torque_Nm'))
    print(f'{len(other)} impacts of other links; whole arm {worst_whole:.3f}, tip only '
          f'{worst_tip:.3f}; |Σ Jᵀ Π − M δq̇| / δt ≤ {err:.2e} of the bound')
    assert err <= 0.01
    assert worst_whole > 2.0 and worst_tip < 1.05      # what the tip-only figure hid


def test_link_clearance_keeps_every_link_off_the_wall(without_clearance):
    run = run_direct(scenario_config('feasibility.yaml'), 1.2, world_options=dict(seed=3))
    worst = max(ratios(run, 'whole_arm_impulsive_torque_Nm'))
    before = max(ratios(without_clearance, 'whole_arm_impulsive_torque_Nm'))
    print(f'whole-arm ratio {worst:.4f} with clearance, {before:.3f} without; other-link '
          f'contact steps {run.world_stats["other_contact_steps"]} vs '
          f'{without_clearance.world_stats["other_contact_steps"]}')
    assert run.world_stats['other_contact_steps'] == 0
    assert all(ev['tip_impact'] and not ev['other_links_in_contact'] for ev in run.impacts)
    assert worst <= BOUND_TOLERANCE
    assert run.controller.counters['qp_failures'] == 0


@pytest.mark.parametrize('scenario', ['feasibility.yaml', 'stabilization.yaml',
                                      'max_impulse.yaml'])
def test_whole_arm_bound_holds_at_1khz(scenario):
    worst, dq_ratio = 0.0, 0.0
    for seed in (0, 3, 7):
        run = run_direct(scenario_config(scenario, control_rate_hz=1000.0), 1.6,
                         world_options=dict(seed=seed))
        assert run.impacts, f'seed {seed}: no impact'
        assert run.controller.counters['qp_failures'] == 0, f'seed {seed}'
        assert run.world_stats['other_contact_steps'] == 0, f'seed {seed}'
        worst = max(worst, max(ratios(run, 'whole_arm_impulsive_torque_Nm')))
        dq_ratio = max(dq_ratio, max(run.world_stats['max_dq_ratio']))
    print(f'{scenario} at 1 kHz: whole-arm ratio {worst:.4f}, |q̇|/limit {dq_ratio:.4f}')
    assert worst <= BOUND_TOLERANCE
    assert dq_ratio <= 1.002


# (label, world, the whole-arm ratio results.md states or None where it states none). The
# nominal form breaks the bound in proportion to the error: a 10 % heavier arm 1.100, a wall
# livelier than modelled (1 + 0.9)/(1 + 0.8) = 1.056.
MODEL_ERRORS = [('link masses and inertias -10 %', dict(link_mass_scale=0.9), None),
                ('link masses and inertias +10 %', dict(link_mass_scale=1.1), 1.100),
                ('restitution 0.7 (c̄ = 0.8)', dict(restitution=0.7), None),
                ('restitution 0.9 (c̄ = 0.8)', dict(restitution=0.9), 1.056),
                ('friction 0.5 (μ = 0.7)', dict(friction=0.5), None),
                ('friction 0.9 (μ = 0.7)', dict(friction=0.9), None)]
# The stated ratios have 3 decimals: held to ±0.001.
STATED_RATIO_TOLERANCE = 0.001
# results.md: f* within 0.01 % under every model error.
FORCE_UNDER_MODEL_ERROR = 1e-4


def _held_force(run, f_star=57.0):
    last = run.t > run.t[-1] - 0.5
    kept = bool(np.all(run.normal_force[run.t > run.t[-1] - 1.0] > 1.0))
    return float(run.normal_force[last].mean()), kept


@pytest.mark.parametrize('label,world,stated', MODEL_ERRORS, ids=[m[0] for m in MODEL_ERRORS])
def test_force_regulation_survives_a_wrong_model(label, world, stated):
    """The simulator differs from the controller's (nominal-form) model; f* = 57 N within
    0.01 %, contact kept, over the last 0.5 s of a 3 s stabilization run; the whole-arm ratio
    is the one results.md states."""
    run = run_direct(scenario_config('stabilization.yaml'), 3.0,
                     world_options=dict(world, seed=1))
    mean, kept = _held_force(run)
    ratio = max(ratios(run, 'whole_arm_impulsive_torque_Nm'))
    print(f'{label}: {mean:.4f} N, contact kept {kept}, whole-arm ratio {ratio:.4f}')
    assert abs(mean - 57.0) <= FORCE_UNDER_MODEL_ERROR * 57.0 and kept
    assert run.controller.counters['qp_failures'] == 0
    if stated is not None:
        assert abs(ratio - stated) <= STATED_RATIO_TOLERANCE


def test_the_admittance_loop_not_the_feed_forward_holds_the_force_under_model_error():
    """With masses 10 % off, the feed-forward −Jᵀ K λ of (21) alone (no admittance task)
    does not hold f*: the controller's gravity compensation is off, the arm leaves the wall
    after its impact and stays off (0 N); the admittance loop holds f*."""
    world = dict(link_mass_scale=0.9, seed=1)
    ff_only = run_direct(scenario_config('stabilization.yaml', contact_tasks=[
        'orientation', 'plane', 'force', 'posture']), 3.0, world_options=world)
    closed = run_direct(scenario_config('stabilization.yaml'), 3.0, world_options=world)
    (f_ff, _), (f_loop, _) = _held_force(ff_only), _held_force(closed)
    print(f'masses -10 %: feed-forward alone {f_ff:.3f} N, with the admittance loop '
          f'{f_loop:.3f} N (f* = 57 N)')
    # results.md: contact lost with the feed-forward alone (0 N), 57.00 N with the loop.
    assert f_ff < 1.0
    assert abs(f_loop - 57.0) <= FORCE_UNDER_MODEL_ERROR * 57.0


def test_the_papers_literal_forms_and_what_they_give():
    """literal_eq16_17: the printed (16)-(17) give the same run here (the joints stay below a
    third of their velocity limits, so neither form binds); impulse_v_floor = 0: the gradient
    of (24) vanishes at rest, so the arm never starts and never reaches the wall."""
    literal = run_direct(scenario_config('feasibility.yaml', literal_eq16_17=True), 1.2,
                         world_options=dict(seed=3))
    coupled = run_direct(scenario_config('feasibility.yaml'), 1.2, world_options=dict(seed=3))
    v_lit, v_cpl = (r.impacts[0]['normal_velocity_pre_mps'] for r in (literal, coupled))
    print(f'first contact: literal (16)-(17) {v_lit:.4f} m/s, coupled {v_cpl:.4f} m/s; '
          f'whole-arm ratio {max(ratios(literal, "whole_arm_impulsive_torque_Nm")):.4f}')
    assert abs(v_lit - v_cpl) <= 1e-3
    assert max(ratios(literal, 'whole_arm_impulsive_torque_Nm')) <= BOUND_TOLERANCE
    still = run_direct(scenario_config('max_impulse.yaml', impulse_v_floor=0.0), 1.2,
                       world_options=dict(seed=0))
    assert not still.impacts
    assert max(still.world_stats['max_dq_ratio']) < 0.01
