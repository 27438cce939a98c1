# SPDX-License-Identifier: BSD-3-Clause
"""Assembly of the generic QP (10) and the impact-aware QP (23), and their proxsuite solver.

Both formulations share one decision vector and one row layout (see :mod:`impact_qp.core.layout`):
rows a formulation does not use get infinite bounds, so proxsuite is initialised once, then only
updated and warm-started (explicitly: its default initial guess is not a warm start).

:func:`assemble_problem` builds the QP from scratch, the straightforward reading of (10) and
(23). :class:`QPAssembly` builds the same QP every control step into arrays allocated once:
the blocks that depend only on the layout and the periods are written when those change,
the rest in place: the state's rows of (7)-(9), (16), (17), (20)-(22) in one call of
:func:`state_rows`, which runs the kernels those equations' functions in
:mod:`~impact_qp.core.constraints` run (:mod:`impact_qp.core.jit`), the other rows and the
tasks by those functions given ``out``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import List, Optional, Sequence

import numpy as np
import proxsuite

from impact_qp.core import constraints as cons
from impact_qp.core.errors import ConfigurationError
from impact_qp.core.impact_model import (check_impact_duration, impact_matrices_into,
                                         jump_model_code, unit_normal)
from impact_qp.core.jit import all_finite, kernel
from impact_qp.core.layout import INF, Layout
from impact_qp.core.robot_model import DynamicsState, JointLimits
from impact_qp.core.tasks import Regularization, Task

FORMULATIONS = ('generic', 'impact-aware')


@dataclasses.dataclass
class ImpactParameters:
    """Parameters of the impact model and of the constraints built on it."""

    normal: np.ndarray                  # outward surface normal n (unit)
    restitution_max: float = 0.8        # c̄, upper bound of the restitution interval
    impact_duration: float = 0.005      # δt [s]
    dtau_max: Optional[np.ndarray] = None   # impulsive torque bounds |δτ| ≤ δτ_max [Nm]
    mu: float = 0.7                     # friction coefficient of the cone
    n_generators: int = 4               # N_c
    jump_model: str = 'paper'           # see impact_model.JUMP_MODELS
    literal_eq16_17: bool = False       # the paper's printed (16)-(17)


@dataclasses.dataclass
class QPProblem:
    """One QP in proxsuite's form, with the named rows it came from (for margins)."""

    H: np.ndarray
    g: np.ndarray
    A: np.ndarray
    b: np.ndarray
    C: np.ndarray
    l: np.ndarray
    u: np.ndarray
    inequalities: List[cons.Rows]
    equalities: List[cons.Equality]
    group_starts: Optional[np.ndarray] = None   # first row of each inequality group

    def copy(self) -> 'QPProblem':
        """A copy whose arrays do not change with a later in-place assembly."""
        return dataclasses.replace(self, H=self.H.copy(), g=self.g.copy(), A=self.A.copy(),
                                   b=self.b.copy(), C=self.C.copy(), l=self.l.copy(),
                                   u=self.u.copy())

    def slack(self, x: np.ndarray, Cx: Optional[np.ndarray] = None) -> np.ndarray:
        """Row-wise min(C x − l, u − C x): negative where a row is violated."""
        if Cx is None:
            Cx = self.C @ x
        out = np.empty(Cx.shape[0])
        row_slack(self.l, self.u, Cx, out)
        return out

    def margins(self, x: np.ndarray, Cx: Optional[np.ndarray] = None,
                slack: Optional[np.ndarray] = None,
                eq_residual: Optional[float] = None) -> dict:
        """Smallest slack per constraint group (inf when inactive) and equality residuals.

        ``Cx``, ``slack`` or ``eq_residual`` (the largest |A x − b| when there is one equality
        group) may pass what the solver already computed.
        """
        if slack is None:
            slack = self.slack(x, Cx)
        starts = self.group_starts
        if starts is None:
            starts = np.cumsum([0] + [r.C.shape[0] for r in self.inequalities[:-1]])
        mins = np.minimum.reduceat(slack, starts).tolist()
        big = 0.5 * INF
        out = {rows.name: (v if v < big else math.inf)
               for rows, v in zip(self.inequalities, mins)}
        if eq_residual is not None and len(self.equalities) == 1:
            out[self.equalities[0].name + '_residual'] = eq_residual
            return out
        for eq in self.equalities:
            out[eq.name + '_residual'] = eq.residual(x)
        return out


