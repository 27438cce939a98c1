# SPDX-License-Identifier: BSD-3-Clause
"""Tasks of the QP objective, each a weighted least-squares or linear term on x.

A least-squares task yields (A, b): its cost is w ‖A x − b‖² (the ‖e_f‖² of (10)). A linear task
yields g: its cost is w gᵀ x (the "add −v̇_n" of Sec. V). Accelerations follow the usual
PD form; all quantities are in world axes (the Jacobians are LOCAL_WORLD_ALIGNED).

Like the constraints, :meth:`Task.least_squares` and :meth:`Task.linear` take an optional
``out`` of a preallocated QP (:class:`~impact_qp.core.qp.QPAssembly`): (A, b) rows, or a
gradient vector, whose blocks that are zero or constant for the task (``constant_A``) hold
what an earlier call without ``out`` wrote.
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
import pinocchio as pin

from impact_qp.core.constraints import tangent_basis
from impact_qp.core.errors import ConfigurationError
from impact_qp.core.impact_model import unit_normal
from impact_qp.core.jit import kernel
from impact_qp.core.layout import Layout
from impact_qp.core.robot_model import DynamicsState


class Task:
    """Base class: ``weight`` and either :meth:`least_squares` or :meth:`linear`."""

    name = 'task'
    rows = 0               # rows of (A, b); 0 for a linear task
    constant_A = False     # A depends on nothing but the task's parameters and the layout

    def __init__(self, weight: float) -> None:
        if not np.isfinite(weight) or weight < 0:
            raise ConfigurationError(f'{self.name}: weight must be finite and >= 0, got {weight}')
        self.weight = float(weight)

    def least_squares(self, layout: Layout, st: DynamicsState, out=None):
        """(A, b) of the cost w ‖A x − b‖², or None; written into ``out`` = (A, b) if given."""
        return None

    def linear(self, layout: Layout, st: DynamicsState,
               out: Optional[np.ndarray] = None) -> Optional[np.ndarray]:
        """g of the cost w gᵀ x, or None; its q̈ block written into ``out`` if given."""
        return None

    def _ls_out(self, layout: Layout, out):
        """(A, b) to write into: ``out``, or new zero rows."""
        if out is not None:
            return out
        return layout.zeros(self.rows), np.empty(self.rows)

    def error(self, st: DynamicsState) -> np.ndarray:
        """Task-space error for reporting (empty when not meaningful)."""
        return np.zeros(0)


class OrientationTask(Task):
    """3-DoF orientation of the contact frame: ω̇ = kp log(R* Rᵀ) − kd ω."""

    name = 'orientation'
    rows = 3

    def __init__(self, weight: float, kp: float, kd: float,
                 R_desired: Optional[np.ndarray] = None) -> None:
        super().__init__(weight)
        self.kp, self.kd = float(kp), float(kd)
        self.R_desired = None if R_desired is None else np.asarray(R_desired, dtype=float)

    def error(self, st: DynamicsState) -> np.ndarray:
        R_des = st.R if self.R_desired is None else self.R_desired
        return pin.log3(R_des @ st.R.T)

    def least_squares(self, layout, st, out=None):
        A, b = self._ls_out(layout, out)
        pd_rows(st.J_ang, self.error(st), self.kp, self.kd, st.omega, st.dJ_ang_dq,
                A[:, layout.ddq], b)
        return A, b


@kernel
def pd_rows(S, error, kp, kd, rate, bias, A, b):
    """A PD task's rows: A = S on q̈ and b = kp e − kd ``rate`` − ``bias``, with ``rate`` the
    task velocity S q̇ and ``bias`` its drift Ṡ q̇; the orientation task's with S = J_ω,
    e = log(R* Rᵀ), rate ω and bias J̇_ω q̇."""
    for r in range(S.shape[0]):
        for k in range(S.shape[1]):
            A[r, k] = S[r, k]
        b[r] = error[r] * kp - kd * rate[r] - bias[r]


class PlaneTranslationTask(Task):
    """Translation of the contact point along chosen world axes (e.g. the 2 tangent axes).

    S (k×3) selects the axes: S (J q̈ + J̇ q̇) = S (kp (p* − p) − kd ṗ).
    """

    name = 'plane'

    def __init__(self, weight: float, kp: float, kd: float, axes: np.ndarray,
                 p_desired: Optional[np.ndarray] = None) -> None:
        super().__init__(weight)
        self.kp, self.kd = float(kp), float(kd)
        self.S = np.atleast_2d(np.asarray(axes, dtype=float))
        if self.S.shape[1] != 3:
            raise ConfigurationError(f'plane task axes must be k×3, got {self.S.shape}')
        self.p_desired = None if p_desired is None else np.asarray(p_desired, dtype=float)
        self.rows = self.S.shape[0]

    def error(self, st):
        p_des = st.p if self.p_desired is None else self.p_desired
        return self.S @ (p_des - st.p)

    def least_squares(self, layout, st, out=None):
        A, b = self._ls_out(layout, out)
        selected_pd_rows(self.S, st.J, self.error(st), self.kp, self.kd, st.v, st.dJ_dq,
                         A[:, layout.ddq], b)
        return A, b


@kernel
def selected_pd_rows(S, J, error, kp, kd, v, bias, A, b):
    """The plane task's rows: A = S J on q̈, b = kp e − S (kd ṗ + J̇ q̇) with e = S (p* − p)."""
    for i in range(S.shape[0]):
        for k in range(J.shape[1]):
            A[i, k] = S[i, 0] * J[0, k] + S[i, 1] * J[1, k] + S[i, 2] * J[2, k]
        damp = 0.0
        for r in range(3):
            damp += S[i, r] * (kd * v[r] + bias[r])
        b[i] = error[i] * kp - damp


