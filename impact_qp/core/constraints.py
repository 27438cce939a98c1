# SPDX-License-Identifier: BSD-3-Clause
"""Constraints of the generic QP (10) and the impact-aware QP (23), one function per equation.

Each function returns rows on the whole decision vector x (see :mod:`impact_qp.core.layout`): an
inequality :class:`Rows` (C, lb, ub) with lb ≤ C x ≤ ub, or an equality :class:`Equality`
(A, b) with A x = b. Inputs are the :class:`~impact_qp.core.robot_model.DynamicsState` at t_k, the
limits and the periods: Δt (control period) and δt (impact duration), kept apart.

Every function takes an optional ``out``: rows of a preallocated QP (see
:class:`~impact_qp.core.qp.QPAssembly`) to write into instead of allocating. With ``out``, the
blocks of C that depend only on the layout and the periods (identities scaled by Δt, zeros)
are not written again: the caller wrote them once (it assembles once without ``out`` whenever
the layout, the periods or the formulation change). Without ``out`` the rows are built whole,
the straightforward reference that :func:`~impact_qp.core.qp.assemble_problem` stacks.

The arithmetic that changes with the state sits in a kernel below the function (numba,
:mod:`impact_qp.core.jit`), its one source: the function calls it on its rows, and
:func:`~impact_qp.core.qp.state_rows` calls the same kernels on the QP's arrays.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.impact_model import impulsive_torque_matrix_eq19, unit_normal
from impact_qp.core.jit import kernel
from impact_qp.core.layout import INF, Layout
from impact_qp.core.robot_model import DynamicsState, JointLimits


@dataclasses.dataclass
class Rows:
    """Inequality rows lb ≤ C x ≤ ub, named after the equation they implement.

    ``lu`` is the 2 × m array whose rows are lb and ub (both bounds in one write), when the
    bounds are stored that way (always for rows built here or in a preallocated QP).
    """

    name: str
    C: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    lu: Optional[np.ndarray] = dataclasses.field(default=None, repr=False, compare=False)

    @classmethod
    def new(cls, name: str, C: np.ndarray) -> 'Rows':
        """Rows with matrix C and uninitialised bounds, stored as one 2 × m array."""
        lu = np.empty((2, C.shape[0]))
        return cls(name, C, lu[0], lu[1], lu)

    def deactivated(self) -> 'Rows':
        """Same rows with infinite bounds (keeps the QP's dimensions)."""
        m = self.C.shape[0]
        return Rows(self.name, self.C, _unbounded(-m), _unbounded(m))

    def deactivate(self) -> None:
        """Set the bounds to ±inf in place."""
        self.lu[...] = _unbounded_pair(self.C.shape[0])


_UNBOUNDED = {}


def _unbounded(m: int) -> np.ndarray:
    """A read-only vector of |m| entries INF·sign(m) (shared by every inactive row group)."""
    arr = _UNBOUNDED.get(m)
    if arr is None:
        arr = np.full(abs(m), INF if m > 0 else -INF)
        arr.setflags(write=False)
        _UNBOUNDED[m] = arr
    return arr


_UNBOUNDED_PAIRS = {}


def _unbounded_pair(m: int) -> np.ndarray:
    """A read-only 2 × m array: −INF over +INF."""
    arr = _UNBOUNDED_PAIRS.get(m)
    if arr is None:
        arr = np.array([_unbounded(-m), _unbounded(m)])
        arr.setflags(write=False)
        _UNBOUNDED_PAIRS[m] = arr
    return arr


@dataclasses.dataclass
class Equality:
    """Equality rows A x = b."""

    name: str
    A: np.ndarray
    b: np.ndarray

    def residual(self, x: np.ndarray) -> float:
        return float(np.max(np.abs(self.A @ x - self.b))) if self.b.size else 0.0


def joint_position_limits_eq7(layout: Layout, st: DynamicsState, lim: JointLimits,
                              dt: float, out: Optional[Rows] = None) -> Rows:
    """(7): q_min ≤ q + q̇ Δt + q̈ Δt² ≤ q_max, on q̈.

    The paper writes the bound with the state at t_{k-1} (Euler backward); with the state
    measured at t_k the same one-step prediction reads as above.
    """
    if out is None:
        out = Rows.new('eq7_joint_position', layout.constant(
            ('eq7', dt), lambda: layout.block_rows(layout.n, ddq=layout.eye * dt ** 2)))
    position_bounds_ahead(st.q, st.dq, float(dt), lim.bounds('position'), out.lu)
    return out


@kernel
def position_bounds_ahead(q, dq, horizon, bounds, lu):
    """lu = bounds − (q + q̇ h) for the [lower; upper] pair ``bounds``: the bounds on what the
    remaining terms of a position prediction q + q̇ h + ... may add ((7) with h = Δt, the
    corrected (16) with h = 2Δt)."""
    for j in range(q.shape[0]):
        base = dq[j] * horizon + q[j]
        lu[0, j] = bounds[0, j] - base
        lu[1, j] = bounds[1, j] - base


@kernel
def bounds_less(bounds, shift, lu):
    """lu = bounds − shift for the [lower; upper] pair ``bounds`` ((8), (17): the velocity
    bounds less q̇; (21): the torque bounds less N)."""
    for j in range(shift.shape[0]):
        lu[0, j] = bounds[0, j] - shift[j]
        lu[1, j] = bounds[1, j] - shift[j]


def joint_velocity_limits_eq8(layout: Layout, st: DynamicsState, lim: JointLimits,
                              dt: float, out: Optional[Rows] = None) -> Rows:
    """(8): q̇_min ≤ q̇ + q̈ Δt ≤ q̇_max, on q̈."""
    if out is None:
        out = Rows.new('eq8_joint_velocity', layout.constant(
            ('eq8', dt), lambda: layout.block_rows(layout.n, ddq=layout.eye * dt)))
    bounds_less(lim.bounds('velocity'), st.dq, out.lu)
    return out


def torque_limits_eq9(layout: Layout, st: DynamicsState, lim: JointLimits,
                      f_ext: np.ndarray, out: Optional[Rows] = None) -> Rows:
    """(9): τ_min ≤ M q̈ + N − Jᵀ f ≤ τ_max with f the measured contact force (or zero).

    M stays on the left (no inversion, the polytope on q̈ is kept exact).
    """
    if out is None:
        out = Rows.new('eq9_torque', layout.zeros(layout.n))
    torque_rows_eq9(st.M, st.N, st.J, np.asarray(f_ext, dtype=float), lim.bounds('torque'),
                    out.C[:, layout.ddq], out.lu)
    return out


@kernel
def torque_rows_eq9(M, N, J, f, bounds, C, lu):
    """(9) into C (its q̈ block) = M and lu = bounds + Jᵀ f − N."""
    n = N.shape[0]
    for j in range(n):
        for k in range(n):
            C[j, k] = M[j, k]
        shift = J[0, j] * f[0] + J[1, j] * f[1] + J[2, j] * f[2] - N[j]
        lu[0, j] = bounds[0, j] + shift
        lu[1, j] = bounds[1, j] + shift


def torque_limits_eq21(layout: Layout, st: DynamicsState, lim: JointLimits,
                       K: np.ndarray, out: Optional[Rows] = None) -> Rows:
    """(21): τ_min ≤ M q̈ + N − Jᵀ K λ ≤ τ_max, coupling the contact force f_QP = K λ."""
    if out is None:
        out = Rows.new('eq21_torque_with_contact_force', layout.zeros(layout.n))
    torque_rows_eq21(st.M, st.N, st.J, K, lim.bounds('torque'), out.C[:, layout.ddq],
                     out.C[:, layout.lam], out.lu)
    return out


@kernel
def torque_rows_eq21(M, N, J, K, bounds, C_ddq, C_lam, lu):
    """(21) into C's q̈ block = M, its λ block = −Jᵀ K, and lu = bounds − N."""
    n = N.shape[0]
    for j in range(n):
        for k in range(n):
            C_ddq[j, k] = M[j, k]
        for k in range(K.shape[1]):
            C_lam[j, k] = -(J[0, j] * K[0, k] + J[1, j] * K[1, k] + J[2, j] * K[2, k])
    bounds_less(bounds, N, lu)


def tangent_basis(n):
    """Two unit tangents (t1, t2) with (t1, t2, n) right-handed, for a unit normal n."""
    n = unit_normal(n)
    # t1 = n × e, e the world axis least aligned with n (z unless n is nearly vertical).
    if abs(n[2]) < 0.9:
        t1 = np.array([n[1], -n[0], 0.0])
    else:
        t1 = np.array([0.0, n[2], -n[1]])
    t1 /= np.sqrt(t1 @ t1)
    t2 = np.array([n[1] * t1[2] - n[2] * t1[1], n[2] * t1[0] - n[0] * t1[2],
                   n[0] * t1[1] - n[1] * t1[0]])
    return t1, t2


def friction_cone_generators(n, mu: float, n_generators: int = 4) -> np.ndarray:
    """K (3×N_c) of Sec. IV-C: columns k_i = n + μ d_i, d_i unit tangents evenly spread.

    n is the outward surface normal, so K λ with λ ≥ 0 is a force the surface can push the robot
    with. The polyhedral cone is inscribed in the Coulomb cone of coefficient μ.
    """
    if mu < 0:
        raise ConfigurationError(f'friction coefficient must be >= 0, got {mu}')
    if n_generators < 3:
        raise ConfigurationError(f'N_c must be >= 3 generators, got {n_generators}')
    t1, t2 = tangent_basis(n)
    n = unit_normal(n)
    angles = 2.0 * np.pi * np.arange(n_generators) / n_generators
    d = np.outer(t1, np.cos(angles)) + np.outer(t2, np.sin(angles))
    return n[:, None] + mu * d


def friction_cone_weights(layout: Layout, contact_active: bool,
                          out: Optional[Rows] = None) -> Rows:
    """λ ≥ 0 of (23); out of contact λ = 0, so no contact force is assumed in free motion."""
    nc = layout.n_generators
    if out is None:
        out = Rows.new('friction_cone_lambda', layout.constant(
            'lambda_rows', lambda: layout.block_rows(nc, lam=np.eye(nc))))
    out.lb[...] = 0.0
    out.ub[...] = INF if contact_active else 0.0
    return out


def jump_prediction_eq22(layout: Layout, st: DynamicsState, B: np.ndarray, dt: float,
                         out: Optional[Equality] = None) -> Equality:
    """(22) as an equality on x: δq̇ − B Δt q̈ = B q̇, with B from jump_matrix_eq22."""
    if out is None:
        A = layout.constant('eq22_identity',
                            lambda: layout.block_rows(layout.n, dq_jump=layout.eye)).copy()
        out = Equality('eq22_jump_prediction', A, np.empty(layout.n))
    jump_rows_eq22(B, st.dq, float(dt), out.A[:, layout.ddq], out.b)
    return out


@kernel
def jump_rows_eq22(B, dq, dt, A, b):
    """(22) into A (its q̈ block) = −Δt B and b = B q̇."""
    n = dq.shape[0]
    for j in range(n):
        acc = 0.0
        for k in range(n):
            A[j, k] = B[j, k] * -dt
            acc += B[j, k] * dq[k]
        b[j] = acc


def position_limits_under_jump_eq16(layout: Layout, st: DynamicsState, lim: JointLimits,
                                    dt: float, literal: bool = False,
                                    out: Optional[Rows] = None) -> Rows:
    """(16): joint position limits one step after an impact at t_{k+1}.

    Corrected (default; the erratum of (12)/(15), docs/departures.md): with
    q(t_{k+1}) = q + q̇ Δt and the post-impact velocity q̇⁺ = q̇ + q̈ Δt + δq̇ held for one more
    period, q_min ≤ q + 2 q̇ Δt + q̈ Δt² + δq̇ Δt ≤ q_max.

    ``literal=True`` reproduces the paper's printed (16), where a sign slip cancels q̈:
    −δq̇ ≤ (q_max − q)/Δt and δq̇ ≤ −(q_min − q)/Δt.
    """
    eye = layout.eye
    if literal:
        if out is None:
            out = Rows.new('eq16_position_under_jump_literal', layout.constant(
                'eq16_literal', lambda: layout.block_rows(layout.n, dq_jump=eye)))
        position_bounds_literal_eq16(st.q, lim.bounds('position'), float(dt), out.lu)
        return out
    if out is None:
        out = Rows.new('eq16_position_under_jump', layout.constant(
            ('eq16', dt), lambda: layout.block_rows(layout.n, ddq=eye * dt ** 2,
                                                    dq_jump=eye * dt)))
    position_bounds_ahead(st.q, st.dq, 2.0 * dt, lim.bounds('position'), out.lu)
    return out


@kernel
def position_bounds_literal_eq16(q, bounds, dt, lu):
    """The printed (16)'s bounds: lb = −(q_max − q)/Δt, ub = −(q_min − q)/Δt."""
    for j in range(q.shape[0]):
        lu[0, j] = (bounds[1, j] - q[j]) / -dt
        lu[1, j] = (bounds[0, j] - q[j]) / -dt


def velocity_limits_under_jump_eq17(layout: Layout, st: DynamicsState, lim: JointLimits,
                                    dt: float, literal: bool = False,
                                    out: Optional[Rows] = None) -> Rows:
    """(17): joint velocity limits right after an impact at t_{k+1}.

    Corrected (default): q̇_min ≤ q̇ + q̈ Δt + δq̇ ≤ q̇_max. ``literal=True`` gives the paper's
    printed q̇_min − q̇ ≤ δq̇ ≤ q̇_max − q̇, independent of q̈.
    """
    eye = layout.eye
    if out is None:
        if literal:
            C = layout.constant('eq17_literal', lambda: layout.block_rows(layout.n, dq_jump=eye))
        else:
            C = layout.constant(('eq17', dt), lambda: layout.block_rows(layout.n, ddq=eye * dt,
                                                                        dq_jump=eye))
        out = Rows.new('eq17_velocity_under_jump' + ('_literal' if literal else ''), C)
    bounds_less(lim.bounds('velocity'), st.dq, out.lu)
    return out


def impulsive_torque_limits_eq20(layout: Layout, st: DynamicsState, n, c_max: float,
                                 delta_t: float, dt: float, dtau_min: np.ndarray,
                                 dtau_max: np.ndarray, jump_model: str = 'paper',
                                 G: Optional[np.ndarray] = None,
                                 T: Optional[np.ndarray] = None,
                                 out: Optional[Rows] = None) -> Rows:
    """(20): δτ_min ≤ T (q̇ + q̈ Δt) ≤ δτ_max with T from (19), on q̈.

    Erratum (docs/departures.md): the printed left-hand side of (20) shows q̇ where q̈ is meant;
    the rows here are linear in q̈, with T q̈ Δt kept whole (like M q̈ in (9)). δt and Δt are
    separate. With the paper's model T = −(1 + c̄)/δt · J_M† P_n J. ``T`` may pass the matrix of
    (19) already computed for the same arguments.
    """
    if T is None:
        T = impulsive_torque_matrix_eq19(st.J, st.M_inv, n, c_max, delta_t, jump_model, G)
    if out is None:
        out = Rows.new('eq20_impulsive_torque', layout.zeros(layout.n))
    impulsive_torque_rows_eq20(T, st.dq, float(dt), dtau_min, dtau_max, out.C[:, layout.ddq],
                               out.lb, out.ub)
    return out


@kernel
def impulsive_torque_rows_eq20(T, dq, dt, dtau_min, dtau_max, C, lb, ub):
    """(20) into C (its q̈ block) = Δt T, lb = δτ_min − T q̇ and ub = δτ_max − T q̇."""
    n = dq.shape[0]
    for j in range(n):
        bias = 0.0
        for k in range(n):
            C[j, k] = T[j, k] * dt
            bias += T[j, k] * dq[k]
        lb[j] = dtau_min[j] - bias
        ub[j] = dtau_max[j] - bias


DELAYED = 'impact_after_delay'    # name of the robust form's delay rows


def impact_limits_after_delay(layout: Layout, st_d: DynamicsState, lim: JointLimits,
                              T: np.ndarray, B: np.ndarray, dt: float, dtau_min: np.ndarray,
                              dtau_max: np.ndarray, out: Optional[Rows] = None) -> Rows:
    """(16), (17), (20) for a command that acts late (robust form, not in the paper).

    A command computed at t_k that reaches the arm d periods late acts over [t_{k+d},
    t_{k+d+1}] from the state (q_d, q̇_d) = ``st_d`` that the d commands before it produce
    (:func:`impact_qp.core.delay.state_after_delay`). An impact at the end of that period has
    the pre-impact velocity v = q̇_d + q̈ Δt, the jump δq̇ = B v of (22) and the impulsive torque
    T v of (19), with B and T at ``st_d``. The 3n rows, on q̈ alone (the jump is eliminated
    through (22), so the QP needs no second δq̇):

        (16)  q_min ≤ q_d + 2 q̇_d Δt + q̈ Δt² + B v Δt ≤ q_max   (the corrected form)
        (17)  q̇_min ≤ (I + B) v ≤ q̇_max
        (20)  δτ_min ≤ T v ≤ δτ_max

    q̈ stands for the acceleration of the command at the later state too: the torque
    M q̈ + N moves it by M_d⁻¹ (M − M_d) q̈ + M_d⁻¹ (N − N_d), second order in Δt.
    """
    n = layout.n
    if out is None:
        out = Rows.new(DELAYED, layout.zeros(3 * n))
    delayed_impact_rows(st_d.q, st_d.dq, B, T, float(dt), lim.bounds('position'),
                        lim.bounds('velocity'), dtau_min, dtau_max, out.C[:, layout.ddq],
                        out.lu)
    return out


@kernel
def delayed_impact_rows(q, dq, B, T, dt, position, velocity, dtau_min, dtau_max, C, lu):
    """The 3n rows of :func:`impact_limits_after_delay` into C (its q̈ block) and lu."""
    n = dq.shape[0]
    for j in range(n):
        jump = 0.0
        base20 = 0.0
        for k in range(n):
            ib = B[j, k] + (1.0 if j == k else 0.0)
            C[j, k] = ib * (dt * dt)                    # (16): Δt² (I + B)
            C[n + j, k] = ib * dt                       # (17): Δt (I + B)
            C[2 * n + j, k] = T[j, k] * dt              # (20): Δt T
            jump += B[j, k] * dq[k]
            base20 += T[j, k] * dq[k]
        base16 = q[j] + (2.0 * dt) * dq[j] + dt * jump
        base17 = dq[j] + jump
        lu[0, j], lu[1, j] = position[0, j] - base16, position[1, j] - base16
        lu[0, n + j], lu[1, n + j] = velocity[0, j] - base17, velocity[1, j] - base17
        lu[0, 2 * n + j], lu[1, 2 * n + j] = dtau_min[j] - base20, dtau_max[j] - base20


def impact_limits_after_delay_inactive(layout: Layout, out: Optional[Rows] = None) -> Rows:
    """The rows of :func:`impact_limits_after_delay` when they do not apply (zero, unbounded:
    the QP keeps its dimensions)."""
    m = 3 * layout.n
    if out is None:
        return Rows(DELAYED, layout.constant('delay_inactive', lambda: layout.block_rows(m)),
                    _unbounded(-m), _unbounded(m))
    out.C[...] = 0.0
    out.deactivate()
    return out


NO_APPROACH = 'separating_no_approach'    # name of the separation gate's row


def no_approach_next_step(layout: Layout, st: DynamicsState, n, dt: float,
                          out: Optional[Rows] = None) -> Rows:
    """Separation gate (not in the paper): the contact point does not approach at t_{k+1}.

    v_n⁻(t_{k+1}) = −nᵀ J (q̇ + q̈ Δt) ≤ 0, with the same one-step prediction q̇⁻ as (22). While
    the contact point moves away from the surface, an impact at t_{k+1} needs this to fail, so
    with the row active (16), (17) and (20) have nothing to guard and are dropped. The paper
    applies them at every step; for a separating velocity its (22) then predicts a jump that
    cannot happen (the rebound reflected back), and (20) or (17) can conflict with the torque
    limits: measured at 1 kHz after rebounds, 244 of 1600 steps were infeasible. The
    controller uses this row only on steps where the paper's QP fails while receding.
    """
    n = unit_normal(n)
    J_n = n @ st.J                        # nᵀ J (1 × n)
    if out is None:
        out = Rows.new(NO_APPROACH, layout.zeros(1))
    out.C[0, layout.ddq] = -dt * J_n
    out.lb[0] = -INF
    out.ub[0] = float(J_n @ st.dq)
    return out


def no_approach_next_step_inactive(layout: Layout, out: Optional[Rows] = None) -> Rows:
    """The row of :func:`no_approach_next_step` when the gate is off: zero, unbounded (the QP
    keeps its dimensions without evaluating the row every step)."""
    if out is None:
        return Rows(NO_APPROACH, layout.constant('no_approach_inactive',
                                                 lambda: layout.block_rows(1)),
                    _unbounded(-1), _unbounded(1))
    out.C[...] = 0.0
    out.deactivate()
    return out


CLEARANCE = 'link_clearance'    # name of the clearance rows


def link_clearance_velocity_damper(layout: Layout, s: np.ndarray, s_rows: np.ndarray,
                                   s_drift: np.ndarray, dq: np.ndarray, s_ref: float,
                                   ref_rows: Optional[np.ndarray], ref_drift: float,
                                   margin: np.ndarray, time_constant: float, influence: float,
                                   dt: float, active: np.ndarray,
                                   out: Optional[Rows] = None) -> Rows:
    """Clearance of bodies to a wall plane (not in the paper): a discrete velocity damper.

    Each row guards one point: its reach s_i = −nᵀp_i (s grows towards the wall) and the
    reference s_ref, the wall's reach, give the clearance d_i = s_ref − s_i. With the one-step
    prediction ḋ_i(t_{k+1}) = ḋ_i + d̈_i Δt of (22)'s kind, the row is

        ḋ_i(t_{k+1}) ≥ −(d_i − d_s,i) / T_c        while d_i < d_influence,

    so a point approaches the wall no faster than its clearance beyond the margin d_s divided
    by T_c; in the discrete loop d_{k+1} − d_s ≥ (1 − Δt/T_c)(d_k − d_s), it never reaches the
    margin. ``ref_rows`` None is a fixed reference (an estimated wall: ṡ_ref = 0); otherwise
    the reference moves as ṡ_ref = ref_rows q̇ (the tip: "only the tool may lead" before the
    wall has been seen). ``s_rows``/``s_drift`` are the points' ṡ = rows q̇ and s̈ at q̈ = 0,
    ``active`` masks rows that apply at all. Rows on q̈: Δt (ref_rows − s_rows_i) q̈ ≥ ...
    """
    m = s.shape[0]
    if out is None:
        out = Rows.new(CLEARANCE, layout.zeros(m))
    moving = ref_rows is not None
    velocity_damper_rows(s, s_rows, s_drift, dq, float(s_ref), ref_rows if moving else dq,
                         float(ref_drift), moving, margin, float(time_constant),
                         float(influence), float(dt), active, out.C[:, layout.ddq], out.lb,
                         out.ub)
    return out


@kernel
def velocity_damper_rows(s, s_rows, s_drift, dq, s_ref, ref_rows, ref_drift, moving_ref,
                         margin, time_constant, influence, dt, active, C, lb, ub):
    """The rows of :func:`link_clearance_velocity_damper` into C (its q̈ block), lb and ub:
    with the relative rows r_i = ref_rows − s_rows_i (−s_rows_i for a fixed reference),
    C_i = Δt r_i and lb_i = (d_s,i − d_i)/T_c − r_i q̇ − Δt (ref_drift − s_drift_i), −inf where
    the row does not apply; ub = +inf."""
    m, n = s_rows.shape
    for i in range(m):
        gap = s_ref - s[i]
        rate = 0.0
        for j in range(n):
            r = ref_rows[j] - s_rows[i, j] if moving_ref else -s_rows[i, j]
            rate += r * dq[j]
            C[i, j] = r * dt
        rel_drift = ref_drift - s_drift[i] if moving_ref else -s_drift[i]
        if active[i] and gap < influence:
            lb[i] = (margin[i] - gap) / time_constant - rate - rel_drift * dt
        else:
            lb[i] = -INF
        ub[i] = INF


def link_clearance_inactive(layout: Layout, m: int, out: Optional[Rows] = None) -> Rows:
    """The clearance rows when no clearance applies (the QP keeps its dimensions)."""
    if out is None:
        return Rows(CLEARANCE, layout.constant(('clearance_inactive', m),
                                               lambda: layout.block_rows(m)),
                    _unbounded(-m), _unbounded(m))
    out.C[...] = 0.0
    out.deactivate()
    return out