def assemble_problem(layout: Layout, st: DynamicsState, lim: JointLimits, dt: float,
                     tasks: Sequence[Task], reg: Regularization, imp: ImpactParameters,
                     formulation: str, contact_active: bool, f_measured: np.ndarray,
                     impact_constraints_active: bool = True,
                     K: Optional[np.ndarray] = None, separating: bool = False,
                     clearance: Optional[cons.Rows] = None,
                     delayed: Sequence[Optional[DynamicsState]] = ()) -> QPProblem:
    """Build H, g, A, b, C, l, u for the generic (10) or the impact-aware (23) QP.

    Row order is fixed: (7), (8), torque ((9) or (21)), (16), (17), (20), λ ≥ 0, the separation
    gate's row, the robust form's delay rows (3n per entry of ``delayed``: the state a command
    acts from when it is 1, 2, ... periods late, or None where it is not known, see
    :func:`~impact_qp.core.constraints.impact_limits_after_delay`; active with (16)-(20)),
    then ``clearance`` when given (the link-clearance rows of
    :func:`~impact_qp.core.constraints.link_clearance_velocity_damper`, built by the caller, which
    keeps their number fixed); equality (22).
    Generic: (9) with the measured force, (16)/(17)/(20) inactive; (22) still predicts δq̇.
    Impact-aware: (21) with K λ; (16)/(17)/(20) active unless ``impact_constraints_active`` is
    false (the paper's "remove these constraints when far from contact") or ``separating``
    is true: then :func:`~impact_qp.core.constraints.no_approach_next_step` replaces them.
    """
    if formulation not in FORMULATIONS:
        raise ConfigurationError(f'formulation {formulation!r} unknown; choose {FORMULATIONS}')
    if K is None:
        K = cons.friction_cone_generators(imp.normal, imp.mu, imp.n_generators)
    G, B, T19 = impact_matrices(st, imp)
    dtau_max = np.asarray(imp.dtau_max, dtype=float)
    generic = formulation == 'generic'
    eq16 = cons.position_limits_under_jump_eq16(layout, st, lim, dt, imp.literal_eq16_17)
    eq17 = cons.velocity_limits_under_jump_eq17(layout, st, lim, dt, imp.literal_eq16_17)
    eq20 = cons.impulsive_torque_limits_eq20(layout, st, imp.normal, imp.restitution_max,
                                             imp.impact_duration, dt, -dtau_max, dtau_max,
                                             imp.jump_model, G, T=T19)
    gated = not generic and impact_constraints_active and separating
    if generic or not impact_constraints_active or gated:
        eq16, eq17, eq20 = eq16.deactivated(), eq17.deactivated(), eq20.deactivated()
    gate = (cons.no_approach_next_step(layout, st, imp.normal, dt) if gated
            else cons.no_approach_next_step_inactive(layout))
    torque = (cons.torque_limits_eq9(layout, st, lim, f_measured if contact_active
                                     else np.zeros(3)) if generic
              else cons.torque_limits_eq21(layout, st, lim, K))
    ineq = [cons.joint_position_limits_eq7(layout, st, lim, dt),
            cons.joint_velocity_limits_eq8(layout, st, lim, dt),
            torque, eq16, eq17, eq20,
            cons.friction_cone_weights(layout, contact_active), gate]
    impact_rows_on = not generic and impact_constraints_active and not gated
    for st_d in delayed:
        if st_d is None or not impact_rows_on:
            ineq.append(cons.impact_limits_after_delay_inactive(layout))
        else:
            _, B_d, T_d = impact_matrices(st_d, imp)
            ineq.append(cons.impact_limits_after_delay(layout, st_d, lim, T_d, B_d, dt,
                                                       -dtau_max, dtau_max))
    if clearance is not None:
        ineq.append(clearance)
    eqs = [cons.jump_prediction_eq22(layout, st, B, dt)]

    # Objective: sum_i w_i ||A_i x - b_i||^2 + x'Qx + sum_j w_j g_j'x, as 1/2 x'Hx + g'x.
    # The least-squares rows are stacked, scaled by sqrt(2 w_i), so H and g take one product.
    H = reg.hessian(layout)
    g = np.zeros(layout.size)
    rows, rhs = [], []
    for task in tasks:
        if task.weight == 0.0:
            continue
        ls = task.least_squares(layout, st)
        if ls is not None:
            scale = math.sqrt(2.0 * task.weight)
            rows.append(scale * ls[0])
            rhs.append(scale * ls[1])
        lin = task.linear(layout, st)
        if lin is not None:
            g += task.weight * lin
    if rows:
        R, r = np.concatenate(rows), np.concatenate(rhs)
        H, ls_g = np.empty_like(H), np.empty(layout.size)
        least_squares_objective(R, r, np.ones(R.shape[0]), reg.hessian(layout), H, ls_g)
        g += ls_g
    else:
        H = H.copy()
    starts = layout.constant(('group_starts',) + tuple(r.C.shape[0] for r in ineq),
                             lambda: np.cumsum([0] + [r.C.shape[0] for r in ineq[:-1]]))
    return QPProblem(H=H, g=g, A=np.concatenate([e.A for e in eqs]),
                     b=np.concatenate([e.b for e in eqs]),
                     C=np.concatenate([r.C for r in ineq]),
                     l=np.concatenate([r.lb for r in ineq]),
                     u=np.concatenate([r.ub for r in ineq]), inequalities=ineq, equalities=eqs,
                     group_starts=starts)


