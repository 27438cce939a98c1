"""pybullet world of the simulation bridge: one torque-controlled arm, a tip and a static wall.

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

The pybullet settings follow the measurements of ``/work/shared/NOTES.md`` §3 (fixed step, no
sub-steps, contactERP = 0, contactSlop = 0, contact processing threshold ~0, restitution and
friction split between the bodies so that Bullet's product equals the configured value, no
damping, inertia from the URDF, velocity motors off, torque re-applied before every step).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from typing import Callable, Deque, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from impact_qp.core.errors import ConfigurationError, InputError
from impact_qp.core.robots import RobotSpec, prepared_urdf_text, resolve_robot

TIP_LINK = 'impact_qp_tip'
TIP_JOINT = 'impact_qp_tip_joint'
TIP_SHAPES = ('sphere', 'palm')
WALL_COLLISION_MODES = ('all', 'tip')
# Bullet multiplies the two bodies' coefficients; the wall carries 1.0 so that the tip's (and
# every robot link's) value is the effective one.
WALL_RESTITUTION = 1.0
WALL_FRICTION = 1.0
# A contact counts as "in contact" once its normal force is above this [N].
CONTACT_FORCE_EPS = 1e-9
MAX_KEPT_IMPACTS = 10000   # impacts SimWorld.impacts keeps per episode
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False

TorqueLike = Union[Sequence[float], np.ndarray, Callable[[np.ndarray, np.ndarray], np.ndarray]]


@dataclasses.dataclass
class WorldConfig:
    """Everything that defines a :class:`SimWorld`.

    Attributes:
        robot: example-robot-data name ('ur5', 'panda', ...) or a URDF path.
        contact_frame: frame carrying the contact point (None: the robot spec's).
        contact_offset: contact point in ``contact_frame`` [m] (None: the spec's).
        q0: start configuration [rad] in model joint order (None: the spec's q0).
        tip: 'sphere' (default) or 'palm' (thin flat box whose front face holds the contact
            point).
        tip_radius: sphere radius [m].
        tip_mass: mass of the tip body [kg].
        palm_size: palm box edge lengths (x, y, thickness along z) [m].
        wall_normal: outward unit normal of the wall face, towards the robot (normalised here).
        wall_distance: distance [m] along -n from the tip's start contact point to the wall face;
            None draws it from ``seed``, uniform in [wall_distance_min, wall_distance_max].
        wall_distance_min, wall_distance_max: range of the random distance [m].
        wall_size: edge length of the square wall face [m] (the box is 0.1 m thick).
        wall_collision: 'all' (every robot link collides with the wall) or 'tip' (only the tip;
            the rest of the arm passes through the wall).
        seed: seed of the wall placement.
        restitution: effective restitution coefficient of tip-wall contacts.
        friction: effective Coulomb friction coefficient of tip-wall contacts.
        restitution_velocity_threshold: Bullet applies no restitution to contacts approaching
            slower than this [m/s]; needed so that a pressed tip does not micro-bounce (NOTES §3).
            Impacts slower than it are fully inelastic.
        contact_processing_threshold: Bullet solves contacts whose gap is below this [m].
        solver_iterations: sequential-impulse iterations per physics step.
        physics_rate_hz: physics steps per second (fixed step 1/rate).
        gravity: gravity on (-9.81 m/s² along world z) or off.
        gui: open the pybullet GUI (needs a display).
        effort_limits: torque limits [Nm] (None: the URDF's effort attributes).
        max_command_ratio: a command above this multiple of the effort limit is absurd (the ROS
            node rejects it; the world only clips).
        impact_duration: δt of the paper [s]: ``average_force_N = impulse_Ns / impact_duration``.
        impact_window_steps: physics steps (from the first contact step, while the contact
            lasts) whose contact impulse makes one impact event.
        link_mass_scale: every link's mass and rotational inertia are multiplied by this in
            the simulator only (1.1 = the controller's model is 10 % light): a model error.

    """

    robot: str = 'ur5'
    contact_frame: Optional[str] = None
    contact_offset: Optional[Sequence[float]] = None
    q0: Optional[Sequence[float]] = None
    tip: str = 'sphere'
    tip_radius: float = 0.01
    tip_mass: float = 1e-3
    palm_size: Tuple[float, float, float] = (0.06, 0.06, 0.01)
    wall_normal: Sequence[float] = (-1.0, 0.0, 0.0)
    wall_distance: Optional[float] = None
    wall_distance_min: float = 0.08
    wall_distance_max: float = 0.25
    wall_size: float = 2.0
    wall_collision: str = 'all'
    seed: int = 0
    restitution: float = 0.8
    friction: float = 0.7
    restitution_velocity_threshold: float = 0.08
    contact_processing_threshold: float = 1e-6
    solver_iterations: int = 50
    physics_rate_hz: float = 1000.0
    gravity: bool = True
    gui: bool = False
    effort_limits: Optional[Sequence[float]] = None
    max_command_ratio: float = 10.0
    impact_duration: float = 0.005
    impact_window_steps: int = 1
    link_mass_scale: float = 1.0

    def validate(self) -> None:
        """Raise :class:`ConfigurationError` naming the first invalid field."""
        def positive(name: str) -> None:
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigurationError(f'{name} must be a finite number > 0, got {value!r}')

        for name in ('tip_radius', 'tip_mass', 'physics_rate_hz', 'max_command_ratio',
                     'impact_duration', 'wall_size', 'link_mass_scale'):
            positive(name)
        if self.tip not in TIP_SHAPES:
            raise ConfigurationError(f'tip must be one of {TIP_SHAPES}, got {self.tip!r}')
        if self.wall_collision not in WALL_COLLISION_MODES:
            raise ConfigurationError(f'wall_collision must be one of {WALL_COLLISION_MODES}, '
                                     f'got {self.wall_collision!r}')
        if len(self.palm_size) != 3 or min(self.palm_size) <= 0:
            raise ConfigurationError(f'palm_size needs 3 positive values, got {self.palm_size}')
        n = np.asarray(self.wall_normal, dtype=float).reshape(-1)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or np.linalg.norm(n) < 1e-9:
            raise ConfigurationError(
                f'wall_normal must be a finite nonzero 3-vector, got {list(self.wall_normal)}')
        lo, hi = self.wall_distance_min, self.wall_distance_max
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
            raise ConfigurationError(
                f'need 0 <= wall_distance_min <= wall_distance_max, got [{lo}, {hi}]')
        if self.wall_distance is not None and not (math.isfinite(self.wall_distance)
                                                   and self.wall_distance >= 0):
            raise ConfigurationError(
                f'wall_distance must be >= 0 m (or None for random), got {self.wall_distance}')
        if not 0.0 <= self.restitution <= 1.0:
            raise ConfigurationError(f'restitution must be in [0, 1], got {self.restitution}')
        if not (math.isfinite(self.friction) and 0.0 <= self.friction <= 10.0):
            raise ConfigurationError(f'friction must be in [0, 10], got {self.friction}')
        if not (math.isfinite(self.restitution_velocity_threshold)
                and self.restitution_velocity_threshold >= 0):
            raise ConfigurationError('restitution_velocity_threshold must be >= 0 m/s, got '
                                     f'{self.restitution_velocity_threshold}')
        if not (math.isfinite(self.contact_processing_threshold)
                and self.contact_processing_threshold >= 0):
            raise ConfigurationError('contact_processing_threshold must be >= 0 m, got '
                                     f'{self.contact_processing_threshold}')
        if int(self.solver_iterations) < 1:
            raise ConfigurationError(
                f'solver_iterations must be >= 1, got {self.solver_iterations}')
        if int(self.impact_window_steps) < 1:
            raise ConfigurationError(
                f'impact_window_steps must be >= 1, got {self.impact_window_steps}')


@dataclasses.dataclass
class ImpactEvent:
    """Ground truth of one impact (for evaluation; the controller never sees it).

    An impact starts in a physics step where a robot link (the tip or any other) touches the
    wall after at least one physics step in which it did not. Its window is that step plus the
    following ones, while some contact lasts, up to ``impact_window_steps`` steps in total
    (default 1: Bullet resolves a rigid impact in the first contact step). Pre-impact values are
    those of the state before the window, post-impact values those after it. The tip fields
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
        measured_impulsive_torque_Nm: J_cᵀ Π / δt with J_c pybullet's world-aligned translation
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
            pybullet's world-aligned translation Jacobian of the contact point on link l and
            Π_l the wall's impulse on it [N m s per joint].
        whole_arm_impulsive_torque_Nm: generalized_impulse_Ns / δt, the impulsive torque every
            joint felt from the wall, whichever links touched [Nm].
        normal_lever: J_M† n = Jᵀ (J M⁻¹ Jᵀ)⁻¹ n of the tip's contact point at q, with
            pybullet's M and J (the simulator's own impact geometry; with its restitution c,
            (19) gives |δτ_i| = (1 + c)/δt · v_n · |lever_i|) [kg m].
        restitution: the effective restitution the simulator applied to this contact (0 below
            restitution_velocity_threshold, else the configured one).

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
            out[field.name] = _json_safe(getattr(self, field.name))
        out['restitution_ratio'] = _json_safe(self.restitution_ratio)
        return out


def _json_safe(value):
    if isinstance(value, np.ndarray):
        return [_json_safe(float(v)) for v in value.reshape(-1)]
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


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


@dataclasses.dataclass
class _Pending:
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


def _cross(a, b) -> np.ndarray:
    """3-D cross product (np.cross costs ~20 µs per call; this ~2 µs)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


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


def tip_urdf_text(urdf_text: str, contact_frame: str, contact_offset: Sequence[float],
                  tip: str, tip_radius: float, tip_mass: float,
                  palm_size: Sequence[float]) -> Tuple[str, float]:
    """URDF text with the tip link and its fixed joint appended.

    The tip link's frame is the centre of the tip shape, axes of ``contact_frame``; the contact
    point is at ``(0, 0, front)`` in it. Returns the text and ``front`` [m].

    Raises:
        ConfigurationError: the contact frame is neither a link nor a joint of the URDF.

    """
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise ConfigurationError(f'prepared URDF is not valid XML: {exc}') from exc
    links = {el.get('name') for el in root.findall('link')}
    joints = {el.get('name'): el for el in root.findall('joint')}
    if TIP_LINK in links:
        raise ConfigurationError(f'the URDF already has a link named {TIP_LINK!r}')
    if contact_frame in links:
        parent = contact_frame
    elif contact_frame in joints and joints[contact_frame].find('child') is not None:
        # A URDF joint frame coincides with its child link's frame.
        parent = joints[contact_frame].find('child').get('link')
    else:
        raise ConfigurationError(
            f'contact frame {contact_frame!r} is neither a link nor a joint of the URDF; links: '
            f'{", ".join(sorted(n for n in links if n))}')
    ox, oy, oz = (float(v) for v in contact_offset)
    if tip == 'sphere':
        front = float(tip_radius)
        geometry = f'<sphere radius="{tip_radius!r}"/>'
        i = 0.4 * tip_mass * tip_radius ** 2
        ixx = iyy = izz = i
    else:
        sx, sy, sz = (float(v) for v in palm_size)
        front = sz / 2.0
        geometry = f'<box size="{sx!r} {sy!r} {sz!r}"/>'
        ixx = tip_mass * (sy ** 2 + sz ** 2) / 12.0
        iyy = tip_mass * (sx ** 2 + sz ** 2) / 12.0
        izz = tip_mass * (sx ** 2 + sy ** 2) / 12.0
    extra = f"""
  <link name="{TIP_LINK}">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{tip_mass!r}"/>
      <inertia ixx="{ixx!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" izz="{izz!r}"/>
    </inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry>{geometry}</geometry></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry>{geometry}</geometry></collision>
  </link>
  <joint name="{TIP_JOINT}" type="fixed">
    <parent link="{parent}"/>
    <child link="{TIP_LINK}"/>
    <origin xyz="{ox!r} {oy!r} {oz - front!r}" rpy="0 0 0"/>
  </joint>
"""
    end = urdf_text.rfind('</robot>')
    if end < 0:
        raise ConfigurationError('prepared URDF has no closing </robot> tag')
    return urdf_text[:end] + extra + urdf_text[end:], front


class SimWorld:
    """A torque-controlled arm with a contact tip in front of a static wall (pybullet).

    Joint order everywhere is :attr:`joint_names` (the URDF's actuated joints in tree order).
    :attr:`time` keeps running across :meth:`reset` (it is the ``/clock`` of the bridge).
    """

    def __init__(self, config: Optional[WorldConfig] = None) -> None:
        import pybullet  # imported here so that importing the module stays cheap

        self._p = pybullet
        self.config = config = dataclasses.replace(config or WorldConfig())
        config.validate()
        self.spec: RobotSpec = resolve_robot(config.robot, config.contact_frame,
                                             config.contact_offset)
        self.n_vec = np.asarray(config.wall_normal, dtype=float)
        self.n_vec = self.n_vec / np.linalg.norm(self.n_vec)
        self.dt = 1.0 / float(config.physics_rate_hz)
        p = pybullet
        self._cid = p.connect(p.GUI if config.gui else p.DIRECT)
        if self._cid < 0:
            raise ConfigurationError('pybullet could not connect (GUI needs a display)')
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
                'the tool z axis at q0: they touch a wall in front of the tool before the tip '
                '(increase contact_offset z or set wall_collision=tip)')
        self.reset()

    # ------------------------------------------------------------------ construction
    def _build(self) -> None:
        p, cid, cfg = self._p, self._cid, self.config
        text, self._front = tip_urdf_text(
            prepared_urdf_text(self.spec), self.spec.contact_frame, self.spec.contact_offset,
            cfg.tip, cfg.tip_radius, cfg.tip_mass, cfg.palm_size)
        tmpdir = tempfile.mkdtemp(prefix='sim_bridge_')
        path = os.path.join(tmpdir, f'{self.spec.name}_with_tip.urdf')
        try:
            with open(path, 'w') as stream:
                stream.write(text)
            self.robot = p.loadURDF(path, useFixedBase=True,
                                    flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        except p.error as exc:
            raise ConfigurationError(f'pybullet cannot load {self.spec.urdf_path}: {exc}') from exc
        finally:
            try:
                os.remove(path)
                os.rmdir(tmpdir)
            except OSError:
                pass
        self._joint_idx: List[int] = []
        names, lower, upper, effort, velocity = [], [], [], [], []
        self._tip_link = -1
        self._link_names: Dict[int, str] = {-1: 'base'}
        for j in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getJointInfo(self.robot, j, physicsClientId=cid)
            self._link_names[j] = info[12].decode()
            if info[12].decode() == TIP_LINK:
                self._tip_link = j
            jtype = info[2]
            if jtype == p.JOINT_FIXED:
                continue
            if jtype not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
                raise ConfigurationError(f'joint {info[1].decode()!r}: only revolute and '
                                         'prismatic joints are supported')
            self._joint_idx.append(j)
            names.append(info[1].decode())
            lower.append(info[8])
            upper.append(info[9])
            effort.append(info[10])
            velocity.append(info[11])
        if self._tip_link < 0:
            raise ConfigurationError('tip link missing after loading the URDF')
        self.joint_names: List[str] = names
        self.dof = len(names)
        lower_a, upper_a = np.array(lower, float), np.array(upper, float)
        bad = lower_a > upper_a  # pybullet reports (0, -1) for joints without limits
        self.q_min = np.where(bad, -np.inf, lower_a)
        self.q_max = np.where(bad, np.inf, upper_a)
        self.dq_max = np.where(np.array(velocity) > 0, np.array(velocity, float), np.inf)
        urdf_effort = np.array(effort, float)
        if cfg.effort_limits is not None:
            lim = np.asarray(cfg.effort_limits, dtype=float).reshape(-1)
            if lim.shape != (self.dof,) or not np.all(lim > 0):
                raise ConfigurationError(f'effort_limits needs {self.dof} positive values '
                                         f'({", ".join(names)}), got {list(lim)}')
            # Only tighter than the robot's: the URDF effort caps an override (where the URDF
            # has one; a joint without an effort attribute accepts any positive value).
            looser = (urdf_effort > 0) & (lim > urdf_effort)
            if looser.any():
                i = int(np.argmax(looser))
                raise ConfigurationError(
                    f'effort_limits[{i}] ({names[i]}) = {lim[i]:g} Nm is above the URDF limit '
                    f'{urdf_effort[i]:g} Nm: an override may only tighten the robot\'s limits; '
                    f'URDF effort: [{", ".join(f"{v:g}" for v in urdf_effort)}]')
        else:
            lim = np.where(urdf_effort > 0, urdf_effort, np.inf)  # no effort attribute: none
        self.effort_limits = lim
        q0 = self.spec.q0 if cfg.q0 is None else cfg.q0
        self.q0 = np.zeros(self.dof) if q0 is None else self._vector(q0, 'q0')
        # Physics engine (NOTES §3).
        p.setPhysicsEngineParameter(
            fixedTimeStep=self.dt, numSubSteps=0, numSolverIterations=int(cfg.solver_iterations),
            restitutionVelocityThreshold=float(cfg.restitution_velocity_threshold),
            contactERP=0.0, contactSlop=0.0, deterministicOverlappingPairs=1,
            physicsClientId=cid)
        p.setGravity(0.0, 0.0, -9.81 if cfg.gravity else 0.0, physicsClientId=cid)
        # Wall: static box whose face (local +x side) has the outward normal n.
        half = [0.05, cfg.wall_size / 2.0, cfg.wall_size / 2.0]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.6, 0.6, 0.7, 0.6],
                                     physicsClientId=cid)
        self._wall_half_thickness = half[0]
        self._wall_quat = _rotation_x_to(self.n_vec)
        self.wall = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                      baseVisualShapeIndex=visual, basePosition=[5.0, 0.0, 0.0],
                                      baseOrientation=self._wall_quat, physicsClientId=cid)
        p.changeDynamics(self.wall, -1, restitution=WALL_RESTITUTION,
                         lateralFriction=WALL_FRICTION, rollingFriction=0.0,
                         spinningFriction=0.0, linearDamping=0.0, angularDamping=0.0,
                         contactProcessingThreshold=float(cfg.contact_processing_threshold),
                         physicsClientId=cid)
        self._apply_contact_coefficients()
        if cfg.link_mass_scale != 1.0:
            self._scale_inertia(float(cfg.link_mass_scale))
        if cfg.wall_collision == 'tip':
            for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
                if link != self._tip_link:
                    p.setCollisionFilterPair(self.robot, self.wall, link, -1, 0,
                                             physicsClientId=cid)
        # Velocity motors off, so torque control acts alone.
        p.setJointMotorControlArray(self.robot, self._joint_idx, p.VELOCITY_CONTROL,
                                    forces=[0.0] * self.dof, physicsClientId=cid)

    def _scale_inertia(self, scale: float) -> None:
        """Multiply every link's mass and principal inertias (the simulator's model error)."""
        p, cid = self._p, self._cid
        for link in range(p.getNumJoints(self.robot, physicsClientId=cid)):
            info = p.getDynamicsInfo(self.robot, link, physicsClientId=cid)
            mass, inertia = info[0], info[2]
            if mass > 0:
                p.changeDynamics(self.robot, link, mass=mass * scale,
                                 localInertiaDiagonal=[v * scale for v in inertia],
                                 physicsClientId=cid)

    def _apply_contact_coefficients(self) -> None:
        """Give every robot link the configured values (the wall's are 1.0) and no damping."""
        p, cid, cfg = self._p, self._cid, self.config
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
            p.changeDynamics(
                self.robot, link, restitution=float(cfg.restitution) / WALL_RESTITUTION,
                lateralFriction=float(cfg.friction) / WALL_FRICTION, rollingFriction=0.0,
                spinningFriction=0.0, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                contactProcessingThreshold=float(cfg.contact_processing_threshold),
                physicsClientId=cid)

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
        self._apply_contact_coefficients()
        self._p.setPhysicsEngineParameter(
            restitutionVelocityThreshold=float(cfg.restitution_velocity_threshold),
            physicsClientId=self._cid)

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
        self._p.resetBasePositionAndOrientation(self.wall, centre.tolist(), self._wall_quat,
                                                physicsClientId=self._cid)
        self.wall_distance = wall_distance
        self.impacts.clear()
        self._reset_contact_tracking()
        return wall_distance

    def _protruding_links(self, margin: float = 1e-4) -> List[str]:
        """Robot links (other than the tip) that cross the plane through the contact point
        normal to the wall at q0 (checked with the wall placed at distance 0)."""
        self.reset(wall_distance=0.0)
        p, cid = self._p, self._cid
        names = []
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
            if link == self._tip_link:
                continue
            pts = p.getClosestPoints(self.robot, self.wall, 0.01, link, -1, physicsClientId=cid)
            if any(pt[8] < -margin for pt in pts):
                names.append(self._link_names[link])
        return names

    def other_links_clearance(self, max_distance: float = 0.1) -> float:
        """Smallest distance of a robot link other than the tip to the wall [m].

        Negative when a link penetrates the wall; ``max_distance`` when none is closer.
        """
        p, cid = self._p, self._cid
        best = float(max_distance)
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
            if link == self._tip_link:
                continue
            for pt in p.getClosestPoints(self.robot, self.wall, max_distance, link, -1,
                                         physicsClientId=cid):
                best = min(best, float(pt[8]))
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
        self._in_contact = self._tip_contacts_now()
        self._links_in_contact = self._links_touching()
        self._pending: Optional[_Pending] = None
        self._last_force = np.zeros(3)
        self._last_torque = np.zeros(3)
        self._avg_force = np.zeros(3)
        self._avg_torque = np.zeros(3)
        self._tau_last = np.zeros(self.dof)

    def _links_touching(self) -> frozenset:
        pts = self._p.getContactPoints(self.robot, self.wall, physicsClientId=self._cid)
        return frozenset(pt[3] for pt in pts if pt[9] > CONTACT_FORCE_EPS)

    def _tip_contacts_now(self) -> bool:
        pts = self._p.getContactPoints(self.robot, self.wall, self._tip_link, -1,
                                       physicsClientId=self._cid)
        return any(pt[9] > CONTACT_FORCE_EPS for pt in pts)

    def set_state(self, q: Sequence[float], dq: Optional[Sequence[float]] = None) -> None:
        """Teleport the arm (``resetJointState``); contact tracking restarts from here."""
        q = self._vector(q, 'q')
        dq = np.zeros(self.dof) if dq is None else self._vector(dq, 'dq')
        for j, qi, dqi in zip(self._joint_idx, q, dq):
            self._p.resetJointState(self.robot, j, float(qi), float(dqi),
                                    physicsClientId=self._cid)
        self._store(q.copy(), dq.copy())
        if hasattr(self, '_pending'):
            self._pending = None
            self._in_contact = False
            self._links_in_contact = frozenset()

    def _read_state(self) -> Tuple[np.ndarray, np.ndarray]:
        states = self._p.getJointStates(self.robot, self._joint_idx, physicsClientId=self._cid)
        return self._convert(states)

    @staticmethod
    def _convert(states) -> Tuple[np.ndarray, np.ndarray]:
        arr = np.array([s[:2] for s in states], dtype=float)
        return arr[:, 0].copy(), arr[:, 1].copy()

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
        """(q, q̇) of the actuated joints [rad, rad/s] (copies)."""
        return self._q.copy(), self._dq.copy()

    # ------------------------------------------------------------------ kinematics
    def contact_point(self) -> np.ndarray:
        """Contact point (front point of the tip) in the world, current state [m]."""
        pos, orn = self._p.getLinkState(self.robot, self._tip_link, computeForwardKinematics=1,
                                        physicsClientId=self._cid)[4:6]
        R = np.array(self._p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return np.array(pos) + self._front * R[:, 2]

    def contact_point_velocity(self) -> np.ndarray:
        """Linear velocity of the contact point in the world, current state [m/s]."""
        st = self._p.getLinkState(self.robot, self._tip_link, computeLinkVelocity=1,
                                  computeForwardKinematics=1, physicsClientId=self._cid)
        R = np.array(self._p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        return np.array(st[6]) + _cross(st[7], self._front * R[:, 2])

    def normal_velocity(self) -> float:
        """Approach velocity v_n = -nᵀṗ of the contact point [m/s]."""
        return float(-self.n_vec @ self.contact_point_velocity())

    def contact_jacobian(self, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """World-aligned translation Jacobian of the contact point (3×dof), pybullet's."""
        return self._jacobian_at(np.array([0.0, 0.0, self._front]), q)

    def _jacobian_at(self, local: np.ndarray, q: Optional[Sequence[float]] = None) -> np.ndarray:
        q = self._q if q is None else self._vector(q, 'q')
        zeros = [0.0] * self.dof
        lin, _ = self._p.calculateJacobian(self.robot, self._tip_link, local.tolist(),
                                           q.tolist(), zeros, zeros, physicsClientId=self._cid)
        return np.array(lin, dtype=float)

    # ------------------------------------------------------------------ dynamics (pybullet)
    def mass_matrix(self, q: Optional[Sequence[float]] = None) -> np.ndarray:
        """Joint-space inertia M(q) from pybullet (tip included) [kg m²]."""
        q = self._q if q is None else self._vector(q, 'q')
        return np.array(self._p.calculateMassMatrix(self.robot, q.tolist(),
                                                    physicsClientId=self._cid))

    def inverse_dynamics(self, q: Sequence[float], dq: Sequence[float],
                         ddq: Sequence[float]) -> np.ndarray:
        """τ = M q̈ + h(q, q̇) from pybullet's RNEA (gravity as configured) [Nm]."""
        q, dq, ddq = self._vector(q, 'q'), self._vector(dq, 'dq'), self._vector(ddq, 'ddq')
        return np.array(self._p.calculateInverseDynamics(
            self.robot, q.tolist(), dq.tolist(), ddq.tolist(), physicsClientId=self._cid))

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
        ``tau(q, dq)`` evaluated before every physics step. The contact wrench is averaged
        over the steps of this call (:meth:`contact_wrench`). Velocity and position-limit
        statistics are sampled at the end of each call and at impacts.

        Raises:
            InputError: τ has the wrong length or is not finite.

        """
        n_steps = int(n_physics_steps)
        if n_steps < 1:
            raise InputError(f'n_physics_steps must be >= 1, got {n_physics_steps}')
        p, cid, robot, wall = self._p, self._cid, self.robot, self.wall
        joint_idx, torque_mode = self._joint_idx, p.TORQUE_CONTROL
        set_motors, step_sim = p.setJointMotorControlArray, p.stepSimulation
        get_states, get_contacts = p.getJointStates, p.getContactPoints
        stats = self.stats
        clipped_any = np.zeros(self.dof, dtype=bool)
        clipped_steps = contact_steps = other_steps = 0
        new_impacts: List[ImpactEvent] = []
        f_sum = np.zeros(3)
        m_sum = np.zeros(3)
        gen_sum = np.zeros(self.dof)
        applied = forces = mask = None
        if not callable(tau):
            applied, mask = self.clip_torque(self._vector(tau, 'tau'))
            forces = applied.tolist()
        window = int(self.config.impact_window_steps)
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
            set_motors(robot, joint_idx, torque_mode, forces=forces, physicsClientId=cid)
            t_start = self._steps_total * self.dt
            step_sim(physicsClientId=cid)
            self._steps_total += 1
            self._raw = get_states(robot, joint_idx, physicsClientId=cid)
            self._qdq = None
            pts = get_contacts(robot, wall, physicsClientId=cid)
            if not pts and self._pending is None and not self._links_in_contact:
                self._last_force = self._last_torque = _ZERO3
                continue
            # Slow path: contacts now, or a contact just ended, or an impact window is open.
            force, torque, point, other, links, gen = self._contact_forces(pts)
            in_contact = point is not None
            contact_steps += in_contact
            other_steps += other
            f_sum += force
            m_sum += torque
            gen_sum += gen * self.dt
            self._last_force, self._last_torque = force, torque
            started = links - self._links_in_contact
            if self._pending is None and started:
                q_pre, dq_pre = qdq_pre if qdq_pre is not None else self._convert(raw_pre)
                self._pending = _Pending(
                    t_s=t_start, q=q_pre.copy(), dq_pre=dq_pre.copy(),
                    v_pre=self.contact_jacobian(q_pre) @ dq_pre, impulse=np.zeros(3),
                    drift=np.zeros(self.dof), contact_point=point,
                    links=tuple(sorted(self._link_names[i] for i in started)),
                    tip=self._tip_link in started, generalized=np.zeros(self.dof))
            pend = self._pending
            if pend is not None:
                if links:
                    q_pre, dq_pre = qdq_pre if qdq_pre is not None else self._convert(raw_pre)
                    pend.impulse += force * self.dt
                    pend.generalized += gen * self.dt
                    pend.drift += self._free_acceleration(q_pre, dq_pre, applied) * self.dt
                    pend.steps += 1
                    pend.other = pend.other or other
                    if pend.contact_point is None:
                        pend.contact_point = point
                if not links:  # the window closed at the end of the previous step
                    post = qdq_pre if qdq_pre is not None else self._convert(raw_pre)
                    new_impacts.append(self._finish_impact(pend, *post))
                    self._pending = None
                elif pend.steps >= window:
                    new_impacts.append(self._finish_impact(pend, self._q, self._dq))
                    self._pending = None
            self._in_contact = in_contact
            self._links_in_contact = links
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

    def _contact_forces(self, pts) -> Tuple[np.ndarray, np.ndarray, Optional[np.ndarray], bool,
                                            frozenset, np.ndarray]:
        """The wall's action on the robot in the last physics step.

        Returns the force on the tip, its torque about the contact point, the force-weighted tip
        contact position (None without tip contact), whether other links touch, the set of
        links touching (pybullet link indices, tip included) and the generalised force
        Σ_l J_lᵀ f_l over every robot contact point [N m per joint].
        """
        force = np.zeros(3)
        torque = np.zeros(3)
        gen = np.zeros(self.dof)
        if not pts:
            return force, torque, None, False, frozenset(), gen
        other = False
        tip_pts = []
        links = set()
        per_link: Dict[int, List[Tuple[np.ndarray, np.ndarray]]] = {}
        for pt in pts:
            if pt[9] <= CONTACT_FORCE_EPS:
                continue
            link = pt[3]
            # contactNormalOnB points from the wall (B) towards the robot (A); the friction
            # directions are the ones Bullet applies to A with the reported magnitudes.
            f = (pt[9] * np.asarray(pt[7]) + pt[10] * np.asarray(pt[11])
                 + pt[12] * np.asarray(pt[13]))
            links.add(link)
            per_link.setdefault(link, []).append((np.asarray(pt[5]), f))
            if link != self._tip_link:
                other = True
                continue
            tip_pts.append((np.asarray(pt[6]), f, pt[9]))
        for link, forces in per_link.items():
            gen += self._generalized_force(link, forces)
        if not tip_pts:
            return force, torque, None, other, frozenset(links), gen
        p_c = self.contact_point()
        weight = 0.0
        point = np.zeros(3)
        for pos, f, fn in tip_pts:
            force += f
            torque += _cross(pos - p_c, f)
            point += fn * pos
            weight += fn
        return force, torque, point / weight, other, frozenset(links), gen

    def _generalized_force(self, link: int, forces) -> np.ndarray:
        """Σ Jᵀ f for world forces f at world points p on one link: with the Jacobians of the
        link's centre of mass, Jᵀ f = J_vᵀ f + J_ωᵀ ((p − c) × f) [N m per joint]."""
        if link < 0:
            return np.zeros(self.dof)       # the fixed base transmits nothing to the joints
        p, cid = self._p, self._cid
        com = np.asarray(p.getLinkState(self.robot, link, physicsClientId=cid)[0])
        zeros = [0.0] * self.dof
        lin, ang = p.calculateJacobian(self.robot, link, [0.0, 0.0, 0.0], self._q.tolist(),
                                       zeros, zeros, physicsClientId=cid)
        f_sum = np.zeros(3)
        m_sum = np.zeros(3)
        for pos, f in forces:
            f_sum += f
            m_sum += _cross(pos - com, f)
        return np.asarray(lin).T @ f_sum + np.asarray(ang).T @ m_sum

    def _free_acceleration(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """M⁻¹(τ - h(q, q̇)): the acceleration without contact [rad/s²]."""
        h = self.inverse_dynamics(q, dq, np.zeros(self.dof))
        return np.linalg.solve(self.mass_matrix(q), tau - h)

    def _finish_impact(self, pend: _Pending, q_post: np.ndarray,
                       dq_post: np.ndarray) -> ImpactEvent:
        v_post = self.contact_jacobian(q_post) @ dq_post
        jump = dq_post - pend.dq_pre - pend.drift
        delta_t = float(self.config.impact_duration)
        J = self.contact_jacobian(pend.q)
        n = self.n_vec
        v_pre = pend.v_pre
        impulse_n = float(n @ pend.impulse)
        M = self.mass_matrix(pend.q)
        lever = J.T @ np.linalg.solve(J @ np.linalg.solve(M, J.T), n)
        v_n = float(-n @ v_pre)
        cfg = self.config
        restitution = cfg.restitution if v_n >= cfg.restitution_velocity_threshold else 0.0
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

    # ------------------------------------------------------------------ outputs
    def contact_wrench(self, last_physics_step: bool = False) -> Tuple[np.ndarray, np.ndarray]:
        """(force, torque) of the wall on the tip, world axes, torque about the contact point.

        Averaged over the physics steps of the last :meth:`step` call, or the last physics
        step's value with ``last_physics_step`` [N, Nm].
        """
        if last_physics_step:
            return self._last_force.copy(), self._last_torque.copy()
        return self._avg_force.copy(), self._avg_torque.copy()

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
        return {key: _json_safe(value) for key, value in self.stats.items()}

    def close(self) -> None:
        """Disconnect from pybullet (idempotent)."""
        if not self._closed:
            self._closed = True
            try:
                self._p.disconnect(physicsClientId=self._cid)
            except self._p.error:
                pass

    def __enter__(self) -> 'SimWorld':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass
