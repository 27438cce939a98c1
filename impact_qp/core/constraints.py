# SPDX-License-Identifier: BSD-3-Clause
"""Constraints of the generic QP (10) and the impact-aware QP (23), one function per equation.

Each function returns rows on the whole decision vector x (see :mod:`impact_qp.core.layout`): an
inequality :class:`Rows` (C, lb, ub) with lb ≤ C x ≤ ub, or an equality :class:`Equality`
(A, b) with A x = b. Inputs are the :class:`~impact_qp.core.robot_model.DynamicsState` at t_k, the
limits and the periods: Δt (control period) and δt (impact duration), kept apart.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.impact_model import impulsive_torque_matrix_eq19, unit_normal
from impact_qp.core.layout import INF, Layout
from impact_qp.core.robot_model import DynamicsState, JointLimits


@dataclasses.dataclass
class Rows:
    """Inequality rows lb ≤ C x ≤ ub, named after the equation they implement."""

    name: str
    C: np.ndarray
    lb: np.ndarray
    ub: np.ndarray

    def deactivated(self) -> 'Rows':
        """Same rows with infinite bounds (keeps the QP's dimensions)."""
        m = self.C.shape[0]
        return Rows(self.name, self.C, _unbounded(-m), _unbounded(m))


_UNBOUNDED = {}


def _unbounded(m: int) -> np.ndarray:
    """A read-only vector of |m| entries INF·sign(m) (shared by every inactive row group)."""
    arr = _UNBOUNDED.get(m)
    if arr is None:
        arr = np.full(abs(m), INF if m > 0 else -INF)
        arr.setflags(write=False)
        _UNBOUNDED[m] = arr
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
                              dt: float) -> Rows:
    """(7): q_min ≤ q + q̇ Δt + q̈ Δt² ≤ q_max, on q̈.

    The paper writes the bound with the state at t_{k-1} (Euler backward); with the state
    measured at t_k the same one-step prediction reads as above.
    """
    C = layout.constant(('eq7', dt), lambda: layout.block_rows(layout.n, ddq=layout.eye * dt ** 2))
    base = st.q + st.dq * dt
    return Rows('eq7_joint_position', C, lim.q_min - base, lim.q_max - base)


def joint_velocity_limits_eq8(layout: Layout, st: DynamicsState, lim: JointLimits,
                              dt: float) -> Rows:
    """(8): q̇_min ≤ q̇ + q̈ Δt ≤ q̇_max, on q̈."""
    C = layout.constant(('eq8', dt), lambda: layout.block_rows(layout.n, ddq=layout.eye * dt))
    return Rows('eq8_joint_velocity', C, lim.dq_min - st.dq, lim.dq_max - st.dq)


def torque_limits_eq9(layout: Layout, st: DynamicsState, lim: JointLimits,
                      f_ext: np.ndarray) -> Rows:
    """(9): τ_min ≤ M q̈ + N − Jᵀ f ≤ τ_max with f the measured contact force (or zero).

    M stays on the left (no inversion, the polytope on q̈ is kept exact).
    """
    C = layout.zeros(layout.n)
    C[:, layout.ddq] = st.M
    shift = st.J.T @ np.asarray(f_ext, dtype=float) - st.N
    return Rows('eq9_torque', C, lim.tau_min + shift, lim.tau_max + shift)


def torque_limits_eq21(layout: Layout, st: DynamicsState, lim: JointLimits,
                       K: np.ndarray) -> Rows:
    """(21): τ_min ≤ M q̈ + N − Jᵀ K λ ≤ τ_max, coupling the contact force f_QP = K λ."""
    C = layout.zeros(layout.n)
    C[:, layout.ddq] = st.M
    C[:, layout.lam] = -st.J.T @ K
    return Rows('eq21_torque_with_contact_force', C, lim.tau_min - st.N, lim.tau_max - st.N)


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


def friction_cone_weights(layout: Layout, contact_active: bool) -> Rows:
    """λ ≥ 0 of (23); out of contact λ = 0, so no contact force is assumed in free motion."""
    nc = layout.n_generators
    C = layout.constant('lambda_rows', lambda: layout.block_rows(nc, lam=np.eye(nc)))
    zeros = layout.constant('lambda_zeros', lambda: np.zeros(nc))
    return Rows('friction_cone_lambda', C, zeros, _unbounded(nc) if contact_active else zeros)


def jump_prediction_eq22(layout: Layout, st: DynamicsState, B: np.ndarray, dt: float) -> Equality:
    """(22) as an equality on x: δq̇ − B Δt q̈ = B q̇, with B from jump_matrix_eq22."""
    A = layout.constant('eq22_identity', lambda: layout.block_rows(layout.n, dq_jump=layout.eye))
    A = A.copy()
    A[:, layout.ddq] = -dt * B
    return Equality('eq22_jump_prediction', A, B @ st.dq)


