# SPDX-License-Identifier: BSD-3-Clause
"""The robust form of the impact constraints: (16), (17), (20), (22) for a declared uncertainty.

Not in the paper. Its constraints hold for one model: the restitution upper bound c̄, the URDF's
inertias, a command that acts at once and an exact force sensor. A robot differs from its
model in each, and the paper's form then keeps its bound only for the nominal robot (in the
default study set of docs/study.md, 64 % of the worlds within 1.05 ×, up to 3.4 ×). The
controller is given the set it must be robust to (parameters ``uncertainty_*``) and bounds the
worst case in it; ``robust:=false`` is the paper's nominal form. What each piece bounds:

- **Restitution c ∈ [c_min, c_max].** (19)-(20) are linear in (1 + c), so the largest impulsive
  torque over the interval is at c_max. The post-impact velocity and position of (16)-(17),
  q̇⁺ + s δq̇(c_max) with s = (1 + c)/(1 + c_max) ∈ [0, 1] (s = 0: no impact), are affine in s,
  so their bounds at s = 1 and at s = 0 ((7)-(8), always in the QP) hold for every c in the
  interval: c_max in (22) is the robust form (:func:`robust_restitution_eq22`).
- **Inertia.** With the true joint-space inertia M' = (1 + e) M, the impulse of (19) scales by
  (1 + e) and the jump δq̇ = M'⁻¹ Jᵀ Π does not change. The declared relative error ρ is the
  bound on that factor; (20) then bounds the model's impulsive torque by δτ_max / (1 + ρ)
  (:func:`robust_impulsive_torque_bound_eq20`). For errors that differ between links the
  factor is configuration dependent: for the default study set (masses ±5 %, inertias and
  centres of mass ±10 %) its largest value over 400 random draws and postures of the UR5 is
  1.104 (docs/study.md), which ``uncertainty_inertia`` = 0.1 does not quite cover on its own;
  the study measures what the whole set does.
- **Delay d ∈ [0, d_max] control periods.** A command computed from the state at t_k acts over
  [t_{k+d}, t_{k+d+1}], from the state the d previous commands will have produced. The rows of
  :func:`~impact_qp.core.constraints.impact_limits_after_delay` write (16), (17), (20) at each
  such state, rolled forward with the controller's model (:mod:`~impact_qp.core.delay`), so
  the impact at the command's next step is bounded whichever delay the robot has.
- **Force sensing.** A contact threshold below the sensor's bias and noise makes noise look
  like the wall (the controller then believes the wall is where the tip is and never reaches
  it: 59 of 200 runs of the default study). :func:`contact_force_threshold` puts it above the
  declared bias and ``NOISE_SIGMAS`` standard deviations of the noise.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

# Standard deviations of force noise between the declared bias and the contact threshold: a
# normal sample beyond 6 sigma has probability 1e-9, about 3e-4 over the 275 000 force samples
# of a 459-sample study at 200 Hz for 3 s.
NOISE_SIGMAS = 6.0


@dataclasses.dataclass(frozen=True)
class UncertaintySet:
    """What the controller is told the robot may differ in from its model."""

    restitution_max: float = 0.9        # c_max of the restitution interval
    inertia_error: float = 0.1          # ρ: relative error of the inertia an impact sees
    delay_max_steps: int = 1            # d_max: control periods a command may act late
    force_noise_std: float = 0.5        # σ of the force sensor's white noise, per axis [N]
    force_bias_max: float = 2.0         # largest |bias| of the force sensor [N]

    @classmethod
    def of(cls, cfg) -> Optional['UncertaintySet']:
        """The declared set of a :class:`~impact_qp.core.config.ControllerConfig`, or None
        for the paper's nominal form (``robust:=false``)."""
        if not cfg.robust:
            return None
        return cls(restitution_max=cfg.uncertainty_restitution_max,
                   inertia_error=cfg.uncertainty_inertia,
                   delay_max_steps=cfg.uncertainty_delay_steps,
                   force_noise_std=cfg.uncertainty_force_noise_std,
                   force_bias_max=cfg.uncertainty_force_bias)


def robust_restitution_eq22(c_nominal: float, unc: Optional[UncertaintySet]) -> float:
    """The restitution of (19), (20) and (22): c̄ nominally, the interval's c_max robustly.

    (19)-(20) grow with (1 + c) and (16)-(17) are affine in the jump's scale (module
    docstring), so c_max is the worst case of the declared interval; never below c̄.
    """
    if unc is None:
        return float(c_nominal)
    return max(float(c_nominal), float(unc.restitution_max))


def robust_impulsive_torque_bound_eq20(dtau_max: np.ndarray,
                                       unc: Optional[UncertaintySet]) -> np.ndarray:
    """The bound (20) puts on the model's impulsive torque: δτ_max / (1 + ρ) robustly.

    An impact on a robot whose inertia is (1 + e) times the model's, |e| ≤ ρ, takes (1 + e)
    times the model's impulse: bounding the model's by δτ_max / (1 + ρ) keeps the robot's
    within δτ_max. Nominally (``unc`` None) δτ_max itself.
    """
    dtau_max = np.asarray(dtau_max, dtype=float)
    if unc is None or unc.inertia_error == 0.0:
        return dtau_max
    return dtau_max / (1.0 + float(unc.inertia_error))


def contact_force_threshold(floor: float, unc: Optional[UncertaintySet]) -> float:
    """Normal force above which the tip counts as touching [N].

    Nominally the configured ``contact_force_threshold`` (``floor``). Robustly the floor plus
    the declared bias plus ``NOISE_SIGMAS`` σ: a sensor within its declaration never reads
    that much off the wall, and any press the controller regulates (tens of newtons) is
    far above it.
    """
    if unc is None:
        return float(floor)
    return float(floor) + float(unc.force_bias_max) + NOISE_SIGMAS * float(unc.force_noise_std)