@kernel
def least_squares_objective(R, r, scale, Q2, H, g):
    """½ xᵀ H x + gᵀ x of Σ_k (scale_k (R_k x − r_k))² + ½ xᵀ Q2 x into H and g: H = Q2 +
    (S R)ᵀ (S R) and g = −(S R)ᵀ (S r), S = diag(scale); R's rows are the tasks' A rows, the
    scales √(2 w) of their weights."""
    rows, nx = R.shape
    for i in range(nx):
        acc = 0.0
        for k in range(rows):
            acc -= scale[k] * R[k, i] * (scale[k] * r[k])
        g[i] = acc
        for j in range(i, nx):
            acc = 0.0
            for k in range(rows):
                acc += scale[k] * R[k, i] * (scale[k] * R[k, j])
            H[i, j] = acc + Q2[i, j]
            H[j, i] = acc + Q2[j, i]


@kernel
def state_rows(q, dq, M, N, J, M_inv, normal, restitution, impact_duration, jump_model, dt,
               literal, position, velocity, torque, dtau_min, dtau_max, K, force, generic,
               impact_rows, G, JtGJ, B, T, C, LU, A, b):
    """The rows of a step that depend on the state, into the QP's C, LU = [l; u], A and b,
    by the kernels of :mod:`~impact_qp.core.constraints` (each the one source of its
    equation): G, Jᵀ G J, B, T of the impact model, then (7), (8), the torque rows ((9) with
    ``force`` when ``generic``, else (21) with K), (20), (16) and (17) (±INF when
    ``impact_rows`` is false: (20)'s matrix is kept), (22). The rows and columns are those of
    :class:`QPAssembly` (row groups of n in the order above, x = [q̈, δq̇, λ]); the constant
    blocks are written by :func:`assemble_problem`. False where M_eq does not exist.
    """
    n = q.shape[0]
    if not impact_matrices_into(J, M_inv, normal, restitution, impact_duration, jump_model,
                                G, JtGJ, B, T):
        return False
    cons.position_bounds_ahead(q, dq, dt, position, LU[:, :n])
    cons.bounds_less(velocity, dq, LU[:, n:2 * n])
    if generic:
        cons.torque_rows_eq9(M, N, J, force, torque, C[2 * n:3 * n, :n], LU[:, 2 * n:3 * n])
    else:
        cons.torque_rows_eq21(M, N, J, K, torque, C[2 * n:3 * n, :n],
                              C[2 * n:3 * n, 2 * n:2 * n + K.shape[1]], LU[:, 2 * n:3 * n])
    cons.impulsive_torque_rows_eq20(T, dq, dt, dtau_min, dtau_max, C[5 * n:6 * n, :n],
                                    LU[0, 5 * n:6 * n], LU[1, 5 * n:6 * n])
    if not impact_rows:
        LU[0, 3 * n:6 * n] = -INF
        LU[1, 3 * n:6 * n] = INF
    elif literal:
        cons.position_bounds_literal_eq16(q, position, dt, LU[:, 3 * n:4 * n])
        cons.bounds_less(velocity, dq, LU[:, 4 * n:5 * n])
    else:
        cons.position_bounds_ahead(q, dq, 2.0 * dt, position, LU[:, 3 * n:4 * n])
        cons.bounds_less(velocity, dq, LU[:, 4 * n:5 * n])
    cons.jump_rows_eq22(B, dq, dt, A[:, :n], b)
    return True


def impact_matrices(st: DynamicsState, imp: ImpactParameters, out=None):
    """(G, B, T): the impulse map, B of (22) and T of (19) at one state, sharing Jᵀ G J
    (written into ``out`` = (G, JᵀGJ, B, T) when given)."""
    code = jump_model_code(imp.jump_model)
    check_impact_duration(imp.impact_duration)
    if out is None:
        n = st.J.shape[1]
        out = (np.empty((3, 3)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)))
    G, JtGJ, B, T19 = out
    if not impact_matrices_into(st.J, st.M_inv, unit_normal(imp.normal),
                                float(imp.restitution_max), float(imp.impact_duration), code,
                                G, JtGJ, B, T19):
        raise np.linalg.LinAlgError('singular 3x3 matrix (contact Jacobian rank-deficient)')
    return G, B, T19


class QPAssembly:
    """The QP of :func:`assemble_problem`, assembled in place into arrays allocated once.

    :meth:`assemble` takes the same arguments and gives the same matrices; the
    :class:`QPProblem` it returns is the same object every call, overwritten by the next one
    (:meth:`QPProblem.copy` keeps one). Whenever the periods, (16)/(17)'s form or the
    formulation change, one call of :func:`assemble_problem` writes every block, the constant
    ones included; other calls rewrite only what depends on the state. The inequality groups
    are those of :func:`assemble_problem` with ``n_clearance`` clearance rows, which the
    caller may write directly into :attr:`clearance_rows`.
    """

    def __init__(self, layout: Layout, n_clearance: int, n_delayed: int = 0) -> None:
        n, nx = layout.n, layout.size
        sizes = [n] * 6 + [layout.n_generators, 1] + [3 * n] * n_delayed + [n_clearance]
        starts = np.cumsum([0] + sizes)
        self.layout = layout
        self.H, self.g = np.zeros((nx, nx)), np.zeros(nx)
        self.A, self.b = np.zeros((n, nx)), np.zeros(n)
        self.C, LU = np.zeros((starts[-1], nx)), np.zeros((2, starts[-1]))
        self._groups = [cons.Rows('', self.C[a:z], LU[0, a:z], LU[1, a:z], LU[:, a:z])
                        for a, z in zip(starts[:-1], starts[1:])]
        (self._eq7, self._eq8, self._torque, self._eq16, self._eq17, self._eq20,
         self._lambda, self._gate) = self._groups[:8]
        self._delayed = self._groups[8:8 + n_delayed]
        self.clearance_rows = self._groups[-1]
        self._LU = LU
        self._eq22 = cons.Equality('eq22_jump_prediction', self.A, self.b)
        groups = list(self._groups) if n_clearance else self._groups[:-1]
        self.problem = QPProblem(self.H, self.g, self.A, self.b, self.C, LU[0], LU[1],
                                 inequalities=groups, equalities=[self._eq22],
                                 group_starts=starts[:len(groups)].copy())
        self._key = None
        self._state = {}          # what the last call left in rows written only on change
        self._dtau = (None, None, None)
        self._zero_force = np.zeros(3)
        self._impact, self._impact_delayed = (
            (np.empty((3, 3)), np.empty((n, n)), np.empty((n, n)), np.empty((n, n)))
            for _ in range(2))
        # objective: stacked least-squares rows R, right-hand sides r (see _objective)
        self._tasks = None

    def assemble(self, layout: Layout, st: DynamicsState, lim: JointLimits, dt: float,
                 tasks: Sequence[Task], reg: Regularization, imp: ImpactParameters,
                 formulation: str, contact_active: bool, f_measured: np.ndarray,
                 impact_constraints_active: bool = True, K: Optional[np.ndarray] = None,
                 separating: bool = False,
                 clearance: Optional[cons.Rows] = None,
                 delayed: Sequence[Optional[DynamicsState]] = ()) -> QPProblem:
        """:func:`assemble_problem` in place (same arguments, same QP)."""
        key = (dt, imp.literal_eq16_17, formulation)
        if key != self._key:
            return self._rebuild(key, layout, st, lim, dt, tasks, reg, imp, formulation,
                                 contact_active, f_measured, impact_constraints_active, K,
                                 separating, clearance, delayed)
        if K is None:
            K = cons.friction_cone_generators(imp.normal, imp.mu, imp.n_generators)
        generic = formulation == 'generic'
        dtau = self._dtau
        if dtau[0] is not imp.dtau_max:
            high = np.asarray(imp.dtau_max, dtype=float)
            dtau = self._dtau = (imp.dtau_max, -high, high)
        gated = not generic and impact_constraints_active and separating
        impact_rows_on = not (generic or not impact_constraints_active or gated)
        # (7), (8), the torque rows, (16), (17), (20) and (22) with G, B, T, in one kernel
        check_impact_duration(imp.impact_duration)
        G, JtGJ, B, T19 = self._impact
        if not state_rows(st.q, st.dq, st.M, st.N, st.J, st.M_inv, unit_normal(imp.normal),
                          float(imp.restitution_max), float(imp.impact_duration),
                          jump_model_code(imp.jump_model), float(dt), imp.literal_eq16_17,
                          lim.bounds('position'), lim.bounds('velocity'), lim.bounds('torque'),
                          dtau[1], dtau[2], K, f_measured if contact_active and generic
                          else self._zero_force, generic, impact_rows_on, G, JtGJ, B, T19,
                          self.C, self._LU, self.A, self.b):
            raise np.linalg.LinAlgError('singular 3x3 matrix (contact Jacobian rank-deficient)')
        for st_d, rows in zip(delayed, self._delayed):
            if st_d is None or not impact_rows_on:
                cons.impact_limits_after_delay_inactive(layout, out=rows)
            else:
                _, B_d, T_d = impact_matrices(st_d, imp, self._impact_delayed)
                cons.impact_limits_after_delay(layout, st_d, lim, T_d, B_d, dt, dtau[1],
                                               dtau[2], out=rows)
        state = self._state
        if state['contact'] is not contact_active:
            cons.friction_cone_weights(layout, contact_active, out=self._lambda)
            state['contact'] = contact_active
        if gated:
            cons.no_approach_next_step(layout, st, imp.normal, dt, out=self._gate)
        elif state['gated']:
            cons.no_approach_next_step_inactive(layout, out=self._gate)
        state['gated'] = gated
        if clearance is not None and clearance is not self.clearance_rows:
            self._copy_rows(clearance, self.clearance_rows)
        self._objective(layout, st, tasks, reg)
        return self.problem

    @staticmethod
    def _copy_rows(src: cons.Rows, dst: cons.Rows) -> None:
        dst.C[...] = src.C
        dst.lb[...] = src.lb
        dst.ub[...] = src.ub

    def _rebuild(self, key, layout, st, lim, dt, tasks, reg, imp, formulation, contact_active,
                 f_measured, impact_constraints_active, K, separating, clearance,
                 delayed) -> QPProblem:
        """Write every block from :func:`assemble_problem` (periods or formulation changed)."""
        ref = assemble_problem(layout, st, lim, dt, tasks, reg, imp, formulation,
                               contact_active, f_measured, impact_constraints_active, K,
                               separating, clearance, delayed)
        if ref.C.shape != self.C.shape:
            raise ConfigurationError(f'QP rows changed: expected {self.C.shape[0]}, got '
                                     f'{ref.C.shape[0]}')
        for src, dst in zip(ref.inequalities, self._groups):
            self._copy_rows(src, dst)
            dst.name = src.name
        for name in ('H', 'g', 'A', 'b'):
            getattr(self, name)[...] = getattr(ref, name)
        self._key = key
        self._state = {'contact': contact_active,
                       'gated': not formulation == 'generic' and impact_constraints_active
                       and separating}
        self._tasks = None
        return self.problem

    def _objective(self, layout: Layout, st: DynamicsState, tasks: Sequence[Task],
                   reg: Regularization) -> None:
        """H and g of assemble_problem's objective: ½ xᵀ (Q + Σ 2 wᵢ AᵢᵀAᵢ) x − Σ 2 wᵢ bᵢᵀAᵢ x
        + Σ wⱼ gⱼᵀ x, with the tasks' rows stacked in R (constant blocks written once)."""
        weights = tuple(task.weight for task in tasks)
        if tasks is not self._tasks or weights != self._weights:
            self._setup_objective(layout, st, tasks, weights)
        for task, out in self._ls:
            task.least_squares(layout, st, out=out)
        H, g = self.H, self.g
        if self._ls:
            least_squares_objective(self._R, self._r, self._scale, reg.hessian(layout), H, g)
        else:
            H[...] = reg.hessian(layout)
            g[...] = 0.0
        lin = self._lin_out
        for task, weight in self._lin:
            task.linear(layout, st, out=lin)
            lin *= weight
            g += lin

    def _setup_objective(self, layout, st, tasks, weights) -> None:
        """Stack the least-squares rows of a task list (constant blocks included) once."""
        blocks, scales, self._lin = [], [], []
        for task in tasks:
            if task.weight == 0.0:
                continue
            ls = task.least_squares(layout, st)
            if ls is not None:
                blocks.append((task, np.array(ls[0], dtype=float)))
                scales.append(np.full(ls[0].shape[0], math.sqrt(2.0 * task.weight)))
            if task.linear(layout, st) is not None:
                self._lin.append((task, task.weight))
        rows = sum(A.shape[0] for _, A in blocks)
        self._R = np.zeros((rows, layout.size))
        self._r = np.zeros(rows)
        self._scale = np.concatenate(scales) if scales else np.zeros(0)
        self._ls, start = [], 0
        for task, A in blocks:
            stop = start + A.shape[0]
            self._R[start:stop] = A
            self._ls.append((task, (self._R[start:stop], self._r[start:stop])))
            start = stop
        self._lin_out = np.zeros(layout.size)
        self._tasks, self._weights = tasks, weights


