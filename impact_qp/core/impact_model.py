# SPDX-License-Identifier: BSD-3-Clause
"""Discrete impact model of Wang & Kheddar (RSS 2019), Sec. III-A and IV-B/D.

A rigid impact of duration δt at a point contact with surface normal n (unit, outward from the
surface towards the robot) and restitution c maps the pre-impact joint velocity q̇⁻ linearly to a
joint-velocity jump δq̇ and an impulsive torque δτ. Every equation sits in one function named by
its number. δt (impact duration) is kept apart from the control period Δt: the paper silently
takes them equal.

Three jump models are offered, all linear in the contact-point velocity ṗ⁻ = J q̇⁻:

- ``'paper'`` (22): the normal velocity is reversed and scaled by c, the tangential one kept,
  δṗ = -(1+c) P_n ṗ⁻, impulse M_eq δṗ (a 3-D impulse).
- ``'frictionless'``: the impulse acts along n only; exact for a frictionless simulator.
- ``'sticking'``: the normal velocity as above and the tangential velocity brought to zero;
  exact for a simulator whose friction holds the tip during the impact.

The paper's model and the sticking one coincide for a pre-impact contact velocity along n (the
whole contact velocity is then reversed); the frictionless one does not, since M_eq couples the
normal impulse with tangential velocity.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.jit import kernel

JUMP_MODELS = ('paper', 'frictionless', 'sticking')


def normal_projector(n: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """P_n = n nᵀ and N_n = I − P_n (Sec. III-A, after (3)) for a unit normal."""
    n = unit_normal(n)
    P = np.outer(n, n)
    return P, np.eye(3) - P


def unit_normal(n) -> np.ndarray:
    """Return n normalised; raise if it is not a finite nonzero 3-vector."""
    if not (isinstance(n, np.ndarray) and n.dtype == np.float64 and n.ndim == 1):
        n = np.asarray(n, dtype=float).reshape(-1)
    norm = math.sqrt(float(n @ n)) if n.shape == (3,) else 0.0
    if norm == 1.0:
        return n
    if not (1e-9 < norm < math.inf):
        raise ConfigurationError(f'surface normal must be a finite nonzero 3-vector, got {n}')
    return n / norm


def joint_velocity_jump_eq3(M_inv: np.ndarray, J: np.ndarray, f_avg: np.ndarray,
                            delta_t: float) -> np.ndarray:
    """(3): δq̇ = M⁻¹ Jᵀ f̄ δt for an average impulsive force f̄ over δt."""
    return M_inv @ J.T @ (np.asarray(f_avg) * delta_t)


def contact_velocity_jump_eq4(n: np.ndarray, c: float, p_dot_minus: np.ndarray) -> np.ndarray:
    """(4): δṗ = −(1 + c) P_n ṗ⁻ (rebound assumed, the conservative sign)."""
    P, _ = normal_projector(n)
    return -(1.0 + c) * P @ np.asarray(p_dot_minus, dtype=float)


def average_impulsive_force_eq5(M_eq: np.ndarray, dp_dot: np.ndarray,
                                delta_t: float) -> np.ndarray:
    """(5): f̄ = (J M⁻¹ Jᵀ)⁻¹ δṗ / δt = M_eq δṗ / δt."""
    return M_eq @ np.asarray(dp_dot, dtype=float) / delta_t


def equivalent_mass_eq6(J: np.ndarray, M_inv: np.ndarray) -> np.ndarray:
    """(6): M_eq = (J M⁻¹ Jᵀ)⁻¹, the operational-space inertia at the contact point [kg]."""
    out = np.empty((3, 3))
    _check_inverse(equivalent_mass_into(J, M_inv, out))
    return out


def _check_inverse(ok: bool) -> None:
    if not ok:
        raise np.linalg.LinAlgError('singular 3x3 matrix (contact Jacobian rank-deficient)')


@kernel
def equivalent_mass_into(J, M_inv, out):
    """(6) into ``out``: J M⁻¹ Jᵀ, then its inverse by the adjugate in place; False where it is
    singular."""
    n = M_inv.shape[0]
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(n):
                row = 0.0
                for j in range(n):
                    row += J[r, j] * M_inv[j, k]
                acc += row * J[c, k]
            out[r, c] = acc
    a, b, c = out[0, 0], out[0, 1], out[0, 2]
    d, e, f = out[1, 0], out[1, 1], out[1, 2]
    g, h, i = out[2, 0], out[2, 1], out[2, 2]
    c0, c3, c6 = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * c0 + b * c3 + c * c6
    if abs(det) < 1e-300:
        return False
    out[0, 0], out[0, 1], out[0, 2] = c0 / det, (c * h - b * i) / det, (b * f - c * e) / det
    out[1, 0], out[1, 1], out[1, 2] = c3 / det, (a * i - c * g) / det, (c * d - a * f) / det
    out[2, 0], out[2, 1], out[2, 2] = c6 / det, (b * g - a * h) / det, (a * e - b * d) / det
    return True


def weighted_pseudo_inverse_eq19(J: np.ndarray, M_inv: np.ndarray) -> np.ndarray:
    """J_M† = Jᵀ (J M⁻¹ Jᵀ)⁻¹, the weighted pseudo-inverse defined with (19) (n×3)."""
    return J.T @ equivalent_mass_eq6(J, M_inv)


def jump_model_code(model: str) -> int:
    """The index of a jump model in :data:`JUMP_MODELS` (what the kernels take), or raise."""
    if model not in JUMP_MODELS:
        raise ConfigurationError(f'jump model {model!r} unknown; choose one of {JUMP_MODELS}')
    return JUMP_MODELS.index(model)


def impulse_map(J: np.ndarray, M_inv: np.ndarray, n: np.ndarray, c: float,
                model: str = 'paper') -> np.ndarray:
    """G (3×3) with contact impulse Π = G ṗ⁻ [N s], for the chosen jump model."""
    code = jump_model_code(model)
    out = np.empty((3, 3))
    _check_inverse(impulse_map_into(J, M_inv, unit_normal(n), float(c), code, out))
    return out


@kernel
def impulse_map_into(J, M_inv, n, c, model, out):
    """:func:`impulse_map` into ``out`` for the model of index ``model`` in
    :data:`JUMP_MODELS`: paper −(1 + c) M_eq P_n, frictionless −(1 + c) P_n / (nᵀ J M⁻¹ Jᵀ n),
    sticking −M_eq (c P_n + I); False where M_eq does not exist."""
    if model == 1:
        inv_lambda_nn = 0.0                 # (Jᵀ n)ᵀ M⁻¹ (Jᵀ n)
        for j in range(M_inv.shape[0]):
            vj = n[0] * J[0, j] + n[1] * J[1, j] + n[2] * J[2, j]
            for k in range(M_inv.shape[0]):
                inv_lambda_nn += vj * M_inv[j, k] * (n[0] * J[0, k] + n[1] * J[1, k]
                                                     + n[2] * J[2, k])
        for r in range(3):
            for col in range(3):
                out[r, col] = -(1.0 + c) * (n[r] * n[col]) / inv_lambda_nn
        return True
    if not equivalent_mass_into(J, M_inv, out):       # M_eq, then G row by row
        return False
    for r in range(3):
        m0, m1, m2 = out[r, 0], out[r, 1], out[r, 2]
        mn = m0 * n[0] + m1 * n[1] + m2 * n[2]          # (M_eq n)_r
        if model == 0:
            out[r, 0], out[r, 1], out[r, 2] = (-(1.0 + c) * mn * n[0], -(1.0 + c) * mn * n[1],
                                               -(1.0 + c) * mn * n[2])
        else:
            out[r, 0], out[r, 1], out[r, 2] = (-(c * mn * n[0] + m0), -(c * mn * n[1] + m1),
                                               -(c * mn * n[2] + m2))
    return True


def jump_matrix_eq22(J: np.ndarray, M_inv: np.ndarray, n: np.ndarray, c_max: float,
                     model: str = 'paper', G: Optional[np.ndarray] = None,
                     JtGJ: Optional[np.ndarray] = None) -> np.ndarray:
    """(22): B with δq̇(t_{k+1}) = B q̇⁻(t_{k+1}), q̇⁻(t_{k+1}) = q̇(t_k) + q̈(t_k) Δt.

    For the paper's model B = −(1 + c̄) M⁻¹ J_M† P_n J, with c̄ the upper bound of the restitution
    interval. ``model`` selects one of :data:`JUMP_MODELS`; ``G`` may pass a precomputed
    :func:`impulse_map` for the same arguments, ``JtGJ`` the product Jᵀ G J (the joint-space
    impulse map, shared with (19)).
    """
    if JtGJ is None:
        JtGJ = _joint_impulse_map(J, M_inv, n, c_max, model, G)
    out = np.empty_like(JtGJ)
    jump_matrix_into(M_inv, JtGJ, out)
    return out


def _joint_impulse_map(J, M_inv, n, c, model, G):
    if G is None:
        G = impulse_map(J, M_inv, n, c, model)
    out = np.empty((J.shape[1], J.shape[1]))
    joint_impulse_map_into(J, G, out)
    return out


@kernel
def joint_impulse_map_into(J, G, out):
    """Jᵀ G J into ``out``: the joint-space impulse map, shared by (19)/(20) and (22)."""
    out[:, :] = 0.0
    for r in range(3):
        for k in range(J.shape[1]):
            gk = G[r, 0] * J[0, k] + G[r, 1] * J[1, k] + G[r, 2] * J[2, k]     # (G J)_rk
            for j in range(J.shape[1]):
                out[j, k] += J[r, j] * gk


@kernel
def jump_matrix_into(M_inv, JtGJ, out):
    """B = M⁻¹ Jᵀ G J of (22) into ``out``."""
    n = M_inv.shape[0]
    for j in range(n):
        for k in range(n):
            acc = 0.0
            for i in range(n):
                acc += M_inv[j, i] * JtGJ[i, k]
            out[j, k] = acc


@kernel
def impulsive_torque_matrix_into(JtGJ, delta_t, out):
    """T = Jᵀ G J / δt of (19) into ``out``."""
    n = JtGJ.shape[0]
    for j in range(n):
        for k in range(n):
            out[j, k] = JtGJ[j, k] / delta_t


@kernel
def impact_matrices_into(J, M_inv, n, c, delta_t, model, G, JtGJ, B, T):
    """G of :func:`impulse_map`, Jᵀ G J, B of (22) and T of (19) at one state, into the
    outputs; False where M_eq does not exist."""
    if not impulse_map_into(J, M_inv, n, c, model, G):
        return False
    joint_impulse_map_into(J, G, JtGJ)
    jump_matrix_into(M_inv, JtGJ, B)
    impulsive_torque_matrix_into(JtGJ, delta_t, T)
    return True


def joint_velocity_jump_eq22(J: np.ndarray, M_inv: np.ndarray, n: np.ndarray, c_max: float,
                             dq_minus: np.ndarray, model: str = 'paper') -> np.ndarray:
    """(22) evaluated at a given pre-impact joint velocity q̇⁻ [rad/s]."""
    return jump_matrix_eq22(J, M_inv, n, c_max, model) @ np.asarray(dq_minus, dtype=float)


def impulsive_torque_matrix_eq19(J: np.ndarray, M_inv: np.ndarray, n: np.ndarray, c: float,
                                 delta_t: float, model: str = 'paper',
                                 G: Optional[np.ndarray] = None,
                                 JtGJ: Optional[np.ndarray] = None) -> np.ndarray:
    """(19): T with δτ = T q̇⁻; for the paper's model T = −(1 + c)/δt · J_M† P_n J.

    ``G`` may pass a precomputed :func:`impulse_map` for the same arguments, ``JtGJ`` the
    product Jᵀ G J.
    """
    check_impact_duration(delta_t)
    if JtGJ is None:
        JtGJ = _joint_impulse_map(J, M_inv, n, c, model, G)
    out = np.empty_like(JtGJ)
    impulsive_torque_matrix_into(JtGJ, float(delta_t), out)
    return out


def check_impact_duration(delta_t: float) -> None:
    """Raise ConfigurationError unless δt > 0."""
    if delta_t <= 0:
        raise ConfigurationError(f'impact duration delta_t must be > 0 s, got {delta_t}')


def impulsive_torque_eq19(J: np.ndarray, M_inv: np.ndarray, n: np.ndarray, c: float,
                          delta_t: float, dq_minus: np.ndarray,
                          model: str = 'paper') -> np.ndarray:
    """(19) evaluated at q̇⁻: the predicted impulsive joint torque δτ [Nm]."""
    return impulsive_torque_matrix_eq19(J, M_inv, n, c, delta_t, model) @ np.asarray(dq_minus)


def max_normal_velocity_closed_form(J: np.ndarray, M_inv: np.ndarray, n: np.ndarray, c: float,
                                    delta_t: float, dtau_max: np.ndarray) -> float:
    """Largest normal contact speed |nᵀṗ⁻| whose predicted impulse keeps |δτ| ≤ δτ_max.

    Derivation (paper model, from (19)): with ṗ⁻ = J q̇⁻ only its normal part v = nᵀṗ⁻ enters,
    δτ = −(1 + c)/δt · v · J_M† n, so each joint i caps |v| at
    δτ_max,i δt / ((1 + c) |(J_M† n)_i|). The answer is the smallest cap [m/s].
    """
    n = unit_normal(n)
    return max_normal_velocity_from_lever(weighted_pseudo_inverse_eq19(J, M_inv) @ n, c,
                                          delta_t, dtau_max)


def max_normal_velocity_from_lever(lever: np.ndarray, c: float, delta_t: float,
                                   dtau_max: np.ndarray) -> float:
    """The closed form of :func:`max_normal_velocity_closed_form` from the lever J_M† n
    itself (e.g. a simulator's, computed with its own M and J) [m/s]."""
    lever = np.abs(np.asarray(lever, dtype=float))
    caps = np.where(lever > 1e-12, np.asarray(dtau_max) * delta_t / ((1.0 + c) *
                    np.maximum(lever, 1e-12)), np.inf)
    return float(np.min(caps))


def restitution_for_speed(v_n: float, c_max: float, threshold: float) -> float:
    """Velocity-dependent restitution (not in the paper): 0 below ``threshold``, else c̄.

    Bullet, like many rigid-contact engines, applies no restitution to contacts approaching
    slower than its restitution velocity threshold, so slow re-contacts are fully inelastic.
    The constraints keep c̄ (an upper bound, the conservative choice); this model is for
    predicting what a simulator with such a threshold does, e.g. to score (22) per impact.
    """
    return float(c_max) if v_n >= threshold else 0.0
