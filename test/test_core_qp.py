# SPDX-License-Identifier: BSD-3-Clause
"""QP solutions checked against the physics they encode, evaluated independently of assembly.

Nothing here reuses the constraint rows: each limit is recomputed from its meaning (next-step
position and velocity, torque of (1), the impulse of a rigid point impact).
"""

import dataclasses
import math

import numpy as np
import pytest

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController
from impact_qp.core.impact_model import max_normal_velocity_closed_form

TOL = 1e-6
DT = 0.005
DELTA_T = 0.005
C_MAX = 0.8          # the scenarios' c̄ (the nominal form's restitution)


def make(robot, formulation, contact=False, **kw):
    cfg = ControllerConfig(robot=robot, formulation=formulation,
                           contact_tasks=(['orientation', 'plane', 'admittance', 'force']
                                          if contact else []), **kw)
    return ImpactController(cfg)


def separating(ctl, q, dq):
    """The contact point moves away from the surface faster than separation_velocity."""
    cfg = ctl.config
    n = np.asarray(cfg.wall_normal) / np.linalg.norm(cfg.wall_normal)
    v_away = n @ ctl.model.update(q, dq).J @ dq
    return cfg.separation_gate and v_away > cfg.separation_velocity


def independent_violations(ctl, q, dq, out, f_meas, contact):
    """Largest violation of every constraint of the formulation, from first principles."""
    m, cfg = ctl.model, ctl.config
    lim = m.limits
    st = m.update(q, dq)
    ddq, jump = out.ddq, out.predicted_dq_jump
    viol = {}

    def box(name, value, lo, hi):
        viol[name] = max(0.0, float(np.max(lo - value)), float(np.max(value - hi)))

    box('(7) position', q + dq * DT + ddq * DT ** 2, lim.q_min, lim.q_max)
    box('(8) velocity', dq + ddq * DT, -lim.dq_max, lim.dq_max)
    n = np.asarray(cfg.wall_normal) / np.linalg.norm(cfg.wall_normal)
    if cfg.formulation == 'generic':
        tau = st.M @ ddq + st.N - st.J.T @ (f_meas if contact else np.zeros(3))
        box('(9) torque', tau, -lim.tau_max, lim.tau_max)
    else:
        # f_QP must lie in the friction cone: n·f ≥ 0 and |f_t| ≤ μ n·f (inscribed cone).
        f = out.f_qp
        f_n = n @ f
        viol['cone'] = max(0.0, -f_n, np.linalg.norm(f - f_n * n) - cfg.friction_mu * f_n)
        if not contact:
            viol['lambda=0 in free motion'] = float(np.linalg.norm(f))
        tau = st.M @ ddq + st.N - st.J.T @ f
        box('(21) torque', tau, -lim.tau_max, lim.tau_max)
        if math.isfinite(out.margins.get('separating_no_approach', math.inf)):
            assert separating(ctl, q, dq)             # the gate is used only while receding
            # no impact possible at the next step: the contact point must not approach then
            box('separation gate', -n @ st.J @ (dq + ddq * DT), -np.inf, 0.0)
        else:
            # robust: δτ_max / (1 + ρ); nominal: δτ_max itself (core/robust.py)
            bound = ctl.impact_parameters().dtau_max
            box('(20) impulsive torque', st.M @ jump / DELTA_T, -bound, bound)
            dq_post = dq + ddq * DT + jump
            box('(17) velocity after jump', dq_post, -lim.dq_max, lim.dq_max)
            box('(16) position after jump', q + dq * DT + dq_post * DT, lim.q_min, lim.q_max)
    # (22) rigid point impact: M δq̇ = Jᵀ Π for some impulse Π, and J δq̇ = −(1+c) P_n J q̇⁻.
    dq_minus = dq + ddq * DT
    impulse = np.linalg.lstsq(st.J.T, st.M @ jump, rcond=None)[0]
    viol['(22) impulse in range of Jᵀ'] = float(np.max(np.abs(st.M @ jump - st.J.T @ impulse)))
    c = 0.9 if cfg.robust else C_MAX        # the robust form's c_max, or c̄
    assert ctl.impact_parameters().restitution_max == c
    viol['(22) contact velocity jump'] = float(np.max(np.abs(
        st.J @ jump + (1 + c) * np.outer(n, n) @ st.J @ dq_minus)))
    return viol