@dataclasses.dataclass
class SolveResult:
    """Outcome of one solve: ``ok`` only if proxsuite says solved and the rows hold."""

    ok: bool
    status: str
    x: Optional[np.ndarray]
    iterations: int
    solve_time_s: float
    max_violation: float
    Cx: Optional[np.ndarray] = None
    slack: Optional[np.ndarray] = None    # QPProblem.slack at x
    eq_residual: float = math.inf           # max |A x − b|
    retried: bool = False                   # a failed warm solve was retried cold


class ProxQPSolver:
    """proxsuite dense QP of fixed size: ``init`` once, then ``update`` + warm start."""

    def __init__(self, n_x: int, n_eq: int, n_in: int, eps_abs: float = 1e-8,
                 max_iter: int = 20, max_iter_in: int = 10,
                 check_tolerance: float = 1e-6) -> None:
        self.dims = (n_x, n_eq, n_in)
        self.eps_abs = eps_abs
        self.max_iter = max_iter
        self.max_iter_in = max_iter_in
        self.check_tolerance = check_tolerance
        self._qp = None
        self._settings = None
        self.solves = 0
        self.retries = 0          # failed warm solves retried cold
        self.last_complementarity = math.inf   # of the last solve (see complementarity)

    def _new_qp(self, backend=None):
        # The primal-dual factorisation, named: proxsuite's automatic choice switches to its
        # primal one (H + ρI + CᵀC/μ) once the rows outnumber the variables enough (for the
        # UR5's 16 variables and 6 equalities at 48 inequality rows, the count with link
        # clearance; 47 keep the primal-dual one), and on these QPs the primal one takes 6
        # iterations where the primal-dual one takes 2-3, whether the added rows bind or not
        # (bench/bench_qp_floor.py passes another ``backend`` to compare).
        qp = proxsuite.proxqp.dense.QP(*self.dims, False, _DENSE_HESSIAN,
                                       _PRIMAL_DUAL if backend is None else backend)
        qp.settings.eps_abs = self.eps_abs
        qp.settings.eps_rel = 0.0
        qp.settings.max_iter = self.max_iter          # outer (proximal) iterations
        qp.settings.max_iter_in = self.max_iter_in    # inner iterations per outer one
        qp.settings.verbose = False
        qp.settings.eps_primal_inf = NO_INFEASIBILITY_CERTIFICATE
        return qp

    def reset(self) -> None:
        """Forget the warm start (after a failure, the next solve starts cold)."""
        self._qp = None

    def solve(self, prob: QPProblem) -> SolveResult:
        """Solve warm-started; a failed warm solve is retried once from a cold start.

        A warm start far from the new solution (the first step after an impact, say) can end in
        MAX_ITER within the iteration budget where a cold start solves; the retry costs a
        second budget only on such steps (proxsuite's infeasibility test is off:
        NO_INFEASIBILITY_CERTIFICATE).
        """
        warm = self._qp is not None
        res = self._solve_once(prob)
        if res.ok or not warm:
            return res
        retry = self._solve_once(prob)           # _solve_once reset the solver: cold now
        self.retries += 1
        return dataclasses.replace(retry, solve_time_s=res.solve_time_s + retry.solve_time_s,
                                   iterations=res.iterations + retry.iterations, retried=True,
                                   status=retry.status if retry.ok else
                                   f'{retry.status} (warm: {res.status})')

    def _solve_once(self, prob: QPProblem) -> SolveResult:
        t0 = time.perf_counter()
        if prob.H.shape[0] != self.dims[0] or prob.C.shape[0] != self.dims[2]:
            raise ConfigurationError(f'QP dimensions changed: expected {self.dims}, got '
                                     f'{(prob.H.shape[0], prob.A.shape[0], prob.C.shape[0])}')
        qp = self._qp
        if qp is not None and self._settings != (self.max_iter, self.max_iter_in, self.eps_abs):
            self.reset()                               # settings changed live
            qp = None
        if qp is None:
            qp = self._qp = self._new_qp()
            self._settings = (self.max_iter, self.max_iter_in, self.eps_abs)
            qp.init(prob.H, prob.g, prob.A, prob.b, prob.C, prob.l, prob.u)
            qp.settings.initial_guess = _COLD_START   # only the first solve after init
            qp.solve()
            qp.settings.initial_guess = _WARM_START
        else:
            qp.update(prob.H, prob.g, prob.A, prob.b, prob.C, prob.l, prob.u)
            qp.solve()
        res = qp.results
        status = res.info.status
        x = np.array(res.x, dtype=float)
        elapsed = time.perf_counter() - t0
        self.solves += 1
        solved = status == _SOLVED
        Cx = slack = None
        violation = eq_residual = self.last_complementarity = math.inf
        if all_finite(x):
            # fresh arrays: the step's output keeps them
            Cx, slack = np.empty(prob.C.shape[0]), np.empty(prob.C.shape[0])
            eq_residual, violation, self.last_complementarity = solution_check(
                prob.C, prob.l, prob.u, prob.A, prob.b, x, res.z, Cx, slack)
        ok = bool(solved and violation <= self.check_tolerance)
        name = _status_name(status)
        if solved and not ok:
            name = 'PROXQP_SOLVED_BUT_VIOLATED'
        elif ok and self.last_complementarity > COMPLEMENTARITY_TOLERANCE:
            # Stationary and feasible, but a row the solution does not touch keeps a multiplier:
            # not the optimum (seen after warm starts: an objective 3119 against -38.8).
            ok = False
            name = 'PROXQP_SOLVED_BUT_NOT_COMPLEMENTARY'
        if not ok:
            self.reset()
        return SolveResult(ok=ok, status=name, x=x if ok else None,
                           iterations=int(res.info.iter), solve_time_s=elapsed,
                           max_violation=float(violation), Cx=Cx if ok else None,
                           slack=slack if ok else None, eq_residual=eq_residual)