def tangent_axes(n) -> np.ndarray:
    """Two unit world axes spanning the plane orthogonal to n (2×3)."""
    return np.vstack(tangent_basis(n))


def approach_velocity(st: DynamicsState, n: np.ndarray) -> float:
    """v_n = −nᵀ ṗ for a unit normal n: speed towards the surface (positive approaching) [m/s]."""
    return -float(n @ st.v)


class NormalVelocityTask(Task):
    """Track a desired approach velocity v* along −n: v̇_n = kv (v* − v_n)."""

    name = 'normal_velocity'
    rows = 1

    def __init__(self, weight: float, n, v_desired: float, kv: float) -> None:
        super().__init__(weight)
        self.n = unit_normal(n)
        self._d = -self.n
        self.v_desired, self.kv = float(v_desired), float(kv)

    def least_squares(self, layout, st, out=None):
        A, b = self._ls_out(layout, out)
        np.matmul(self._d, st.J, out=A[0, layout.ddq])
        b[0] = self.kv * (self.v_desired - approach_velocity(st, self.n)) - self._d @ st.dJ_dq
        return A, b


class MaximizeNormalVelocityTask(Task):
    """Sec. V: maximise the approach velocity by adding −w v̇_n to the objective (linear)."""

    name = 'max_normal_velocity'

    def __init__(self, weight: float, n) -> None:
        super().__init__(weight)
        self.n = unit_normal(n)

    def linear(self, layout, st, out=None):
        g = np.zeros(layout.size) if out is None else out
        np.matmul(self.n, st.J, out=g[layout.ddq])       # −(−nᵀ J)
        return g


class ImpulseMaximizationTask(Task):
    """(24): maximise the normal momentum P = M_eq v_n by adding −ḟ_P to the objective.

    Only the q̈ part P_P = v_n M_eq² J_vn enters (C_P does not depend on x), with
    J_vn = −nᵀ J and M_eq = (J_vn M⁻¹ J_vnᵀ)⁻¹ the scalar equivalent mass along n. Departure
    from the paper: P_P vanishes at rest, so v_n is floored at ``v_floor`` (m/s) to start the
    motion; set it to 0 for the literal gradient.
    """

    name = 'impulse'

    def __init__(self, weight: float, n, v_floor: float = 0.05) -> None:
        super().__init__(weight)
        self.n = unit_normal(n)
        self.v_floor = float(v_floor)

    def linear(self, layout, st, out=None):
        J_vn = -self.n @ st.J
        m_eq = 1.0 / float(J_vn @ st.M_inv @ J_vn)
        v_n = max(approach_velocity(st, self.n), self.v_floor)
        g = np.zeros(layout.size) if out is None else out
        np.multiply(J_vn, -(v_n * m_eq ** 2), out=g[layout.ddq])
        return g


class ContactForceTask(Task):
    """Sec. IV-C: ‖K λ − f*‖², letting the QP infer f_QP = K λ compatible with the rest."""

    name = 'force'
    rows = 3
    constant_A = True

    def __init__(self, weight: float, K: np.ndarray, f_desired: np.ndarray) -> None:
        super().__init__(weight)
        self.K = np.asarray(K, dtype=float)
        self.f_desired = np.asarray(f_desired, dtype=float)
        self._A: Optional[np.ndarray] = None      # [0 0 K], built at the first call

    def least_squares(self, layout, st, out=None):
        if out is not None:
            out[1][...] = self.f_desired
            return out
        if self._A is None or self._A.shape[1] != layout.size:
            self._A = layout.block_rows(3, lam=self.K)
            self._A.setflags(write=False)
        return self._A, self.f_desired