@pytest.mark.parametrize('robot', ['ur5', 'panda'])
def test_every_solution_satisfies_every_constraint(robot):
    rng = np.random.default_rng(11)
    solved, worst, worst_name = 0, 0.0, ''
    ctls = {(f, c, r): make(robot, f, c, robust=r) for f in ('generic', 'impact-aware')
            for c in (False, True) for r in (False, True)}
    trials = 0
    while solved < 1000 and trials < 3000:
        trials += 1
        key = list(ctls)[trials % 8]
        ctl = ctls[key]
        m = ctl.model
        lo, hi = np.maximum(m.limits.q_min, -np.pi), np.minimum(m.limits.q_max, np.pi)
        q = lo + (hi - lo) * rng.uniform(0.1, 0.9, m.n)
        dq = rng.uniform(-0.2, 0.2, m.n) * m.limits.dq_max
        normal = rng.normal(size=3)
        ctl.configure(wall_normal=list(normal / np.linalg.norm(normal)))
        ctl.reset()
        contact = key[1]
        f_meas = normal / np.linalg.norm(normal) * rng.uniform(20, 80) if contact else np.zeros(3)
        out = ctl.step(0.0, q, dq, f_meas)
        if not out.ok:
            continue
        solved += 1
        for name, v in independent_violations(ctl, q, dq, out, f_meas, contact).items():
            if v > worst:
                worst, worst_name = v, name
    assert solved >= 1000, f'only {solved} feasible states out of {trials}'
    assert worst <= TOL, f'worst violation {worst:.3g} in {worst_name}'


def approaching_state(ctl, v):
    """UR5 at its start configuration moving towards the wall (−n) at v m/s."""
    q = ctl.model.neutral()
    st = ctl.model.update(q, np.zeros(ctl.n))
    return q, np.linalg.pinv(st.J) @ (-ctl.normal * v)


def test_generic_breaks_impulsive_bounds_where_impact_aware_keeps_them():
    results = {}
    for form in ('generic', 'impact-aware'):
        ctl = make('ur5', form)
        q, dq = approaching_state(ctl, 0.18)
        out = ctl.step(0.0, q, dq)
        assert out.ok
        results[form] = np.max(np.abs(out.predicted_dtau) / ctl.dtau_max)
    assert results['generic'] > 1.2, results
    assert results['impact-aware'] <= 1.0 + 1e-6, results


def admitted_normal_velocity(bound, robust=True):
    """Largest next-step approach velocity the QP picks under |δτ| ≤ bound, and the closed form.

    The arm starts just below the closed-form limit v* (evaluated at its configuration), so one
    step of "maximise v_n" is enough to reach whatever the QP admits.
    """
    ctl = make('ur5', 'impact-aware', impulsive_torque_max=[bound], robust=robust)
    q = ctl.model.neutral()
    st = ctl.model.update(q, np.zeros(ctl.n))
    imp = ctl.impact_parameters()      # the robust form's c_max and δτ_max / (1 + ρ)
    v_star = max_normal_velocity_closed_form(st.J, st.M_inv, ctl.normal, imp.restitution_max,
                                             DELTA_T, imp.dtau_max)
    q, dq = approaching_state(ctl, 0.97 * v_star)
    out = ctl.step(0.0, q, dq)
    assert out.ok, out.status
    st = ctl.model.update(q, dq)
    return float(-ctl.normal @ st.J @ (dq + out.ddq * DT)), v_star


@pytest.mark.parametrize('robust', [True, False])
def test_largest_admitted_normal_velocity_matches_closed_form_and_scales_linearly(robust):
    bounds = [50.0, 100.0, 200.0]
    admitted = []
    for bound in bounds:
        v_qp, v_star = admitted_normal_velocity(bound, robust)
        assert abs(v_qp - v_star) / v_star <= 0.02, (bound, v_qp, v_star)
        admitted.append(v_qp)
    per_newton_metre = np.array(admitted) / np.array(bounds)
    assert np.ptp(per_newton_metre) / per_newton_metre.mean() <= 0.02, per_newton_metre


def test_infeasible_state_gives_bounded_fallback_then_recovers():
    # A budget of 10 x 10 iterations: a 5-outer-iteration budget no longer solves the cold
    # start at rest once the link-clearance rows are in (10 proxsuite iterations, 9 without).
    ctl = make('ur5', 'impact-aware', solver_max_iter=10, solver_max_iter_in=10)
    q = ctl.model.neutral()
    dq = 1.5 * ctl.model.limits.dq_max          # beyond the velocity limits: (8) infeasible
    out = ctl.step(0.0, q, dq)
    assert not out.ok and out.status.startswith('fallback:qp')
    assert np.all(np.isfinite(out.tau)) and np.all(np.abs(out.tau) <= ctl.model.limits.tau_max)
    assert out.iterations <= 100
    assert ctl.counters['qp_failures'] == 1
    out = ctl.step(0.005, q, np.zeros(ctl.n))
    assert out.ok


@pytest.mark.parametrize('bad', [np.nan, np.inf])
def test_non_finite_state_is_reported_not_raised(bad):
    ctl = make('ur5', 'impact-aware')
    q = ctl.model.neutral()
    q[2] = bad
    out = ctl.step(0.0, q, np.zeros(ctl.n))
    assert out.status.startswith('fallback:bad_input')
    assert np.all(np.isfinite(out.tau)) and np.all(np.isfinite(out.ddq))
    out = ctl.step(0.0, ctl.model.neutral()[:5], np.zeros(ctl.n))
    assert 'must have 6 values' in out.status


def test_live_reconfiguration_is_validated_and_atomic():
    ctl = make('ur5', 'impact-aware')
    with pytest.raises(ValueError, match=r'\[0.0, 1.0\]'):
        ctl.configure(restitution_max=1.5)
    with pytest.raises(ValueError, match='cannot change'):
        ctl.configure(robot='panda')
    with pytest.raises(ValueError, match='1 or 6 values'):
        ctl.configure(impulsive_torque_max=[1.0, 2.0])
    assert ctl.config.impulsive_torque_max == [200.0]
    ctl.configure(desired_force=80, formulation='generic')   # int for a double: accepted
    assert ctl.config.desired_force == 80.0 and ctl.config.formulation == 'generic'


def test_impact_constraints_only_inside_the_distance_band():
    """impact_band = [s_min, s_max] on s = -nᵀp: outside it (20) is dropped, inside it holds."""
    ctl = make('ur5', 'impact-aware')
    q, dq = approaching_state(ctl, 0.18)
    s = float(-ctl.normal @ ctl.model.update(q, dq).p)
    ratios = {}
    for name, band in (('outside', [s + 0.05, s + 0.5]), ('inside', [s - 0.05, s + 0.5])):
        ctl.configure(impact_band=band)
        ctl.reset()
        out = ctl.step(0.0, q, dq)
        assert out.ok
        ratios[name] = float(np.max(np.abs(out.predicted_dtau) / ctl.dtau_max))
        margin = out.margins['eq20_impulsive_torque']
        assert (margin == float('inf')) == (name == 'outside')
    assert ratios['outside'] > 1.2 and ratios['inside'] <= 1.0 + 1e-6, ratios


def test_solves_stay_within_the_iteration_budget_even_when_infeasible():
    """Infeasible states (velocities beyond the limits, absurd contact force): every solve stops
    at solver_max_iter, reports the failure, and the worst solve time is bounded."""
    rng = np.random.default_rng(5)
    ctl = make('ur5', 'impact-aware', contact=True)      # default budget: 20 x 10 iterations
    worst_time, worst_iter, failures = 0.0, 0, 0
    for k in range(200):
        q = ctl.model.neutral() + rng.normal(0, 0.3, ctl.n)
        dq = rng.uniform(1.0, 2.0, ctl.n) * ctl.model.limits.dq_max * rng.choice([-1, 1], ctl.n)
        f = ctl.normal * rng.uniform(1e3, 5e4)
        ctl.reset()
        out = ctl.step(0.005 * k, q, dq, f)
        failures += not out.ok
        assert np.all(np.isfinite(out.tau)) and np.all(np.abs(out.tau) <= ctl.model.limits.tau_max)
        worst_time = max(worst_time, out.solve_time_s)
        worst_iter = max(worst_iter, out.iterations)
    print(f'infeasible states: {failures}/200 failed, worst solve {worst_time * 1e3:.2f} ms, '
          f'{worst_iter} iterations')
    assert failures >= 150
    # The iteration bound is what bounds the time (the wall-clock figure printed above
    # depends on the machine's load, which a test must not hold).
    assert worst_iter <= 20 * 10


def test_repeated_state_at_the_same_time_is_not_an_impact():
    """A simulator republishing its start state while it waits must not look like a jump."""
    ctl = make('ur5', 'impact-aware', contact=True)
    q, dq = ctl.model.neutral(), np.zeros(ctl.n)
    for _ in range(5):
        out = ctl.step(0.0, q, dq)           # same state, same time, big commanded q̈
        assert out.ok and not out.impact_detected
    assert ctl.phase == 'approach' and ctl.impacts_detected == 0
    # A real jump one period later is detected.
    st = ctl.model.update(q, dq)
    jump = np.linalg.pinv(st.J) @ (ctl.normal * 0.3)
    out = ctl.step(DT, q, dq + jump)
    assert out.impact_detected and ctl.phase == 'contact'


@pytest.mark.parametrize('speed', [0.6, 1.0])
def test_separation_gate_keeps_a_receding_arm_feasible(speed):
    """Moving away from the wall: the paper's (22) reflects the receding velocity into a rebound
    that cannot happen, and its (20) then conflicts with the torque limits; the gate replaces
    (16), (17), (20) by "no approach at the next step", which the solution keeps."""
    paper = make('ur5', 'impact-aware', separation_gate=False)
    q, dq = approaching_state(paper, -speed)
    assert not paper.step(0.0, q, dq).ok
    gated = make('ur5', 'impact-aware')
    out = gated.step(0.0, q, dq)
    assert out.ok and gated.counters['separation_gate_steps'] == 1
    st = gated.model.update(q, dq)
    assert -gated.normal @ st.J @ (dq + out.ddq * DT) <= TOL       # still receding at t+1
    assert out.margins['separating_no_approach'] >= -TOL
    assert out.margins['eq20_impulsive_torque'] == float('inf')    # dropped while receding