# proxsuite's primal-infeasibility test is switched off (a negative tolerance: its
# ‖Aᵀdy + Cᵀdz‖ ≤ tol·‖(dy, dz)‖ never holds). In proxsuite 0.8.0, the version pinned
# (dense/utils.hpp, global_primal_residual_infeasibility), the support term is computed as
# uᵀ[dz]₊ − lᵀmin(dz, 0), where the certificate its own comment states, uᵀ[dz]₊ − lᵀ[−dz]₊,
# is uᵀ[dz]₊ + lᵀmin(dz, 0): the test is not invariant under the mirror image
# (C, l, u) → (−C, −u, −l) and declares feasible QPs infeasible: on the Panda (feasibility,
# seeds 7 and 16) every post-impact failure was such a QP, with a Chebyshev ball of radius
# 2.17 in its feasible set, solved in 4-24 iterations with the test off. An infeasible QP now
# ends at max_iter, and solution_check rejects it.
NO_INFEASIBILITY_CERTIFICATE = -1.0

# Largest |z_i| × min(gap_i, 1) accepted, gap_i the relative distance of row i from the bound
# its multiplier z_i presses on (see complementarity). Converged solves stay below 1e-5 (3 s
# runs of each scenario); the wrong solve it was written for had 3.6e3.
COMPLEMENTARITY_TOLERANCE = 1e-4
ACTIVE_GAP = 1e-5       # a row this close to its bound, relative to max(1, |bound|), is active


