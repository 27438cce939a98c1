# SPDX-License-Identifier: BSD-3-Clause
"""The world of the simulation bridge: one torque-controlled arm, a tip and a static wall.

ROS-free on purpose (no rclpy import), so tests, benchmarks and evaluation scripts can run it
directly. Conventions (shared with the controller):

- World frame = robot base frame. Units SI (m, rad, s, N, Nm).
- ``n`` is the wall face's outward unit normal (towards the robot); the approach velocity of the
  contact point is ``v_n = -nᵀ ṗ`` (positive towards the wall).
- The contact point is the controller's: ``contact_frame`` + ``contact_offset``. A small sphere
  (or a thin palm box) is attached there by a fixed joint so that its front point along the
  frame's z axis *is* the contact point.
- The contact wrench is what the wall exerts on the tip (like a force/torque sensor between the
  tool and the tip), in world axes, torque about the contact point. Contacts of other robot links
  with the wall act on the robot but are only counted, not put in the wrench.

The physics engine is a backend of :mod:`sim_bridge.engines` (``config.engine``: pybullet, the
default, DART or MuJoCo; docs/sim_bridge.md, "Engines"); this module holds what does not depend
on it: the wall placement, the impact records, the sensor model, the command delay, the
statistics.

The parts have modules of their own: the arm with its tip (:mod:`sim_bridge.robot`), the
configuration (:mod:`sim_bridge.world_config`), contact sensing (:mod:`sim_bridge.contact`)
and the impact records (:mod:`sim_bridge.impacts`); their public names are importable from
here too.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from typing import Callable, Deque, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from impact_qp.core.errors import ConfigurationError, InputError
from impact_qp.core.robots import RobotSpec, mount_warning, resolve_robot
from sim_bridge.contact import CONTACT_FORCE_EPS
from sim_bridge.engines import make_engine
from sim_bridge.engines.bullet import WALL_FRICTION, WALL_HALF_THICKNESS, WALL_RESTITUTION
from sim_bridge.impacts import ImpactEvent, ImpactTracker, json_safe
from sim_bridge.robot import TIP_JOINT, TIP_LINK, TIP_SHAPES, effort_limits, tip_urdf_text
from sim_bridge import uncertainty
from sim_bridge.world_config import WALL_COLLISION_MODES, WorldConfig

__all__ = ['CONTACT_FORCE_EPS', 'ImpactEvent', 'MAX_KEPT_IMPACTS', 'SimWorld', 'StepResult',
           'TIP_JOINT', 'TIP_LINK', 'TIP_SHAPES', 'WALL_COLLISION_MODES', 'WorldConfig',
           'tip_urdf_text', 'WALL_FRICTION', 'WALL_RESTITUTION']

MAX_KEPT_IMPACTS = 10000   # impacts SimWorld.impacts keeps per episode
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False

TorqueLike = Union[Sequence[float], np.ndarray, Callable[[np.ndarray, np.ndarray], np.ndarray]]


@dataclasses.dataclass
class StepResult:
    """What one :meth:`SimWorld.step` call did.

    Attributes:
        time: sim time after the call [s].
        n_steps: physics steps taken.
        tau_applied: torque applied in the last physics step (after clipping) [Nm].
        clipped_joints: names of the joints whose torque was clipped in any of the steps.
        clipped_steps: physics steps of the call with at least one clipped joint.
        new_impacts: impact events completed during the call.
        contact_steps: physics steps of the call with tip-wall contact.
        other_contact_steps: physics steps with a contact of another robot link.
        generalized_contact_impulse: Σ over the call's physics steps of Σ_l J_lᵀ f_l dt, the
            generalised impulse the wall gave the arm through every link [N m s per joint].

    """

    time: float
    n_steps: int
    tau_applied: np.ndarray
    clipped_joints: Tuple[str, ...]
    clipped_steps: int
    new_impacts: List[ImpactEvent]
    contact_steps: int
    other_contact_steps: int
    generalized_contact_impulse: Optional[np.ndarray] = None


def _rotation_x_to(n: np.ndarray) -> Tuple[float, float, float, float]:
    """Quaternion (x, y, z, w) rotating the x axis onto the unit vector n."""
    x = np.array([1.0, 0.0, 0.0])
    axis = np.cross(x, n)
    s = np.linalg.norm(axis)
    c = float(np.dot(x, n))
    if s < 1e-12:
        if c > 0:
            return (0.0, 0.0, 0.0, 1.0)
        return (0.0, 0.0, 1.0, 0.0)  # half turn about z
    axis = axis / s
    angle = math.atan2(s, c)
    h = math.sin(angle / 2.0)
    return (axis[0] * h, axis[1] * h, axis[2] * h, math.cos(angle / 2.0))


# The start-up check: a tool axis further than this from the direction into the wall is named.
TOOL_FACING_WARN_DEG = 30.0


class SimWorld:
    """A torque-controlled arm with a contact tip in front of a static wall.

    Joint order everywhere is :attr:`joint_names` (the URDF's actuated joints in tree order).
    :attr:`time` keeps running across :meth:`reset` (it is the ``/clock`` of the bridge).
    """

    def __init__(self, config: Optional[WorldConfig] = None) -> None:
        self.config = config = dataclasses.replace(config or WorldConfig())
        config.validate()
        self.spec: RobotSpec = resolve_robot(config.robot, config.contact_frame,
                                             config.contact_offset, config.tool_axis,
                                             config.gravity_vector())
        self.n_vec = np.asarray(config.wall_normal, dtype=float)
        self.n_vec = self.n_vec / np.linalg.norm(self.n_vec)
        # The simulator's errors (sim_bridge.uncertainty): the sensors see the nominal normal's
        # bias, the wall face has the true (possibly tilted) one.
        self.wall_normal_nominal = self.n_vec
        self.n_vec = uncertainty.tilted_normal(self.n_vec, config.wall_tilt_deg,
                                               config.wall_tilt_azimuth_deg)
        self.dt = 1.0 / float(config.physics_rate_hz)
        self._wall_half_thickness = WALL_HALF_THICKNESS
        self._wall_quat = _rotation_x_to(self.n_vec)
        self.engine = make_engine(config, self.spec, self.dt, self._wall_quat)
        self._closed = False
        try:
            self._build()
        except Exception:
            self.close()
            raise
        self._steps_total = 0
        # The last MAX_KEPT_IMPACTS impacts of the episode (bounded memory however long it runs).
        self.impacts: Deque[ImpactEvent] = collections.deque(maxlen=MAX_KEPT_IMPACTS)
        self.wall_distance = 0.0
        self.warnings: List[str] = []
        self.reset_stats()
        self.protruding_links = self._protruding_links()
        if self.protruding_links:
            self.warnings.append(
                f'links {", ".join(self.protruding_links)} reach past the contact point along '
                'the tool axis at q0: they touch a wall in front of the tool before the tip '
                '(move contact_offset further along tool_axis, or set wall_collision=tip)')
        facing = self.tool_facing_angle()
        if facing > TOOL_FACING_WARN_DEG:
            axis = self.tool_axis_world()
            self.warnings.append(
                f'the tool axis points {facing:.0f} deg away from the wall at q0 (along '
                f'[{", ".join(f"{v:.2f}" for v in axis)}] in the world; the wall is at '
                f'-wall_normal = [{", ".join(f"{-v:.2f}" for v in self.n_vec)}]): another part '
                'of the arm may touch first; set tool_axis (in contact_frame), q0 or '
                'wall_normal')
        mount = mount_warning(self.spec)
        if mount:
            self.warnings.append(mount)
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        eng, cfg = self.engine, self.config
        if eng.name == 'pybullet':
            # pybullet's handles, for the callers that reach into the client.
            self._p, self._cid, self.robot, self.wall = eng.p, eng.cid, eng.robot, eng.wall
        self._front = eng.front
        self._tip_link = eng.tip_link
        self._link_names: Dict[int, str] = eng.link_names
        self.joint_names: List[str] = list(eng.joint_names)
        self.dof = len(self.joint_names)
        self.sensors = uncertainty.SensorModel(cfg, self.wall_normal_nominal, self.dof)
        self.delay = uncertainty.CommandDelay(cfg.control_delay_steps, lambda q, dq: (
            self.safe_torque(q, dq, uncertainty.HOLD_DAMPING_TIME_S)))
        self.q_min, self.q_max, self.dq_max = eng.q_min, eng.q_max, eng.dq_max
        self.effort_limits = effort_limits(cfg.torque_limit, eng.urdf_effort, self.joint_names)
        q0 = self.spec.q0 if cfg.q0 is None else cfg.q0
        self.q0 = np.zeros(self.dof) if q0 is None else self._vector(q0, 'q0')
        self._impact_tracker = ImpactTracker(self._link_names, self._tip_link)

    @property
    def impact_window_steps(self) -> int:
        """Physics steps one impact window may span: ``impact_window_steps``, at least the
        engine's own (a soft contact lasts several steps)."""
        return max(int(self.config.impact_window_steps), self.engine.min_impact_window_steps)

    def set_contact_parameters(self, restitution: Optional[float] = None,
                               friction: Optional[float] = None,
                               restitution_velocity_threshold: Optional[float] = None) -> None:
        """Change the effective contact coefficients at run time."""
        cfg = dataclasses.replace(self.config)
        if restitution is not None:
            cfg.restitution = float(restitution)
        if friction is not None:
            cfg.friction = float(friction)
        if restitution_velocity_threshold is not None:
            cfg.restitution_velocity_threshold = float(restitution_velocity_threshold)
        cfg.validate()
        self.config = cfg
        self.engine.set_contact_coefficients(cfg.restitution, cfg.friction,
                                             cfg.restitution_velocity_threshold)

    def _vector(self, values, name: str) -> np.ndarray:
        arr = np.asarray(values, dtype=float).reshape(-1)
        if arr.shape != (self.dof,):
            raise InputError(f'{name} needs {self.dof} values ({", ".join(self.joint_names)}), '
                             f'got {arr.size}')
        if not np.all(np.isfinite(arr)):
            raise InputError(f'{name} is not finite: {arr.tolist()}')
        return arr

    # ------------------------------------------------------------------ properties
    @property
    def n(self) -> np.ndarray:
        """Wall outward unit normal (world) — a copy."""
        return self.n_vec.copy()

    @property
    def time(self) -> float:
        """Sim time [s]: physics steps since construction × dt (monotonic across resets)."""
        return self._steps_total * self.dt

    @property
    def steps(self) -> int:
        """Physics steps since construction."""
        return self._steps_total

    @property
    def time_ns(self) -> int:
        """Sim time in integer nanoseconds (exact for stamps)."""
        return int(round(self._steps_total * 1e9 / float(self.config.physics_rate_hz)))

    @property
    def wall_face_point(self) -> np.ndarray:
        """A point of the wall face (world) [m]."""
        return self._wall_point.copy()

    # ------------------------------------------------------------------ reset and state
    def wall_distance_for_seed(self, seed: int) -> float:
        """Random wall distance drawn from ``seed`` (uniform in [min, max]) [m]."""
        rng = np.random.default_rng(int(seed))
        return float(rng.uniform(self.config.wall_distance_min, self.config.wall_distance_max))

    def reset(self, seed: Optional[int] = None, wall_distance: Optional[float] = None,
              q0: Optional[Sequence[float]] = None,
              dq0: Optional[Sequence[float]] = None) -> float:
        """Put the arm at q0 (rest unless dq0) and the wall in front of the tip.

        ``seed`` None keeps the current seed; ``wall_distance`` None uses the config's, and
        when that is None too a distance drawn from the seed. The impact list is cleared.
        Returns the wall distance [m].
        """
        cfg = self.config
        if seed is not None:
            cfg.seed = int(seed)
        if q0 is not None:
            self.q0 = self._vector(q0, 'q0')
        if wall_distance is None:
            wall_distance = cfg.wall_distance
        if wall_distance is None:
            wall_distance = self.wall_distance_for_seed(cfg.seed)
        wall_distance = float(wall_distance)
        if not (math.isfinite(wall_distance) and wall_distance >= 0):
            raise ConfigurationError(f'wall_distance must be >= 0 m, got {wall_distance}')
        self.set_state(self.q0, np.zeros(self.dof) if dq0 is None else dq0)
        p_c = self.contact_point()
        self._wall_point = p_c - wall_distance * self.n_vec
        centre = self._wall_point - self._wall_half_thickness * self.n_vec
        self.engine.place_wall(centre.tolist(), self._wall_quat)
        self.wall_distance = wall_distance
        self.impacts.clear()
        self.delay.clear()
        self._reset_contact_tracking()
        return wall_distance

    def _protruding_links(self, margin: float = 1e-4) -> List[str]:
        """Robot links (other than the tip) that cross the plane through the contact point
        normal to the wall at q0 (checked with the wall placed at distance 0)."""
        self.reset(wall_distance=0.0)
        return [self._link_names[link]
                for link, dist in self.engine.link_distances(0.01).items() if dist < -margin]

    def other_links_clearance(self, max_distance: float = 0.1) -> float:
        """Smallest distance of a robot link other than the tip to the wall [m].

        Negative when a link penetrates the wall; ``max_distance`` when none is closer.
        """
        best = float(max_distance)
        for dist in self.engine.link_distances(max_distance).values():
            best = min(best, dist)
        return best

    def reset_stats(self) -> None:
        """Zero :attr:`stats` (cumulative since construction otherwise, across resets)."""
        self.stats = {
            'physics_steps': 0, 'clipped_steps': 0, 'contact_steps': 0, 'other_contact_steps': 0,
            'clipped_per_joint': np.zeros(self.dof, dtype=int),
            'max_dq_ratio': np.zeros(self.dof),
            'q_limit_violation_samples': np.zeros(self.dof, dtype=int),
            'max_q_limit_violation': np.zeros(self.dof),
        }

    def _reset_contact_tracking(self) -> None:
        self._store(*self._read_state())
        self._in_contact = self.engine.tip_touching()
        self._impact_tracker.restart(self.engine.links_touching())
        self._last_force = np.zeros(3)
        self._last_torque = np.zeros(3)
        self._avg_force = np.zeros(3)
        self._avg_torque = np.zeros(3)
        self._tau_last = np.zeros(self.dof)

    def set_state(self, q: Sequence[float], dq: Optional[Sequence[float]] = None) -> None:
        """Teleport the arm; contact tracking restarts from here."""
        q = self._vector(q, 'q')
        dq = np.zeros(self.dof) if dq is None else self._vector(dq, 'dq')
        self.engine.set_state(q, dq)
        self._store(q.copy(), dq.copy())
        self._impact_tracker.restart()
        self._in_contact = False

    def _read_state(self) -> Tuple[np.ndarray, np.ndarray]:
        return self._convert(self.engine.raw_state())

    def _convert(self, raw) -> Tuple[np.ndarray, np.ndarray]:
        return self.engine.convert(raw)

    @property
    def _q(self) -> np.ndarray:
        if self._qdq is None:
            self._qdq = self._convert(self._raw)
        return self._qdq[0]

    @property
    def _dq(self) -> np.ndarray:
        if self._qdq is None:
            self._qdq = self._convert(self._raw)
        return self._qdq[1]

    def _store(self, q: np.ndarray, dq: np.ndarray) -> None:
        self._raw = None
        self._qdq = (q, dq)

    def state(self) -> Tuple[np.ndarray, np.ndarray]:
        """(q, q̇) of the actuated joints as the encoders report them [rad, rad/s] (copies):
        the true state plus the configured joint noise (:meth:`true_state` without it)."""
        q, dq = self.sensors.joint_state(self._steps_total, self._q, self._dq)
        return q.copy(), dq.copy()

    def true_state(self) -> Tuple[np.ndarray, np.ndarray]:
        """(q, q̇) of the actuated joints without sensor noise [rad, rad/s] (copies)."""
        return self._q.copy(), self._dq.copy()

    def _positions(self) -> np.ndarray:
        return self._q

    def _current(self) -> Tuple[np.ndarray, np.ndarray]:
        return self._q, self._dq

    # ------------------------------------------------------------------ kinematics
    def contact_point(self) -> np.ndarray:
        """Contact point (front point of the tip) in the world, current state [m]."""
        pos, R = self.engine.tip_frame()
        return pos + self._front * R[:, 2]

    def tool_axis_world(self) -> np.ndarray:
        """The tool axis (the tip's z axis) in the world, current state."""
        return self.engine.tip_frame()[1][:, 2]

    def tool_facing_angle(self) -> float:
        """Angle between the tool axis and the direction into the wall (−n) [deg]."""
        c = float(np.clip(-self.n_vec @ self.tool_axis_world(), -1.0, 1.0))
        return math.degrees(math.acos(c))

    def contact_point_velocity(self) -> np.ndarray:
        """Linear velocity of the contact point in the world, current state [m/s]."""
        return self.engine.contact_point_velocity(self._front)

    def normal_velocity(self) -> float:
        """Approach velocity v_n = -nᵀṗ of the contact point [m/s]."""
        return float(-self.n_vec @ self.contact_point_velocity())

    def contact_jacobian(self, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """World-aligned translation Jacobian of the contact point (3×dof), the engine's."""
        return self._jacobian_at(np.array([0.0, 0.0, self._front]), q)

    def _jacobian_at(self, local: np.ndarray, q: Optional[Sequence[float]] = None) -> np.ndarray:
        q = self._q if q is None else self._vector(q, 'q')
        return self.engine.jacobian(local, q)

    # ------------------------------------------------------------------ dynamics (the engine's)
    def mass_matrix(self, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """Joint-space inertia M(q) from the engine (tip included) [kg m²]."""
        q = self._q if q is None else self._vector(q, 'q')
        return self.engine.mass_matrix(q)

    def inverse_dynamics(self, q: Sequence[float], dq: Sequence[float],
                         ddq: Sequence[float]) -> np.ndarray:
        """τ = M q̈ + h(q, q̇) from the engine's RNEA (gravity as configured) [Nm]."""
        q, dq, ddq = self._vector(q, 'q'), self._vector(dq, 'dq'), self._vector(ddq, 'ddq')
        return self.engine.inverse_dynamics(q, dq, ddq)

    def gravity_torques(self, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """Gravity torques g(q) [Nm] (zero with gravity off)."""
        q = self._q if q is None else self._vector(q, 'q')
        return self.inverse_dynamics(q, np.zeros(self.dof), np.zeros(self.dof))

    def safe_torque(self, q: np.ndarray, dq: np.ndarray, damping_time_s: float = 0.2,
                    gravity_compensation: bool = True) -> np.ndarray:
        """Gravity compensation plus inertia-scaled damping τ = g(q) - M(q) q̇ / T_d [Nm].

        Scaling the damping by M gives every joint the same velocity decay time T_d, which stays
        stable for light wrist joints at any step dt < 2 T_d (a fixed gain does not).
        """
        tau = -self.mass_matrix(q) @ dq / float(damping_time_s)
        if gravity_compensation:
            tau = tau + self.gravity_torques(q)
        return tau

    # ------------------------------------------------------------------ stepping
    def clip_torque(self, tau: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(clipped τ, mask of clipped joints)."""
        clipped = np.clip(tau, -self.effort_limits, self.effort_limits)
        return clipped, clipped != tau

    def step(self, tau: TorqueLike, n_physics_steps: int = 1) -> StepResult:
        """Apply τ (clipped to the effort limits) and take ``n_physics_steps`` physics steps.

        ``tau`` is a vector in :attr:`joint_names` order, held over the steps, or a callable
        ``tau(q, dq)`` evaluated before every physics step. With ``control_delay_steps`` k, a
        vector τ is applied k calls later (:class:`sim_bridge.uncertainty.CommandDelay`). The
        contact wrench is averaged
        over the steps of this call (:meth:`contact_wrench`). Velocity and position-limit
        statistics are sampled at the end of each call and at impacts.

        Raises:
            InputError: τ has the wrong length or is not finite.

        """
        n_steps = int(n_physics_steps)
        if n_steps < 1:
            raise InputError(f'n_physics_steps must be >= 1, got {n_physics_steps}')
        eng = self.engine
        step_sim, get_states, get_contacts = eng.step, eng.raw_state, eng.contacts
        read_contacts = eng.read_contacts
        stats = self.stats
        clipped_any = np.zeros(self.dof, dtype=bool)
        clipped_steps = contact_steps = other_steps = 0
        new_impacts: List[ImpactEvent] = []
        f_sum = np.zeros(3)
        m_sum = np.zeros(3)
        gen_sum = np.zeros(self.dof)
        applied = forces = mask = None
        tau = self.delay.push(tau)
        if not callable(tau):
            applied, mask = self.clip_torque(self._vector(tau, 'tau'))
            forces = applied.tolist()
        tracker = self._impact_tracker
        for _ in range(n_steps):
            if callable(tau):
                applied, mask = self.clip_torque(
                    self._vector(tau(self._q.copy(), self._dq.copy()), 'tau'))
                forces = applied.tolist()
            if mask.any():
                clipped_any |= mask
                clipped_steps += 1
                stats['clipped_per_joint'] += mask
            raw_pre, qdq_pre = self._raw, self._qdq
            t_start = self._steps_total * self.dt
            step_sim(forces)
            self._steps_total += 1
            self._raw = get_states()
            self._qdq = None
            pts = get_contacts()
            if not pts and tracker.idle:
                self._last_force = self._last_torque = _ZERO3
                continue
            # Slow path: contacts now, or a contact just ended, or an impact window is open.
            reading = read_contacts(pts, self._positions, self.contact_point)
            in_contact = reading.point is not None
            contact_steps += in_contact
            other_steps += reading.other
            f_sum += reading.force
            m_sum += reading.torque
            gen_sum += reading.generalized * self.dt
            self._last_force, self._last_torque = reading.force, reading.torque

            def pre(raw_pre=raw_pre, qdq_pre=qdq_pre):
                return qdq_pre if qdq_pre is not None else self._convert(raw_pre)

            event = tracker.observe(self, t_start, reading, pre, self._current, applied)
            if event is not None:
                new_impacts.append(event)
            self._in_contact = in_contact
        self._tau_last = applied
        self._sample_limits()
        stats['physics_steps'] += n_steps
        stats['clipped_steps'] += clipped_steps
        stats['contact_steps'] += contact_steps
        stats['other_contact_steps'] += other_steps
        self._avg_force = f_sum / n_steps
        self._avg_torque = m_sum / n_steps
        self.impacts.extend(new_impacts)
        return StepResult(
            time=self.time, n_steps=n_steps, tau_applied=self._tau_last.copy(),
            clipped_joints=tuple(nm for nm, c in zip(self.joint_names, clipped_any) if c),
            clipped_steps=clipped_steps, new_impacts=new_impacts, contact_steps=contact_steps,
            other_contact_steps=other_steps, generalized_contact_impulse=gen_sum)

    def _sample_limits(self) -> None:
        """Update the max |q̇|/limit and position-limit violation statistics."""
        stats = self.stats
        q, dq = self._q, self._dq
        np.maximum(stats['max_dq_ratio'], np.abs(dq) / self.dq_max, out=stats['max_dq_ratio'])
        viol = np.maximum(self.q_min - q, q - self.q_max)
        if np.any(viol > 0):
            stats['q_limit_violation_samples'] += viol > 0
            np.maximum(stats['max_q_limit_violation'], viol, out=stats['max_q_limit_violation'])

    def free_acceleration(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """M⁻¹(τ - h(q, q̇)): the acceleration without contact [rad/s²]."""
        h = self.inverse_dynamics(q, dq, np.zeros(self.dof))
        return np.linalg.solve(self.mass_matrix(q), tau - h)

    # ------------------------------------------------------------------ outputs
    def contact_wrench(self, last_physics_step: bool = False) -> Tuple[np.ndarray, np.ndarray]:
        """(force, torque) of the wall on the tip, world axes, torque about the contact point.

        Averaged over the physics steps of the last :meth:`step` call, with the configured
        sensor noise and bias on the force (what the tip's sensor reports); or the last physics
        step's exact value with ``last_physics_step`` [N, Nm].
        """
        if last_physics_step:
            return self._last_force.copy(), self._last_torque.copy()
        force = self.sensors.force(self._steps_total, self._avg_force)
        return force.copy(), self._avg_torque.copy()

    @property
    def last_applied_torque(self) -> np.ndarray:
        """Torque applied in the last physics step (after clipping) [Nm]."""
        return self._tau_last.copy()

    @property
    def in_contact(self) -> bool:
        """The tip touched the wall in the last physics step."""
        return bool(self._in_contact)

    def stats_dict(self) -> Dict[str, object]:
        """JSON-safe statistics since the last reset (clipping, contacts, limits)."""
        return {key: json_safe(value) for key, value in self.stats.items()}

    def close(self) -> None:
        """Release the engine (idempotent)."""
        if not self._closed:
            self._closed = True
            self.engine.close()

    def __enter__(self) -> 'SimWorld':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