def test_fallback_is_damped_capped_rate_limited_and_never_drops_the_arm():
    """τ = g(q) − clip(D q̇, ±r τ_max), moved from the previous command by at most
    FALLBACK_RATE_PER_S τ_max dt; without any state, the previous (measured) torque is held."""
    from impact_qp.core.controller import FALLBACK_RATE_PER_S
    ctl = make('ur5', 'impact-aware')
    lim = ctl.model.limits.tau_max
    ratio = ctl.config.fallback_damping_max_ratio
    q = np.array([0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0])
    st_rest = ctl.model.update(q, np.zeros(6))
    # an absurd velocity: the damping part is capped, not the joints saturated
    st_fast = ctl.model.update(q, np.full(6, 1e6))
    tau = ctl.fallback_torque(st_fast, previous=st_fast.g)
    step = FALLBACK_RATE_PER_S * ctl.config.dt * lim
    damping = st_fast.g - tau
    assert np.all(np.abs(damping) <= np.minimum(ratio * lim, step) + 1e-9), damping / lim
    assert np.all(np.abs(tau) < lim)
    # from zero torque (an arm that was dropped) it climbs to gravity at the rate limit
    tau = np.zeros(6)
    climbed = []
    for _ in range(20):
        tau = ctl.fallback_torque(st_rest, previous=tau)
        climbed.append(tau.copy())
    assert np.max(np.abs(np.diff(np.vstack([np.zeros(6)] + climbed), axis=0)) / lim) <= \
        FALLBACK_RATE_PER_S * ctl.config.dt + 1e-9
    np.testing.assert_allclose(climbed[-1], st_rest.g, atol=1e-9)
    # no usable state ever: hold the measured effort, never zero torque under gravity
    fresh = make('ur5', 'impact-aware')
    held = fresh.fallback_torque(None, previous=st_rest.g)
    np.testing.assert_allclose(held, st_rest.g, atol=1e-12)
    assert np.linalg.norm(held) > 1.0


@pytest.mark.parametrize('force,phase', [(57.0, 'contact'), (0.0, 'approach')])
def test_a_start_with_the_tip_pressing_starts_in_the_contact_phase(force, phase):
    """Started (or reset) while the measured wrench shows contact: the impact is behind, so
    the first step is in the contact phase and regulates the force rather than approaching."""
    ctl = make('ur5', 'impact-aware', contact=True)
    q = np.array([0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0])
    f = force * ctl.normal             # the force of the wall on the tip, along n
    out = ctl.step(0.0, q, np.zeros(6), f)
    assert out.ok and out.phase == phase
    assert ctl.impacts_detected == 0


def _captured_qps():
    """Two QPs the impact-aware controller assembled on the Panda (feasibility, seed 7,
    pybullet) at t = 1.005 and 1.015 s, after the impact's rebound."""
    from pathlib import Path

    from impact_qp.core.qp import QPProblem
    data = np.load(Path(__file__).parent / 'data' / 'panda_seed7_false_infeasible_qps.npz')
    return [QPProblem(H=data[f'{k}_H'], g=data[f'{k}_g'], A=data[f'{k}_A'], b=data[f'{k}_b'],
                      C=data[f'{k}_C'], l=data[f'{k}_l'], u=data[f'{k}_u'], inequalities=[],
                      equalities=[]) for k in ('a', 'b')]


@pytest.mark.parametrize('index', [0, 1])
def test_a_feasible_qp_is_solved_not_declared_infeasible(index):
    """proxsuite's primal-infeasibility test (0.8.0, pinned) declared these feasible QPs
    infeasible at its first or second iteration (its support term has the sign of lᵀ[dz]₋
    wrong). A Chebyshev ball of radius 2.17 fits in their feasible set (HiGHS), so the
    solver must solve them, and solve their mirror image (C, l, u) → (−C, −u, −l) alike."""
    from impact_qp.core.qp import ProxQPSolver
    prob = _captured_qps()[index]
    mirror = dataclasses.replace(prob, C=-prob.C, l=-prob.u, u=-prob.l)
    xs = []
    for p in (prob, mirror):
        solver = ProxQPSolver(p.H.shape[0], p.A.shape[0], p.C.shape[0])
        res = solver.solve(p)
        assert res.ok, res.status
        assert res.max_violation <= 1e-6
        xs.append(res.x)
    np.testing.assert_allclose(xs[0], xs[1], atol=1e-6)
