# SPDX-License-Identifier: BSD-3-Clause
"""Impact events: the ground truth of each impact of the robot on the wall, and their metrics.

An :class:`ImpactTracker` watches the physics steps of a :class:`sim_bridge.world.SimWorld`:
it opens an impact when a link starts touching the wall, sums the contact impulse over the
impact window and closes it into an :class:`ImpactEvent` (velocities before and after, impulse,
impulsive torques, the simulator's own impact geometry). Evaluation only: the controller never
sees these records. ROS-free.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Dict, Optional, Tuple

import numpy as np

from sim_bridge.contact import NO_LINKS, ContactReading


@dataclasses.dataclass
class ImpactEvent:
    """Ground truth of one impact (for evaluation; the controller never sees it).

    An impact starts in a physics step where a robot link (the tip or any other) touches the
    wall after at least one physics step in which it did not. Its window is that step plus the
    following ones, while some contact lasts, up to ``impact_window_steps`` steps in total
    (default 1: Bullet and DART resolve a rigid impact in the first contact step; an engine
    whose contact lasts longer widens it: ``Engine.min_impact_window_steps``, MuJoCo's 50).
    Pre-impact values are those of the state before the window, post-impact values those after
    it. The tip fields
    (velocities, ``impulse_Ns``, ``measured_impulsive_torque_Nm``) describe the tip's contact
    point whichever link struck; the whole-arm fields sum every contacting link.

    Attributes:
        t_s: sim time at the start of the first contact step [s].
        normal_velocity_pre_mps: v_n = -nᵀṗ before the window [m/s] (> 0 approaching).
        normal_velocity_post_mps: v_n after the window [m/s] (< 0 on a rebound).
        tangential_velocity_pre_mps: |N_n ṗ| before the window [m/s].
        impulse_Ns: normal impulse nᵀΠ, Π = Σ_window f · dt_physics [N s].
        impulse_vector_Ns: Π in world axes (force on the robot) [N s].
        average_force_N: impulse_Ns / impact_duration (the paper's f̄ with δt) [N].
        impact_duration_s: the δt used.
        window_steps: physics steps in the window.
        q: joint positions before the window [rad].
        dq_pre, dq_post: joint velocities before and after the window [rad/s].
        measured_joint_velocity_jump: dq_post - dq_pre - Σ_window M⁻¹(τ - h) dt, i.e. the jump
            with the free-motion drift of the window removed [rad/s].
        measured_impulsive_torque_Nm: J_cᵀ Π / δt with J_c the engine's world-aligned translation
            Jacobian of the contact point at q [Nm].
        impulsive_torque_from_jump_Nm: M(q) · jump / δt, the generalised impulse the robot
            actually felt (includes lever arms of off-axis contact points) [Nm].
        contact_point: force-weighted contact position of the tip in the first step [m]
            (None when the tip did not touch in the window).
        other_links_in_contact: some robot link other than the tip touched the wall in the
            window (the jump then includes that contact).
        links: the links whose contact started this impact (URDF link names, the tip is
            ``impact_qp_tip``).
        tip_impact: the tip is one of ``links``.
        generalized_impulse_Ns: Σ_l J_lᵀ Π_l over every robot contact point of the window, J_l
            the engine's world-aligned translation Jacobian of the contact point on link l and
            Π_l the wall's impulse on it [N m s per joint].
        whole_arm_impulsive_torque_Nm: generalized_impulse_Ns / δt, the impulsive torque every
            joint felt from the wall, whichever links touched [Nm].
        normal_lever: J_M† n = Jᵀ (J M⁻¹ Jᵀ)⁻¹ n of the tip's contact point at q, with
            the engine's M and J (the simulator's own impact geometry; with its restitution c,
            (19) gives |δτ_i| = (1 + c)/δt · v_n · |lever_i|) [kg m].
        restitution: the effective restitution the engine applied to this contact (pybullet:
            0 below restitution_velocity_threshold, else the configured one).

    """

    t_s: float
    normal_velocity_pre_mps: float
    normal_velocity_post_mps: float
    tangential_velocity_pre_mps: float
    impulse_Ns: float
    impulse_vector_Ns: np.ndarray
    average_force_N: float
    impact_duration_s: float
    window_steps: int
    q: np.ndarray
    dq_pre: np.ndarray
    dq_post: np.ndarray
    measured_joint_velocity_jump: np.ndarray
    measured_impulsive_torque_Nm: np.ndarray
    impulsive_torque_from_jump_Nm: np.ndarray
    contact_point: Optional[np.ndarray]
    other_links_in_contact: bool
    links: Tuple[str, ...] = ()
    tip_impact: bool = True
    generalized_impulse_Ns: Optional[np.ndarray] = None
    whole_arm_impulsive_torque_Nm: Optional[np.ndarray] = None
    normal_lever: Optional[np.ndarray] = None
    restitution: Optional[float] = None

    @property
    def restitution_ratio(self) -> float:
        """-v_n⁺ / v_n⁻ (the measured restitution; nan for a zero approach speed)."""
        if abs(self.normal_velocity_pre_mps) < 1e-12:
            return float('nan')
        return -self.normal_velocity_post_mps / self.normal_velocity_pre_mps

    def to_dict(self) -> Dict[str, object]:
        """JSON-safe dict (floats and lists of floats; non-finite values become None)."""
        out: Dict[str, object] = {}
        for field in dataclasses.fields(self):
            out[field.name] = json_safe(getattr(self, field.name))
        out['restitution_ratio'] = json_safe(self.restitution_ratio)
        return out


def json_safe(value):
    """``value`` with numpy scalars and arrays as plain numbers and lists, non-finite floats as
    None (what ``json.dumps(allow_nan=False)`` accepts)."""
    if isinstance(value, np.ndarray):
        return [json_safe(float(v)) for v in value.reshape(-1)]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


@dataclasses.dataclass
class PendingImpact:
    """An impact whose window is still open."""

    t_s: float
    q: np.ndarray
    dq_pre: np.ndarray
    v_pre: np.ndarray
    impulse: np.ndarray
    drift: np.ndarray
    contact_point: Optional[np.ndarray]
    links: Tuple[str, ...]
    tip: bool
    generalized: np.ndarray
    steps: int = 0
    other: bool = False


def impact_event(world, pend: PendingImpact, q_post: np.ndarray,
                 dq_post: np.ndarray) -> ImpactEvent:
    """Close an impact window: the :class:`ImpactEvent` of ``pend`` with the state after it,
    from ``world``'s (the engine's) Jacobian and mass matrix."""
    v_post = world.contact_jacobian(q_post) @ dq_post
    jump = dq_post - pend.dq_pre - pend.drift
    delta_t = float(world.config.impact_duration)
    J = world.contact_jacobian(pend.q)
    n = world.n_vec
    v_pre = pend.v_pre
    impulse_n = float(n @ pend.impulse)
    M = world.mass_matrix(pend.q)
    lever = J.T @ np.linalg.solve(J @ np.linalg.solve(M, J.T), n)
    v_n = float(-n @ v_pre)
    restitution = world.engine.restitution_applied(v_n)
    return ImpactEvent(
        t_s=pend.t_s,
        normal_velocity_pre_mps=float(-n @ v_pre),
        normal_velocity_post_mps=float(-n @ v_post),
        tangential_velocity_pre_mps=float(np.linalg.norm(v_pre - n * (n @ v_pre))),
        impulse_Ns=impulse_n,
        impulse_vector_Ns=pend.impulse.copy(),
        average_force_N=impulse_n / delta_t,
        impact_duration_s=delta_t,
        window_steps=pend.steps,
        q=pend.q.copy(),
        dq_pre=pend.dq_pre.copy(),
        dq_post=dq_post.copy(),
        measured_joint_velocity_jump=jump,
        measured_impulsive_torque_Nm=J.T @ pend.impulse / delta_t,
        impulsive_torque_from_jump_Nm=M @ jump / delta_t,
        contact_point=None if pend.contact_point is None else pend.contact_point.copy(),
        other_links_in_contact=pend.other, links=pend.links, tip_impact=pend.tip,
        generalized_impulse_Ns=pend.generalized.copy(),
        whole_arm_impulsive_torque_Nm=pend.generalized / delta_t, normal_lever=lever,
        restitution=float(restitution))


State = Tuple[np.ndarray, np.ndarray]


class ImpactTracker:
    """Turns the contact readings of successive physics steps into impact events.

    An impact opens in a step where a link touches that did not touch in the step before, and
    stays open (summing impulse, generalised impulse and the free-motion drift) while some
    contact lasts, for at most ``impact_window_steps`` steps. The world passed to
    :meth:`observe` provides ``dt``, ``dof``, ``config``, ``n_vec``, ``contact_jacobian``,
    ``mass_matrix``, ``free_acceleration``, ``impact_window_steps`` and ``engine`` (it is not
    kept: no reference cycle).
    """

    def __init__(self, link_names: Dict[int, str], tip_link: int) -> None:
        self._link_names = link_names
        self._tip_link = tip_link
        self.pending: Optional[PendingImpact] = None
        self.links: frozenset = NO_LINKS       # links touching in the last step

    def restart(self, links_touching: frozenset = NO_LINKS) -> None:
        """Forget any open impact (a teleport or a reset); ``links_touching`` touch now."""
        self.pending = None
        self.links = links_touching

    @property
    def idle(self) -> bool:
        """No impact open and nothing touching: a step without contact points changes
        nothing."""
        return self.pending is None and not self.links

    def observe(self, world, t_start: float, reading: ContactReading, pre: Callable[[], State],
                post: Callable[[], State], tau: np.ndarray) -> Optional[ImpactEvent]:
        """Account for one physics step of ``world`` that started at ``t_start`` with torque
        ``tau``.

        ``pre()`` and ``post()`` give (q, q̇) before and after the step. Returns the impact
        whose window this step closed, if any.
        """
        dt = world.dt
        links = reading.links
        started = links - self.links
        if self.pending is None and started:
            q_pre, dq_pre = pre()
            self.pending = PendingImpact(
                t_s=t_start, q=q_pre.copy(), dq_pre=dq_pre.copy(),
                v_pre=world.contact_jacobian(q_pre) @ dq_pre, impulse=np.zeros(3),
                drift=np.zeros(world.dof), contact_point=reading.point,
                links=tuple(sorted(self._link_names[i] for i in started)),
                tip=self._tip_link in started, generalized=np.zeros(world.dof))
        pend = self.pending
        event = None
        if pend is not None:
            if links:
                q_pre, dq_pre = pre()
                pend.impulse += reading.force * dt
                pend.generalized += reading.generalized * dt
                pend.drift += world.free_acceleration(q_pre, dq_pre, tau) * dt
                pend.steps += 1
                pend.other = pend.other or reading.other
                if pend.contact_point is None:
                    pend.contact_point = reading.point
            if not links:  # the window closed at the end of the previous step
                event = impact_event(world, pend, *pre())
                self.pending = None
            elif pend.steps >= world.impact_window_steps:
                event = impact_event(world, pend, *post())
                self.pending = None
        self.links = links
        return event
