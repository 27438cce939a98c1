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

import collections
from typing import Deque, Iterable, Optional, Tuple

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


class DelayIdentifier:
    """Which delay d ∈ {0, ..., d_max} the arm has, from how its velocity follows the commands.

    Not in the paper; part of the robust form (:mod:`impact_qp.core.robust`). The hypotheses
    are the known delay k plus d (``known``; the returned d is the extra one). Under a delay of
    d periods, the velocity change over [t_{k-1}, t_k] is the acceleration of the command
    computed d + 1 steps before: r_d = q̇_k − q̇_{k-1} − Δt q̈_{k-1-d} is then model error and
    noise only, while the other hypotheses leave the difference of two commands. Hedging for
    every delay at once has a cost of its own: a command bounded under both d = 0 and d = 1
    counts the previous command's acceleration twice under one of them, and the fastest
    admissible commands alternate (a period-2 oscillation of the approach velocity that grew
    to ±0.1 m/s before an impact at 1.7 × the bound). That oscillation is also what makes the
    hypotheses distinguishable: an exponentially weighted sum S_d of |r_d|² over free-motion
    steps (no contact force, no impact, consecutive periods) rejects every hypothesis whose
    S_d exceeds ``ratio`` times the smallest by more than ``floor``; once one is left it is
    the arm's delay, kept until :meth:`reset`. Where the commands do not vary, the hypotheses
    stay open and the robust rows cover all of them.
    """

    def __init__(self, d_max: int, dt: float, known: int = 0, window: float = 20.0,
                 ratio: float = 10.0, min_samples: int = 10, floor: float = 1e-3) -> None:
        self.d_max = int(d_max)
        self.known = int(known)            # the known delay k: hypotheses are k + d
        self.dt = float(dt)
        self.decay = 1.0 - 1.0 / float(window)
        self.ratio = float(ratio)
        self.min_samples = int(min_samples)
        self.floor = float(floor)          # [(rad/s)²]
        self.reset()

    def reset(self) -> None:
        """Forget the evidence and any decision (after a reset of the controller)."""
        self._ddq: Deque[np.ndarray] = collections.deque(maxlen=self.known + self.d_max + 1)
        self._last: Optional[Tuple[float, np.ndarray]] = None
        self.S = np.zeros(self.d_max + 1)
        self.samples = 0
        self.identified: Optional[int] = None if self.d_max > 0 else 0

    def observe(self, t: float, dq: np.ndarray, usable: bool) -> Optional[int]:
        """The measured velocity at ``t`` (before this step's command); ``usable`` false where
        something but the commands moved the arm (contact, impact) or the state is bad. Returns
        the identified delay, or None while more than one hypothesis is open."""
        if self.identified is not None:
            return self.identified
        last, self._last = self._last, ((t, np.array(dq, dtype=float)) if usable else None)
        if self._last is None or last is None or len(self._ddq) <= self.known + self.d_max or \
                not 0.5 * self.dt < t - last[0] < 1.5 * self.dt:
            return None
        change = self._last[1] - last[1]
        for d in range(self.d_max + 1):
            r = change - self.dt * self._ddq[self.known + d]
            self.S[d] = self.decay * self.S[d] + float(r @ r)
        self.samples += 1
        if self.samples >= self.min_samples:
            best = int(np.argmin(self.S))
            others = np.delete(self.S, best)
            if np.all(others > self.ratio * self.S[best] + self.floor):
                self.identified = best
        return self.identified

    def record(self, ddq: np.ndarray, ok: bool) -> None:
        """The acceleration the command just computed asks for (a fallback's too); ``ok``
        false breaks the chain of consecutive observations."""
        self._ddq.appendleft(np.array(ddq, dtype=float))
        if not ok:
            self._last = None