def complementarity(prob: QPProblem, Cx: np.ndarray, z: np.ndarray) -> float:
    """max_i |z_i| · min(gap_i, 1) over rows off their bound, gap_i the distance from the
    bound over max(1, |bound|) and off meaning above ``ACTIVE_GAP``: 0 at an optimum of the QP
    (KKT complementarity).

    proxsuite's sign convention: z_i > 0 presses on the upper bound u_i, z_i < 0 on the lower
    bound l_i. Its own stopping test checks stationarity and feasibility; a warm start can end
    at a stationary feasible point whose multipliers sit on rows it has left (the multiplier of
    a row that was active a step earlier), which is not the optimum of a convex QP.
    """
    return complementarity_of_rows(prob.l, prob.u, Cx, np.asarray(z, dtype=float))


@kernel
def complementarity_of_rows(lower, upper, Cx, z):
    """:func:`complementarity` of the rows lower ≤ Cx ≤ upper with multipliers z."""
    worst = 0.0
    for i in range(z.shape[0]):
        on_upper = z[i] > 0.0
        bound = upper[i] if on_upper else lower[i]
        gap = (bound - Cx[i] if on_upper else Cx[i] - bound) / max(1.0, abs(bound))
        gap = min(gap, 1.0)
        if gap <= ACTIVE_GAP:            # rows on their bound are active
            gap = 0.0
        worst = max(worst, abs(z[i]) * gap)
    return worst