class AdmittanceTask(Task):
    """Sec. IV-C admittance: e_f = f − f_QP along n sets the approach velocity set point.

    v* = k_f (f_QP,n − f_n) + k_i ∫(f_QP,n − f_n) dt, clamped to ±v_max, then v̇_n = kv (v* − v_n).
    f_n = nᵀ f is the measured normal force on the robot (positive when pushed). The integral
    runs only while ``contact_gate`` is true and is clamped (anti-windup).
    """

    name = 'admittance'
    rows = 1

    def __init__(self, weight: float, n, kv: float, k_f: float, k_i: float,
                 v_max: float = 0.05) -> None:
        super().__init__(weight)
        self.n = unit_normal(n)
        self._d = -self.n
        self.kv, self.k_f, self.k_i, self.v_max = float(kv), float(k_f), float(k_i), float(v_max)
        self.f_measured = np.zeros(3)
        self.f_target = np.zeros(3)
        self.integral = 0.0
        self.contact_gate = False

    def update_force(self, f_measured: np.ndarray, f_target: np.ndarray, dt: float,
                     contact_gate: bool) -> None:
        """Feed the measured force and the set point f_QP inferred at the previous step."""
        self.f_measured = np.asarray(f_measured, dtype=float)
        self.f_target = np.asarray(f_target, dtype=float)
        self.contact_gate = bool(contact_gate)
        if self.contact_gate and self.k_i > 0:
            err = float(self.n @ (self.f_target - self.f_measured))
            self.integral += err * dt
            lim = self.v_max / self.k_i
            self.integral = float(np.clip(self.integral, -lim, lim))

    def velocity_setpoint(self) -> float:
        err = float(self.n @ (self.f_target - self.f_measured))
        v = self.k_f * err + self.k_i * self.integral
        return float(np.clip(v, -self.v_max, self.v_max))

    def least_squares(self, layout, st, out=None):
        A, b = self._ls_out(layout, out)
        np.matmul(self._d, st.J, out=A[0, layout.ddq])
        b[0] = (self.kv * (self.velocity_setpoint() - approach_velocity(st, self.n)) -
                self._d @ st.dJ_dq)
        return A, b


class PostureTask(Task):
    """Joint posture / damping regularisation: q̈ = kp (q* − q) − kd q̇ (kp = 0: damping)."""

    name = 'posture'
    constant_A = True

    def __init__(self, weight: float, kp: float, kd: float,
                 q_desired: Optional[Sequence[float]] = None) -> None:
        super().__init__(weight)
        self.kp, self.kd = float(kp), float(kd)
        self.q_desired = None if q_desired is None else np.asarray(q_desired, dtype=float)

    def least_squares(self, layout, st, out=None):
        q_des = st.q if self.q_desired is None else self.q_desired
        if out is None:
            A = layout.constant('posture_task',
                                lambda: layout.block_rows(layout.n, ddq=layout.eye))
            b = np.empty(layout.n)
        else:
            A, b = out
        posture_rhs(q_des, st.q, st.dq, self.kp, self.kd, b)
        return A, b


@kernel
def posture_rhs(q_des, q, dq, kp, kd, b):
    """The posture task's right-hand side b = kp (q* − q) − kd q̇."""
    for j in range(q.shape[0]):
        b[j] = (q_des[j] - q[j]) * kp - kd * dq[j]


@dataclasses.dataclass
class Regularization:
    """Diagonal x ᵀ Q x of (10)/(23): small weights on q̈, δq̇ and λ."""

    ddq: float = 1e-4
    dq_jump: float = 1e-6
    lam: float = 1e-6

    _hessian: Optional[tuple] = dataclasses.field(default=None, init=False, repr=False,
                                                  compare=False)

    def diagonal(self, layout: Layout) -> np.ndarray:
        q = np.zeros(layout.size)
        q[layout.ddq] = self.ddq
        q[layout.dq_jump] = self.dq_jump
        q[layout.lam] = self.lam
        return q

    def hessian(self, layout: Layout) -> np.ndarray:
        """2 diag(Q), the regularisation's share of H (read-only; rebuilt when a weight or the
        layout changes)."""
        key = (layout.n, layout.n_generators, self.ddq, self.dq_jump, self.lam)
        if self._hessian is None or self._hessian[0] != key:
            H = np.diag(2.0 * self.diagonal(layout))
            H.setflags(write=False)
            self._hessian = (key, H)
        return self._hessian[1]