def position_limits_under_jump_eq16(layout: Layout, st: DynamicsState, lim: JointLimits,
                                    dt: float, literal: bool = False) -> Rows:
    """(16): joint position limits one step after an impact at t_{k+1}.

    Corrected (default; the erratum of (12)/(15), docs/departures.md): with
    q(t_{k+1}) = q + q̇ Δt and the post-impact velocity q̇⁺ = q̇ + q̈ Δt + δq̇ held for one more
    period, q_min ≤ q + 2 q̇ Δt + q̈ Δt² + δq̇ Δt ≤ q_max.

    ``literal=True`` reproduces the paper's printed (16), where a sign slip cancels q̈:
    −δq̇ ≤ (q_max − q)/Δt and δq̇ ≤ −(q_min − q)/Δt.
    """
    eye = layout.eye
    if literal:
        C = layout.constant('eq16_literal', lambda: layout.block_rows(layout.n, dq_jump=eye))
        return Rows('eq16_position_under_jump_literal', C, -(lim.q_max - st.q) / dt,
                    -(lim.q_min - st.q) / dt)
    C = layout.constant(('eq16', dt), lambda: layout.block_rows(layout.n, ddq=eye * dt ** 2,
                                                                dq_jump=eye * dt))
    base = st.q + 2.0 * st.dq * dt
    return Rows('eq16_position_under_jump', C, lim.q_min - base, lim.q_max - base)


def velocity_limits_under_jump_eq17(layout: Layout, st: DynamicsState, lim: JointLimits,
                                    dt: float, literal: bool = False) -> Rows:
    """(17): joint velocity limits right after an impact at t_{k+1}.

    Corrected (default): q̇_min ≤ q̇ + q̈ Δt + δq̇ ≤ q̇_max. ``literal=True`` gives the paper's
    printed q̇_min − q̇ ≤ δq̇ ≤ q̇_max − q̇, independent of q̈.
    """
    eye = layout.eye
    if literal:
        C = layout.constant('eq17_literal', lambda: layout.block_rows(layout.n, dq_jump=eye))
    else:
        C = layout.constant(('eq17', dt), lambda: layout.block_rows(layout.n, ddq=eye * dt,
                                                                    dq_jump=eye))
    name = 'eq17_velocity_under_jump' + ('_literal' if literal else '')
    return Rows(name, C, lim.dq_min - st.dq, lim.dq_max - st.dq)


def impulsive_torque_limits_eq20(layout: Layout, st: DynamicsState, n, c_max: float,
                                 delta_t: float, dt: float, dtau_min: np.ndarray,
                                 dtau_max: np.ndarray, jump_model: str = 'paper',
                                 G: Optional[np.ndarray] = None,
                                 T: Optional[np.ndarray] = None) -> Rows:
    """(20): δτ_min ≤ T (q̇ + q̈ Δt) ≤ δτ_max with T from (19), on q̈.

    Erratum (docs/departures.md): the printed left-hand side of (20) shows q̇ where q̈ is meant;
    the rows here are linear in q̈, with T q̈ Δt kept whole (like M q̈ in (9)). δt and Δt are
    separate. With the paper's model T = −(1 + c̄)/δt · J_M† P_n J. ``T`` may pass the matrix of
    (19) already computed for the same arguments.
    """
    if T is None:
        T = impulsive_torque_matrix_eq19(st.J, st.M_inv, n, c_max, delta_t, jump_model, G)
    C = layout.zeros(layout.n)
    C[:, layout.ddq] = T * dt
    bias = T @ st.dq
    return Rows('eq20_impulsive_torque', C, np.asarray(dtau_min) - bias,
                np.asarray(dtau_max) - bias)


NO_APPROACH = 'separating_no_approach'    # name of the separation gate's row


def no_approach_next_step(layout: Layout, st: DynamicsState, n, dt: float) -> Rows:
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
    C = layout.block_rows(1, ddq=(-dt * J_n)[None, :])
    return Rows(NO_APPROACH, C, _unbounded(-1), np.array([float(J_n @ st.dq)]))


def no_approach_next_step_inactive(layout: Layout) -> Rows:
    """The row of :func:`no_approach_next_step` when the gate is off: zero, unbounded (the QP
    keeps its dimensions without evaluating the row every step)."""
    C = layout.constant('no_approach_inactive', lambda: layout.block_rows(1))
    return Rows(NO_APPROACH, C, _unbounded(-1), _unbounded(1))


CLEARANCE = 'link_clearance'    # name of the clearance rows


def link_clearance_velocity_damper(layout: Layout, s: np.ndarray, s_rows: np.ndarray,
                                   s_drift: np.ndarray, dq: np.ndarray, s_ref: float,
                                   ref_rows: Optional[np.ndarray], ref_drift: float,
                                   margin: np.ndarray, time_constant: float, influence: float,
                                   dt: float, active: np.ndarray) -> Rows:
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
    d = s_ref - s
    if ref_rows is None:
        rel_rows = -s_rows
        rel_drift = -s_drift
    else:
        rel_rows = ref_rows[None, :] - s_rows
        rel_drift = ref_drift - s_drift
    d_dot = rel_rows @ dq
    lb = -(d - margin) / time_constant - d_dot - dt * rel_drift
    C = layout.zeros(m)
    C[:, layout.ddq] = dt * rel_rows
    on = active & (d < influence)
    lb = np.where(on, lb, -INF)
    return Rows(CLEARANCE, C, lb, _unbounded(m))


def link_clearance_inactive(layout: Layout, m: int) -> Rows:
    """The clearance rows when no clearance applies (the QP keeps its dimensions)."""
    C = layout.constant(('clearance_inactive', m), lambda: layout.block_rows(m))
    return Rows(CLEARANCE, C, _unbounded(-m), _unbounded(m))