@kernel
def row_slack(lower, upper, Cx, out):
    """min(C x − lower, upper − C x) row by row into ``out``: negative where a row is
    violated."""
    for i in range(Cx.shape[0]):
        out[i] = min(Cx[i] - lower[i], upper[i] - Cx[i])


@kernel
def solution_check(C, lower, upper, A, b, x, z, Cx, slack):
    """Cx and the slack of a solution x into ``Cx`` and ``slack``; returns (the largest
    |A x − b|, the largest violation of any row or equality, :func:`complementarity`)."""
    for i in range(C.shape[0]):
        acc = 0.0
        for j in range(x.shape[0]):
            acc += C[i, j] * x[j]
        Cx[i] = acc
    row_slack(lower, upper, Cx, slack)
    eq_residual = 0.0
    for i in range(A.shape[0]):
        acc = 0.0
        for j in range(x.shape[0]):
            acc += A[i, j] * x[j]
        eq_residual = max(eq_residual, abs(acc - b[i]))
    violation = max(0.0, eq_residual)
    for i in range(slack.shape[0]):
        violation = max(violation, -slack[i])
    return eq_residual, violation, complementarity_of_rows(lower, upper, Cx, z)


_SOLVED = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
_DENSE_HESSIAN = proxsuite.proxqp.dense.HessianType.Dense
_PRIMAL_DUAL = proxsuite.proxqp.dense.DenseBackend.PrimalDualLDLT
_COLD_START = proxsuite.proxqp.InitialGuess.EQUALITY_CONSTRAINED_INITIAL_GUESS
_WARM_START = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
_STATUS_NAMES = {}


def _status_name(status) -> str:
    """'PROXQP_SOLVED' etc. for a proxsuite status (pybind's str() costs a few µs)."""
    name = _STATUS_NAMES.get(status)
    if name is None:
        name = _STATUS_NAMES[status] = str(status).split('.')[-1]
    return name
