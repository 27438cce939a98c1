# SPDX-License-Identifier: BSD-3-Clause
"""Actuation delay compensation: the state at the moment the next command acts.

Not in the paper. Its constraints (16)-(20) bound an impact "at the next control step", which
presumes the command computed from the state at t acts over [t, t + Δt]. When commands reach
the arm k periods late, the command computed at t acts over [t + kΔt, t + (k+1)Δt], from a
state that the k commands still in flight will have produced. A controller that plans from the
measured state then bounds the wrong step: with one period of delay the impact-aware QP broke
its impulsive-torque bound in 63 % of the samples of the default Monte-Carlo study (up to
3.4×, docs/study.md).

:func:`state_after_delay` rolls the measured state forward through the commands in flight with
the controller's own model, equation (1) of the paper, M(q) q̈ + N(q, q̇) = τ + Jᵀ f. Against
a wall the controller has already touched, the contact is a constraint rather than a measured
force: the measured force is the one of the last period, and feeding it forward makes a
period-2 limit cycle (58 N and 0 N on alternate periods, 194 impacts in 3 s of pressing).
Once the wall's position is known (the contact point's reach while the measured force said
it touched), the roll-forward removes any normal acceleration and velocity into it while the
contact point presses on it (the wall supplies whatever force that takes).
"""

from __future__ import annotations

from typing import Iterable, Optional, Tuple

import numpy as np

# A contact point this close to the known wall (or past it) is on it [m].
ON_WALL_TOLERANCE_M = 1e-3


def state_after_delay(model, q: np.ndarray, dq: np.ndarray, in_flight: Iterable[np.ndarray],
                      dt: float, normal: np.ndarray, wall_reach: Optional[float],
                      touching: bool = False) -> Tuple[np.ndarray, np.ndarray, Optional[float]]:
    """(q, q̇) after the commands ``in_flight`` (oldest first, each acting for ``dt``), and
    the wall's reach: ``wall_reach``, raised to the measured contact point's s = −nᵀp when
    the measured force says it ``touching`` (the contact point cannot pass the wall).

    Each period integrates q̈ = M⁻¹ (τ + Jᵀ f − N) of (1) with the trapezoidal rule on q. The
    measured force is never carried forward: it is the last period's, and an impact or a
    press does not outlast the period the way a command does. Off the wall, and whenever the
    contact point moves away from it, f = 0. On the wall (``wall_reach`` known and
    s = −nᵀp ≥ ``wall_reach`` − 1 mm) and not separating, f is the constraint force: the
    components of q̈ and q̇ that would move the contact point into the wall are projected out
    with the dynamically consistent inverse of J_n = nᵀJ.
    """
    q = np.array(q, dtype=float)
    dq = np.array(dq, dtype=float)
    for period, tau in enumerate(in_flight):
        st = model.update(q, dq, checked=True)
        if period == 0 and touching:
            reach = float(-normal @ st.p)
            wall_reach = reach if wall_reach is None else max(wall_reach, reach)
        jn = normal @ st.J                         # d(nᵀp)/dq: > 0 away from the wall
        ddq = st.M_inv @ (tau - st.N)
        pressing = wall_reach is not None and float(jn @ dq) <= 0.0 and \
            float(-normal @ st.p) >= wall_reach - ON_WALL_TOLERANCE_M
        if pressing:
            minv_jn = st.M_inv @ jn
            w = float(jn @ minv_jn)
            a_n = float(jn @ ddq + normal @ st.dJ_dq)
            if a_n < 0.0 and w > 0.0:               # accelerating into the wall
                ddq = ddq - minv_jn * (a_n / w)
        dq_next = dq + ddq * dt
        if pressing:
            v_n = float(jn @ dq_next)
            if v_n < 0.0 and w > 0.0:               # moving into the wall
                dq_next = dq_next - minv_jn * (v_n / w)
        q = q + 0.5 * (dq + dq_next) * dt
        dq = dq_next
    return q, dq, wall_reach
