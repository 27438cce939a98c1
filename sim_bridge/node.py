"""ROS 2 node ``sim_bridge``: the pybullet world of :mod:`sim_bridge.world` behind
ros2_control-like topics, stepped in lockstep with a controller (or paced on the wall clock).

Run: ``python -m sim_bridge.node --ros-args -p robot:=ur5 -p control_rate_hz:=200.0``.
Topics, parameters, the lockstep protocol and the impact-event JSON layout are documented in
``docs/sim_bridge.md``.

The bridge publishes ``/clock`` and never uses sim time itself: every wait is on the wall clock.
"""

from __future__ import annotations

import collections
import json
import math
import os
import signal
import sys
import time
from typing import Callable, Deque, Dict, List, Optional, Sequence

import numpy as np
import rclpy
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import WrenchStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                SetParametersResult)
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import SetBool, Trigger

from impact_qp.core.errors import ConfigurationError, ImpactQPError
from impact_qp.nodes.fastwait import SubscriptionWaiter
from impact_qp.nodes.graph import outputs_ready
from impact_qp.nodes.params import declare_array, init_rclpy, warn_unknown
from sim_bridge.world import (TIP_SHAPES, WALL_COLLISION_MODES, SimWorld, StepResult,
                              WorldConfig)

NODE_NAME = 'sim_bridge'
EFFORT_TOPIC = '/effort_controller/commands'
# Stamped effort commands (sensor_msgs/JointState: name, effort, header.stamp = the stamp of the
# /joint_states message answered), the convention of topic_based_ros2_control and Isaac Sim.
JOINT_COMMAND_TOPIC = '/effort_controller/joint_commands'
ACCELERATION_TOPIC = '/acceleration_controller/commands'
WRENCH_TOPIC = '/force_torque_sensor_broadcaster/wrench'
IMPACTS_TOPIC = '/sim_bridge/impacts'
STATUS_TOPIC = '/sim_bridge/status'
TIMINGS = ('lockstep', 'realtime')
COMMAND_INTERFACES = ('effort', 'acceleration')
SAFE_MODES = ('gravity_damping', 'zero')
REPUBLISH_PERIOD_S = 0.05
MAX_REPORTED_IMPACTS = 10000   # impacts kept for the exit report (all are published)
PUBLISHER_DEPTH = 1000   # samples kept for reliable redelivery per topic
SETTLE_S = 0.03
# While waiting for commands on the fast path, services and parameters are served this often.
SERVICE_POLL_PERIOD_S = 0.02
REJECT_LOG_PERIOD_S = 1.0
# A second source of stamped commands is taken only once the current one has been silent this
# long (at least), so that a stalled controller is not replaced by a rogue publisher.
SOURCE_SILENCE_MIN_S = 2.0
STAMP_HISTORY = 4096   # published state stamps remembered to tell stale from unknown answers
# Why a command was ignored (not applied, not a rejection of its content).
IGNORE_REASONS = ('stale', 'duplicate', 'unknown_stamp', 'unknown_source', 'bare_superseded')

T = Parameter.Type


def _descriptor(description: str, read_only: bool = False, float_range=None,
                int_range=None, constraints: str = '') -> ParameterDescriptor:
    desc = ParameterDescriptor(description=description, read_only=read_only,
                               additional_constraints=constraints)
    if float_range is not None:
        desc.floating_point_range = [FloatingPointRange(
            from_value=float(float_range[0]), to_value=float(float_range[1]), step=0.0)]
    if int_range is not None:
        desc.integer_range = [IntegerRange(from_value=int(int_range[0]),
                                           to_value=int(int_range[1]), step=0)]
    return desc


# name: (type, default, description, read_only, float_range, int_range, constraints)
# Read-only parameters are fixed at start-up (command line / YAML); the others may change at
# run time: contact coefficients at once, seed and wall distances at the next ~/reset,
# timeouts and modes at the next control step.
_PARAMS = {
    'robot': (T.STRING, 'ur5', 'example-robot-data name (ur5, ur3, ur10, panda) or URDF path',
              True, None, None, ''),
    'contact_frame': (T.STRING, '', 'frame carrying the contact point; empty = robot default',
                      True, None, None, ''),
    'contact_offset': (T.DOUBLE_ARRAY, [], 'contact point in contact_frame [m]; empty = '
                       'robot default', True, None, None, '3 values or empty'),
    'q0': (T.DOUBLE_ARRAY, [], 'start configuration [rad], model joint order; empty = robot '
           'default', True, None, None, 'one value per joint or empty'),
    'tip': (T.STRING, 'sphere', 'tip shape: sphere | palm', True, None, None,
            ' | '.join(TIP_SHAPES)),
    'tip_radius': (T.DOUBLE, 0.01, 'tip sphere radius [m]', True, (1e-4, 0.2), None, ''),
    'tip_mass': (T.DOUBLE, 1e-3, 'tip mass [kg]', True, (1e-6, 10.0), None, ''),
    'wall_normal': (T.DOUBLE_ARRAY, [-1.0, 0.0, 0.0], 'outward wall normal towards the robot '
                    '(world = robot base frame)', True, None, None, '3 values, nonzero'),
    'wall_distance': (T.DOUBLE, -1.0, 'distance [m] from the tip start contact point to the '
                      'wall along -n; < 0 = random from seed (applied at ~/reset)', False,
                      (-1.0, 10.0), None, ''),
    'wall_distance_min': (T.DOUBLE, 0.08, 'lower end of the random wall distance [m]', False,
                          (0.0, 10.0), None, '<= wall_distance_max'),
    'wall_distance_max': (T.DOUBLE, 0.25, 'upper end of the random wall distance [m]', False,
                          (0.0, 10.0), None, '>= wall_distance_min'),
    'wall_collision': (T.STRING, 'all', 'robot links colliding with the wall: all | tip', True,
                       None, None, ' | '.join(WALL_COLLISION_MODES)),
    'seed': (T.INTEGER, 0, 'seed of the random wall distance (applied at ~/reset)', False, None,
             (0, 2 ** 31 - 1), ''),
    'restitution': (T.DOUBLE, 0.8, 'effective restitution coefficient of tip-wall contact',
                    False, (0.0, 1.0), None, ''),
    'friction': (T.DOUBLE, 0.7, 'effective Coulomb friction coefficient', False, (0.0, 10.0),
                 None, ''),
    'restitution_velocity_threshold': (
        T.DOUBLE, 0.08, 'no restitution below this approach speed [m/s]; must exceed ~5.5 '
        'f* dt / m_eff for a steady push', False, (0.0, 10.0), None, ''),
    'contact_processing_threshold': (T.DOUBLE, 1e-6, 'Bullet contact processing threshold [m]',
                                     True, (0.0, 0.1), None, ''),
    'solver_iterations': (T.INTEGER, 50, 'Bullet solver iterations per physics step', True,
                          None, (1, 10000), ''),
    'physics_rate_hz': (T.DOUBLE, 1000.0, 'physics steps per second', True, (10.0, 100000.0),
                        None, 'integer multiple of control_rate_hz'),
    'gravity': (T.BOOL, True, 'gravity on (-9.81 m/s^2 along world z)', True, None, None, ''),
    'gui': (T.BOOL, False, 'open the pybullet GUI (needs a display)', True, None, None, ''),
    'effort_limits': (T.DOUBLE_ARRAY, [], 'torque limits [Nm] in model joint order, each at '
                      "most the URDF effort (any positive value where the URDF has none); "
                      'empty = URDF effort', True, None, None,
                      'one positive value per joint, at most the URDF effort, or empty'),
    'max_command_ratio': (T.DOUBLE, 10.0, 'commands with |tau| > ratio x limit are rejected',
                          False, (1.0, 1e6), None, ''),
    'impact_duration': (T.DOUBLE, 0.005, 'impact duration delta_t [s] for average_force_N',
                        True, (1e-6, 1.0), None, ''),
    'impact_window_steps': (T.INTEGER, 1, 'physics steps summed into one impact impulse', True,
                            None, (1, 1000), ''),
    'link_mass_scale': (T.DOUBLE, 1.0, 'every link mass and inertia x this in the simulator '
                        'only (a model error of the controller; 1.1 = model 10 % light)', True,
                        (0.1, 10.0), None, ''),
    'joints': (T.STRING_ARRAY, [], 'command/state joint order; empty = model order', True,
               None, None, 'a permutation of the model joint names'),
    'control_rate_hz': (T.DOUBLE, 200.0, 'control steps per second', True, (1.0, 100000.0),
                        None, 'physics_rate_hz / control_rate_hz must be an integer'),
    'timing': (T.STRING, 'lockstep', 'lockstep (wait for each command) | realtime', True, None,
               None, ' | '.join(TIMINGS)),
    'command_interface': (T.STRING, 'effort', 'effort (torques) | acceleration (joint '
                          'accelerations, converted by inverse dynamics)', True, None, None,
                          ' | '.join(COMMAND_INTERFACES)),
    'command_timeout_s': (T.DOUBLE, 1.0, 'wall time to wait for a command per control step',
                          False, (1e-4, 3600.0), None, ''),
    'max_missed_commands': (T.INTEGER, 5, 'consecutive misses before the safe torque', False,
                            None, (1, 1000000), ''),
    'safe_mode': (T.STRING, 'gravity_damping', 'safe torque: gravity_damping | zero', False,
                  None, None, ' | '.join(SAFE_MODES)),
    'safe_damping_time_s': (T.DOUBLE, 0.2, 'velocity decay time of the safe damping '
                            'tau = g - M dq / T [s]', False, (1e-3, 100.0), None, ''),
    'startup_timeout_s': (T.DOUBLE, 30.0, 'wall time to wait for the first command; 0 = '
                          'forever; then the sim starts in safe mode', False, (0.0, 1e6), None,
                          ''),
    'duration_s': (T.DOUBLE, 0.0, 'stop after this sim time and exit 0; 0 = run until '
                   'shutdown', False, (0.0, 1e9), None, ''),
    'report_path': (T.STRING, '', 'write a JSON report here at exit; empty = none', False,
                    None, None, ''),
    'wrench_frame': (T.STRING, 'world', 'frame_id of the wrench (values are in world = base '
                     'axes)', False, None, None, 'non-empty'),
    'min_subscribers': (T.INTEGER, 0, 'before the first step, wait (republishing) until every '
                        'published topic has this many matched subscriptions, e.g. 1 so a '
                        'recorder started first misses nothing', True, None, (0, 100), ''),
    'wait_for_subscriber': (T.STRING, '', 'with min_subscribers: also wait until this node '
                            '(e.g. impact_qp_recorder) subscribes to every published topic and '
                            'every subscription in view is matched; empty = no such wait', True,
                            None, None, ''),
    'status_period_s': (T.DOUBLE, 0.1, 'wall-time period of /sim_bridge/status [s]', False,
                        (0.001, 3600.0), None, ''),
}

_DOUBLE_TYPES = {T.DOUBLE: T.INTEGER, T.DOUBLE_ARRAY: T.INTEGER_ARRAY}
_KIND = {T.STRING: 'string', T.DOUBLE: 'double', T.INTEGER: 'int', T.BOOL: 'bool',
         T.DOUBLE_ARRAY: 'double_array', T.STRING_ARRAY: 'string_array'}
_CHOICES = {'tip': TIP_SHAPES, 'wall_collision': WALL_COLLISION_MODES, 'timing': TIMINGS,
            'command_interface': COMMAND_INTERFACES, 'safe_mode': SAFE_MODES}


def bridge_param_specs():
    """The node's parameters as :class:`impact_qp.core.config.ParamSpec` rows (for the docs)."""
    from impact_qp.core.config import ParamSpec
    rows = []
    for name, (ptype, default, desc, read_only, frange, irange, _cons) in _PARAMS.items():
        low, high = frange or irange or (None, None)
        length = 3 if name in ('contact_offset', 'wall_normal') else None
        rows.append(ParamSpec(name=name, kind=_KIND[ptype], default=default, description=desc,
                              live=not read_only, low=low, high=high,
                              choices=_CHOICES.get(name), length=length))
    return tuple(rows)


def _coerce(param: Parameter, expected: Parameter.Type) -> Parameter:
    """Integers for a double parameter are accepted deliberately (``100`` for ``100.0``)."""
    if expected in _DOUBLE_TYPES and param.type_ == _DOUBLE_TYPES[expected]:
        if expected == T.DOUBLE:
            return Parameter(param.name, T.DOUBLE, float(param.value))
        return Parameter(param.name, T.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


class StopRequested(Exception):
    """SIGINT or SIGTERM arrived: leave the main loop and exit 0."""


_STOP = {'requested': False}


def _on_signal(signum, frame) -> None:
    _STOP['requested'] = True


class _RateLimitedLog:
    """At most one log line per period and key, with the number of suppressed lines."""

    def __init__(self, log: Callable[[str], None], period_s: float) -> None:
        self._log = log
        self._period = period_s
        self._last: Dict[str, float] = {}
        self._suppressed: Dict[str, int] = {}

    def __call__(self, key: str, message: str) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -math.inf) >= self._period:
            extra = self._suppressed.pop(key, 0)
            self._log(message + (f' ({extra} similar suppressed)' if extra else ''))
            self._last[key] = now
        else:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1


def _stamp(ns: int) -> TimeMsg:
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def _finite_list(values: np.ndarray) -> List[float]:
    """Plain floats with every non-finite value replaced by 0 (never publish NaN)."""
    arr = np.asarray(values, dtype=float)
    if np.isfinite(arr).all():
        return arr.tolist()
    return np.where(np.isfinite(arr), arr, 0.0).tolist()


class SimBridgeNode(Node):
    """The ``sim_bridge`` node; :meth:`run` is its (blocking) main loop."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._declare_parameters()
        if self.get_parameter('use_sim_time').value:
            self.get_logger().warning('use_sim_time=true ignored: the bridge publishes /clock '
                                      'and runs on the wall clock')
            self.set_parameters([Parameter('use_sim_time', T.BOOL, False)])
        self._p = {name: self.get_parameter_or(name).value for name in _PARAMS}
        for name in _PARAMS:
            if self._p[name] is None:  # arrays declared by type only
                self._p[name] = []
        self._check_static(self._p)
        self.world = SimWorld(self._world_config(self._p))
        for msg in self.world.warnings:
            self.get_logger().warning(msg)
        names = self.world.joint_names
        joints = list(self._p['joints']) or list(names)
        if sorted(joints) != sorted(names) or len(set(joints)) != len(joints):
            self.world.close()
            raise ConfigurationError(f'joints must be a permutation of the model joints '
                                     f'{names}, got {joints}')
        self.joints = joints
        # cmd index i -> model index perm[i]
        self._perm = np.array([names.index(j) for j in joints], dtype=int)
        self.dof = len(joints)
        ratio = self._p['physics_rate_hz'] / self._p['control_rate_hz']
        self.substeps = int(round(ratio))
        self.control_period_s = 1.0 / self._p['control_rate_hz']
        self.add_pre_set_parameters_callback(self._pre_set)
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)

        # Deep enough that a recorder acknowledging late never loses a sample.
        reliable = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                              history=HistoryPolicy.KEEP_LAST, depth=PUBLISHER_DEPTH)
        latched = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST, depth=100,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_clock = self.create_publisher(Clock, '/clock', reliable)
        self.pub_joints = self.create_publisher(JointState, '/joint_states', reliable)
        self.pub_wrench = self.create_publisher(WrenchStamped, WRENCH_TOPIC, reliable)
        self.pub_impacts = self.create_publisher(String, IMPACTS_TOPIC, latched)
        self.pub_status = self.create_publisher(String, STATUS_TOPIC, reliable)
        self.acceleration = self._p['command_interface'] == 'acceleration'
        topic = ACCELERATION_TOPIC if self.acceleration else EFFORT_TOPIC
        self.sub_cmd = self.create_subscription(Float64MultiArray, topic, self._on_command,
                                                reliable)
        # Stamped commands (effort interface): each names the state it answers.
        self.sub_joint_cmd = None
        waited = []
        if not self.acceleration:
            self.sub_joint_cmd = self.create_subscription(
                JointState, JOINT_COMMAND_TOPIC, self._on_joint_command, reliable)
            waited.append((self.sub_joint_cmd, self._on_joint_command))
        self._wrench_msg = WrenchStamped()
        self._joint_msg = JointState()
        self._joint_msg.name = list(self.joints)
        # The source id of this process's states (its sim time never goes back): a controller
        # tells a restarted simulator (a new id) from copies of old states (the same id).
        self.state_source_id = (f'{self.get_fully_qualified_name()}#{os.getpid()}-'
                                f'{os.urandom(3).hex()}')
        self._joint_msg.header.frame_id = self.state_source_id
        # Commands are waited for on a wait set of their own (impact_qp.nodes.fastwait).
        # Stamped commands are handed over before bare ones of the same wake-up.
        waited.append((self.sub_cmd, self._on_command))
        self._waiter = SubscriptionWaiter(self, *waited[0], *waited[1:], drain=True)
        self._last_service_poll = -math.inf
        self.srv_reset = self.create_service(Trigger, '~/reset', self._on_reset)
        self.srv_pause = self.create_service(SetBool, '~/pause', self._on_pause)

        self._log_reject = _RateLimitedLog(self.get_logger().warning, REJECT_LOG_PERIOD_S)
        self._log_miss = _RateLimitedLog(self.get_logger().warning, REJECT_LOG_PERIOD_S)
        # Command state (model joint order).
        self._cmd_model: Optional[np.ndarray] = None  # torque or acceleration
        self._cmd_wall = -math.inf
        # Lockstep bookkeeping: the stamp of the last published state, whether it has been
        # answered, and the stamps published recently (an answer to one of them is stale, an
        # answer to any other stamp comes from an unknown source).
        self._pub_stamp_ns: Optional[int] = None
        self._answered = False
        self._stamps: Deque[int] = collections.deque()
        self._stamp_set = set()
        self._source: Optional[str] = None          # frame_id of the stamped commands applied
        self._source_wall = -math.inf               # last message from that source
        self._newest_answer_ns = -1                  # newest stamp answered by that source
        self._applied_ns = -1                        # stamp of the last applied answer
        self._alive = 0                              # progress of a controller (see _hold_safe)
        self._realtime = self._p['timing'] == 'realtime'
        self._names_cache = ((), None)               # (names of a stamped command, mapping)
        self.counters = {
            'commands_received': 0, 'commands_accepted': 0, 'commands_rejected': 0,
            'commands_ignored': 0,
            'missed_commands': 0, 'consecutive_missed': 0, 'safe_steps': 0,
            'control_steps': 0, 'clipped_steps': 0, 'resets': 0, 'diverged': 0,
            'republished': 0, 'watchdog_steps': 0, 'watchdog_entries': 0,
            'source_changes': 0,
        }
        self.ignore_reasons: Dict[str, int] = {key: 0 for key in IGNORE_REASONS}
        self.reject_reasons: Dict[str, int] = {}
        self.published: Dict[str, int] = {}
        # Where a lockstep period's wall time goes (bench and report): waiting for the
        # controller's answer, stepping the physics, publishing.
        self.lockstep_timing = {'steps': 0, 'wait_command_s': 0.0, 'physics_s': 0.0,
                                'publish_s': 0.0}
        self._ready_seen = False
        # Per topic, before and after the first control step: the republished start state
        # may reach a subscriber that matched while the others were still being discovered,
        # so only the second count is exact against a recorder (see docs/recording.md).
        self.published_phase: Dict[str, Dict[str, int]] = {'before_first_step': {},
                                                           'after_first_step': {}}
        self._stepped = False
        self._start_time_ns: Optional[int] = None
        self.last_reject_reason = ''
        self.clipped_per_joint = np.zeros(self.dof, dtype=int)
        # The last MAX_REPORTED_IMPACTS impacts (a bridge left running for days must not grow
        # without bound); impact_total counts them all.
        self.impacts_log: Deque[dict] = collections.deque(maxlen=MAX_REPORTED_IMPACTS)
        self.impact_total = 0
        self.episode = 0
        self.paused = False
        self._state_dirty = False  # a reset happened: republish before stepping
        self.mode = 'waiting_first_command'
        self._last_status_wall = -math.inf
        self._wall_start = time.monotonic()
        self._sim_start = self.world.time
        # Before the first step the drive holds the arm with the safe torque (what it applies
        # without commands); /joint_states reports it as the effort, so a controller starting
        # bumpless from the measured effort starts from it.
        self._tau_last_model = self._hold_torque()
        self.exit_reason = ''
        self.get_logger().info(
            f'sim_bridge: {self.world.spec.name}, {self.dof} joints {self.joints}, '
            f'{self._p["timing"]} at {self._p["control_rate_hz"]:g} Hz control / '
            f'{self._p["physics_rate_hz"]:g} Hz physics, {self._p["command_interface"]} '
            f'commands on {topic}, wall at {self.world.wall_distance:.4f} m')

    # ------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        overrides = getattr(self, '_parameter_overrides', None)
        for name, (ptype, default, desc, read_only, frange, irange, cons) in _PARAMS.items():
            if isinstance(overrides, dict) and name in overrides:
                overrides[name] = _coerce(overrides[name], ptype)
            descriptor = _descriptor(desc, read_only, frange, irange, cons)
            try:
                if isinstance(default, list):
                    # Always a value of its type, [] included, so GetParameters (and
                    # `ros2 param dump`) can answer every name.
                    descriptor.type = ptype.value
                    declare_array(self, name, ptype, default, descriptor)
                else:
                    self.declare_parameter(name, default, descriptor)
            except InvalidParameterTypeException as exc:
                raise ConfigurationError(f'parameter {name}: {exc}') from exc
            except InvalidParameterValueException as exc:
                raise ConfigurationError(f'parameter {name}: {exc}') from exc
        self.unknown_parameters = warn_unknown(self)

    def _pre_set(self, params: List[Parameter]) -> List[Parameter]:
        return [_coerce(p, _PARAMS[p.name][0]) if p.name in _PARAMS else p for p in params]

    @staticmethod
    def _check_static(values: dict) -> None:
        """Checks the descriptors cannot express; raise ConfigurationError with the reason."""
        for name, allowed in (('tip', TIP_SHAPES), ('timing', TIMINGS),
                              ('command_interface', COMMAND_INTERFACES),
                              ('safe_mode', SAFE_MODES), ('wall_collision', WALL_COLLISION_MODES)):
            if values[name] not in allowed:
                raise ConfigurationError(f'{name} must be one of {allowed}, got {values[name]!r}')
        ratio = values['physics_rate_hz'] / values['control_rate_hz']
        if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
            raise ConfigurationError(
                f'physics_rate_hz / control_rate_hz must be an integer >= 1, got '
                f'{values["physics_rate_hz"]:g} / {values["control_rate_hz"]:g} = {ratio:g}')
        if values['wall_distance_min'] > values['wall_distance_max']:
            raise ConfigurationError(
                f'wall_distance_min ({values["wall_distance_min"]}) must not exceed '
                f'wall_distance_max ({values["wall_distance_max"]})')
        for name, size in (('contact_offset', 3), ('wall_normal', 3)):
            arr = list(values[name])
            if arr and len(arr) != size or not all(math.isfinite(v) for v in arr):
                raise ConfigurationError(f'{name} needs {size} finite values, got {arr}')
        if not values['wrench_frame']:
            raise ConfigurationError('wrench_frame must not be empty')

    @staticmethod
    def _world_config(values: dict) -> WorldConfig:
        wd = values['wall_distance']
        return WorldConfig(
            robot=values['robot'], contact_frame=values['contact_frame'] or None,
            contact_offset=list(values['contact_offset']) or None,
            q0=list(values['q0']) or None, tip=values['tip'], tip_radius=values['tip_radius'],
            tip_mass=values['tip_mass'], wall_normal=list(values['wall_normal']),
            wall_distance=None if wd < 0 else wd,
            wall_distance_min=values['wall_distance_min'],
            wall_distance_max=values['wall_distance_max'],
            wall_collision=values['wall_collision'], seed=values['seed'],
            restitution=values['restitution'], friction=values['friction'],
            restitution_velocity_threshold=values['restitution_velocity_threshold'],
            contact_processing_threshold=values['contact_processing_threshold'],
            solver_iterations=values['solver_iterations'],
            physics_rate_hz=values['physics_rate_hz'], gravity=values['gravity'],
            gui=values['gui'], effort_limits=list(values['effort_limits']) or None,
            max_command_ratio=values['max_command_ratio'],
            impact_duration=values['impact_duration'],
            impact_window_steps=values['impact_window_steps'],
            link_mass_scale=values['link_mass_scale'])

    def _on_set(self, params: List[Parameter]) -> SetParametersResult:
        values = dict(self._p)
        for param in params:
            if param.name in _PARAMS:
                values[param.name] = param.value if param.value is not None else []
            elif param.name == 'use_sim_time' and param.value:
                return SetParametersResult(
                    successful=False, reason='sim_bridge publishes /clock and must not use sim '
                    'time itself')
        try:
            self._check_static(values)
            self._world_config(values).validate()
        except ConfigurationError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _post_set(self, params: List[Parameter]) -> None:
        contact = {}
        for param in params:
            if param.name not in _PARAMS:
                continue
            self._p[param.name] = param.value
            if param.name in ('restitution', 'friction', 'restitution_velocity_threshold'):
                contact[param.name] = param.value
            if param.name in ('wall_distance_min', 'wall_distance_max'):
                setattr(self.world.config, param.name, float(param.value))
        if contact:
            self.world.set_contact_parameters(**contact)

    # ------------------------------------------------------------------ callbacks
    def _reject(self, reason_key: str, message: str) -> None:
        self.counters['commands_rejected'] += 1
        self.reject_reasons[reason_key] = self.reject_reasons.get(reason_key, 0) + 1
        self.last_reject_reason = message
        self._log_reject(reason_key, f'command rejected: {message}; last good command stays '
                         f'applied ({self.counters["commands_rejected"]} rejected so far)')

    def _ignore(self, reason: str, message: str) -> None:
        """A command not applied because of whom or what it answers (see IGNORE_REASONS)."""
        self.counters['commands_ignored'] += 1
        self.ignore_reasons[reason] += 1
        if reason != 'bare_superseded':
            self._log_reject('ignored_' + reason, f'command ignored ({reason}): {message} '
                             f'({self.counters["commands_ignored"]} ignored so far)')

    def _source_gone(self, now: float) -> bool:
        """The stamped source applied so far stopped: silent for max_missed_commands x
        command_timeout_s and at least SOURCE_SILENCE_MIN_S, or no longer matched."""
        silent = max(SOURCE_SILENCE_MIN_S,
                     self._p['max_missed_commands'] * self._p['command_timeout_s'])
        if now - self._source_wall > silent:
            return True
        return self.sub_joint_cmd.get_publisher_count() <= 1

    def _on_joint_command(self, msg: JointState) -> None:
        """A stamped effort command: applied only as the first answer to the latest state."""
        try:
            self.counters['commands_received'] += 1
            now = time.monotonic()
            stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
            source = msg.header.frame_id
            known = stamp in self._stamp_set
            if source != self._source:
                if not known:
                    self._ignore('unknown_stamp', f'stamp {stamp * 1e-9:.6f} s was never '
                                 f'published (source {source!r})')
                    return
                if self._source is not None and not self._source_gone(now):
                    self._ignore('unknown_source', f'source {source!r} while {self._source!r} '
                                 'is active')
                    return
                current = (stamp > self._applied_ns if self._realtime
                           else stamp == self._pub_stamp_ns)
                if self._source is not None and not current:
                    # A source takes over only with an answer to the latest state: one that
                    # answers old states (a replay, a stuck second controller) never captures
                    # the arm while the controller in use is stalled.
                    self._ignore('unknown_source', f'source {source!r} answers '
                                 f'{stamp * 1e-9:.6f} s, not the latest state')
                    return
                if self._source is not None:
                    self.counters['source_changes'] += 1
                    self.get_logger().info(f'stamped commands now from {source!r} (was '
                                           f'{self._source!r})')
                self._source = source
                self._newest_answer_ns = -1
            elif not known:
                self._ignore('unknown_stamp', f'stamp {stamp * 1e-9:.6f} s was never published')
                return
            self._source_wall = now
            if stamp > self._newest_answer_ns:
                self._newest_answer_ns = stamp
                self._alive += 1
            if self._realtime:
                # Real-time mode: the newest answer applies, whatever state it answers.
                if stamp <= self._applied_ns:
                    self._ignore('stale', f'answer to {stamp * 1e-9:.6f} s after a newer one')
                    return
            elif stamp != self._pub_stamp_ns:
                self._ignore('stale', f'answer to {stamp * 1e-9:.6f} s, the latest state is '
                             f'{(self._pub_stamp_ns or 0) * 1e-9:.6f} s')
                return
            elif self._answered:
                self._ignore('duplicate', f'second answer to {stamp * 1e-9:.6f} s')
                return
            self._answered = True
            self._applied_ns = stamp
            self._cmd_wall = now
            names = tuple(msg.name)
            if names:
                cached_names, order = self._names_cache
                if names != cached_names:
                    order = None
                    if sorted(names) == sorted(self.joints) and len(set(names)) == len(names):
                        order = np.array([self.joints.index(n) for n in names], dtype=int)
                    self._names_cache = (names, order)
                if order is None:
                    self._reject('wrong_names', f'joint names {list(names)} are not a '
                                 f'permutation of {self.joints}')
                    return
            values = np.asarray(msg.effort, dtype=float)
            if values.shape != (self.dof,):
                self._reject('wrong_length', f'{values.size} efforts, expected {self.dof}')
                return
            if names:
                ordered = np.empty(self.dof)
                ordered[order] = values
                values = ordered
            self._apply_values(values)
        except Exception as exc:  # never crash on a message
            self._reject('error', f'cannot process the message: {exc!r}')

    def _on_command(self, msg: Float64MultiArray) -> None:
        """A bare command (no stamp): the answer to the latest state, while no stamped
        commands are published."""
        try:
            self.counters['commands_received'] += 1
            if self.sub_joint_cmd is not None and (
                    self.sub_joint_cmd.get_publisher_count() > 0 or (
                        self._source is not None and not self._source_gone(time.monotonic()))):
                self._ignore('bare_superseded', 'stamped commands are published')
                return
            self._answered = True
            self._alive += 1
            self._cmd_wall = time.monotonic()
            self._apply_values(np.asarray(msg.data, dtype=float))
        except Exception as exc:  # never crash on a message
            self._reject('error', f'cannot process the message: {exc!r}')

    def _apply_values(self, data: np.ndarray) -> None:
        """Validate a command in `joints` order; make it the applied one or reject it."""
        if data.shape != (self.dof,):
            self._reject('wrong_length', f'{data.size} values, expected {self.dof} '
                         f'({", ".join(self.joints)})')
            return
        bad = ~np.isfinite(data)
        if bad.any():
            self._reject('not_finite', f'non-finite value for joint '
                         f'{self.joints[int(np.argmax(bad))]}')
            return
        cmd = np.empty(self.dof)
        cmd[self._perm] = data
        tau = self._torque_of(cmd) if self.acceleration else cmd
        limit = self.world.effort_limits * self._p['max_command_ratio']
        over = np.abs(tau) > limit
        if over.any():
            i = int(np.argmax(over))
            kind = 'torque from acceleration' if self.acceleration else 'torque'
            self._reject('absurd', f'{kind} {tau[i]:.4g} Nm for joint '
                         f'{self.world.joint_names[i]} exceeds max_command_ratio x limit '
                         f'= {limit[i]:.4g} Nm')
            return
        self._cmd_model = cmd
        self.counters['commands_accepted'] += 1

    def _hold_torque(self) -> np.ndarray:
        """The safe torque at the current state (model order): what the drive holds with."""
        q, dq = self.world.state()
        tau = self._safe_torque_fn()
        return np.asarray(tau(q, dq) if callable(tau) else tau, dtype=float)

    def _torque_of(self, cmd_model: np.ndarray) -> np.ndarray:
        """Torque of a command in model order: itself, or for an acceleration command the
        inverse dynamics τ = M q̈ + h(q, q̇) − J_tipᵀ f with f the wrench the tip sensor
        measured in the last physics step (a drive with a wrist force/torque sensor; without
        the term a pressing arm would not get the −Jᵀ K λ of (21) and could not hold f*)."""
        if not self.acceleration:
            return cmd_model
        q, dq = self.world.state()
        force, _ = self.world.contact_wrench(last_physics_step=True)
        return (self.world.inverse_dynamics(q, dq, cmd_model) -
                self.world.contact_jacobian(q).T @ force)

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response):
        try:
            wd = self._p['wall_distance']
            seed = int(self._p['seed'])
            distance = self.world.reset(
                seed=seed, wall_distance=self.world.wall_distance_for_seed(seed) if wd < 0
                else wd)
        except ImpactQPError as exc:
            response.success = False
            response.message = str(exc)
            return response
        self.episode += 1
        self.counters['resets'] += 1
        self.counters['consecutive_missed'] = 0
        self._tau_last_model = self._hold_torque()
        self._state_dirty = True
        response.success = True
        response.message = (f'episode {self.episode}: seed {self._p["seed"]}, wall distance '
                            f'{distance:.6f} m')
        self.get_logger().info(f'reset: {response.message}')
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response):
        self.paused = bool(request.data)
        self._state_dirty = True
        response.success = True
        response.message = 'paused' if self.paused else 'running'
        return response

    # ------------------------------------------------------------------ publishing
    def publish_state(self) -> None:
        """The wrench, /joint_states, then /clock (all stamped with the sim time).

        The controller answers /joint_states after taking the wrench, so those two go first;
        /clock follows while the controller is already computing (each publish costs a DDS
        delivery per matched reader, on the lockstep's critical path).
        """
        world = self.world
        stamp_ns = int(world.time_ns)
        if stamp_ns != self._pub_stamp_ns:
            self._pub_stamp_ns = stamp_ns
            self._answered = False
            self._stamps.append(stamp_ns)
            self._stamp_set.add(stamp_ns)
            if len(self._stamps) > STAMP_HISTORY:
                self._stamp_set.discard(self._stamps.popleft())
        stamp = _stamp(stamp_ns)
        force, torque = world.contact_wrench()
        wmsg = self._wrench_msg
        wmsg.header.stamp = stamp
        wmsg.header.frame_id = self._p['wrench_frame']
        fx, fy, fz = _finite_list(force)
        tx, ty, tz = _finite_list(torque)
        wmsg.wrench.force.x, wmsg.wrench.force.y, wmsg.wrench.force.z = fx, fy, fz
        wmsg.wrench.torque.x, wmsg.wrench.torque.y, wmsg.wrench.torque.z = tx, ty, tz
        self.pub_wrench.publish(wmsg)
        self._count_published('wrench')
        q, dq = world.state()
        js = self._joint_msg
        js.header.stamp = stamp
        js.position = _finite_list(q[self._perm])
        js.velocity = _finite_list(dq[self._perm])
        js.effort = _finite_list(self._tau_last_model[self._perm])
        self.pub_joints.publish(js)
        self._count_published('/joint_states')
        self.pub_clock.publish(Clock(clock=stamp))
        self._count_published('/clock')

    def status(self) -> dict:
        """Counters and state as a JSON-safe dict (also the body of the report)."""
        wall = time.monotonic() - self._wall_start
        sim = self.world.time - self._sim_start
        return {
            'time_s': self.world.time, 'mode': self.mode, 'paused': self.paused,
            'episode': self.episode, 'physics_steps': self.world.steps,
            **{k: int(v) for k, v in self.counters.items()},
            'reject_reasons': dict(self.reject_reasons),
            'ignore_reasons': dict(self.ignore_reasons),
            'command_source': self._source,
            'last_reject_reason': self.last_reject_reason,
            'impact_count': self.impact_total, 'wall_distance_m': self.world.wall_distance,
            'wall_time_s': wall, 'real_time_factor': sim / wall if wall > 0 else None,
            'in_contact': self.world.in_contact,
        }

    def _maybe_publish_status(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last_status_wall >= self._p['status_period_s']:
            self._last_status_wall = now
            self.pub_status.publish(String(data=json.dumps(self.status())))
            self._count_published('/sim_bridge/status')

    def _publish_impacts(self, result: StepResult) -> None:
        for event in result.new_impacts:
            record = event.to_dict()
            record['episode'] = self.episode
            record['index'] = self.impact_total
            self.impact_total += 1
            record['joint_names'] = list(self.world.joint_names)
            self.impacts_log.append(record)
            self.pub_impacts.publish(String(data=json.dumps(record)))
            self._count_published('/sim_bridge/impacts')

    # ------------------------------------------------------------------ stepping
    def _safe_torque_fn(self):
        if self._p['safe_mode'] == 'zero':
            return np.zeros(self.dof)
        damping = self._p['safe_damping_time_s']
        gravity = self.world.config.gravity
        return lambda q, dq: self.world.safe_torque(q, dq, damping, gravity)

    def control_step(self, safe: bool) -> None:
        """Apply the current (or safe) command for one control period."""
        if not self._stepped:
            self._stepped = True
            self._start_time_ns = int(self.world.time_ns)
        if safe or self._cmd_model is None:
            tau = self._safe_torque_fn()
            self.counters['safe_steps'] += 1
        else:
            tau = self._torque_of(self._cmd_model)
        result = self.world.step(tau, self.substeps)
        self.counters['control_steps'] += 1
        if result.clipped_joints:
            self.counters['clipped_steps'] += 1
            for name in result.clipped_joints:
                self.clipped_per_joint[self.world.joint_names.index(name)] += 1
        self._tau_last_model = result.tau_applied
        q, dq = self.world.state()
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            self.counters['diverged'] += 1
            self.get_logger().error('simulation diverged (non-finite state): resetting the '
                                    'world')
            self.world.reset()
            self._tau_last_model = self._hold_torque()
            self.episode += 1
        self._publish_impacts(result)

    def _done(self) -> bool:
        duration = self._p['duration_s']
        if duration > 0 and self.world.time - self._sim_start >= duration - 1e-12:
            self.exit_reason = f'duration_s={duration:g} reached'
            return True
        return False

    def _running(self) -> bool:
        """No stop requested (SIGINT/SIGTERM) and the context is valid."""
        return not _STOP['requested'] and rclpy.ok(context=self.context)

    def _spin_until(self, executor: SingleThreadedExecutor, deadline: float,
                    stop: Callable[[], bool]) -> bool:
        """Serve callbacks until ``stop()`` or the wall-clock deadline; True if ``stop()``.

        Commands are taken on the fast path (:class:`SubscriptionWaiter`); the executor serves
        services and parameters at least every ``SERVICE_POLL_PERIOD_S``. Raises
        :class:`StopRequested` on SIGINT/SIGTERM.
        """
        waiter = self._waiter
        while True:
            if stop():
                return True
            if not self._running():
                raise StopRequested()
            now = time.monotonic()
            remaining = deadline - now
            if remaining <= 0:
                return stop()
            if not waiter.available:
                executor.spin_once(timeout_sec=min(remaining, 0.02))
                continue
            if now - self._last_service_poll >= SERVICE_POLL_PERIOD_S:
                self._last_service_poll = now
                executor.spin_once(timeout_sec=0.0)
                continue
            waiter.wait(min(remaining, SERVICE_POLL_PERIOD_S))

    def _hold(self, executor: SingleThreadedExecutor, stop: Callable[[], bool],
              timeout_s: float) -> bool:
        """Republish every ~50 ms without stepping until ``stop()`` or the timeout (0 = none).

        Returns True if ``stop()`` became true.
        """
        start = time.monotonic()
        while self._running():
            self.publish_state()
            self.counters['republished'] += 1
            self._maybe_publish_status()
            deadline = time.monotonic() + REPUBLISH_PERIOD_S
            if timeout_s > 0:
                deadline = min(deadline, start + timeout_s)
            if self._spin_until(executor, deadline, stop):
                return True
            if timeout_s > 0 and time.monotonic() - start >= timeout_s:
                return False
        return False

    def _hold_safe(self, executor: SingleThreadedExecutor) -> None:
        """Watchdog: no controller answers. Step with the safe torque in real time (state,
        wrench and /clock published every control period of wall time, as a robot's drive
        holds the arm) until a controller makes progress again: an answer, from the source
        in use or (once it is gone) from a new one, to a newer state than it answered before.
        """
        self.counters['watchdog_entries'] += 1
        self.get_logger().warning(
            f'{self.counters["consecutive_missed"]} commands missed: holding the arm with the '
            f'safe torque ({self._p["safe_mode"]}) in real time until a controller answers')
        period = self.control_period_s
        alive = self._alive
        next_tick = time.monotonic()
        while self._running() and not self._done():
            if self.paused or self._state_dirty:
                return
            self.mode = 'safe'
            next_tick += period
            now = time.monotonic()
            if next_tick < now - 10 * period:   # far behind (loaded machine): resynchronise
                next_tick = now
            if self._spin_until(executor, next_tick, lambda: self._alive != alive
                                or self.paused or self._state_dirty):
                if self._alive != alive:
                    self.get_logger().info('a controller answers again: back in lockstep')
                    self.counters['consecutive_missed'] = 0
                    return
                continue
            self.control_step(True)
            self.counters['watchdog_steps'] += 1
            self.publish_state()
            self._maybe_publish_status()

    def run(self, executor: Optional[SingleThreadedExecutor] = None) -> int:
        """Main loop; returns the process exit code."""
        own = executor is None
        executor = executor or SingleThreadedExecutor()
        executor.add_node(self)
        try:
            self._wait_first_command(executor)
            if self._p['timing'] == 'lockstep':
                self._run_lockstep(executor)
            else:
                self._run_realtime(executor)
        except (KeyboardInterrupt, ExternalShutdownException, StopRequested):
            self.exit_reason = self.exit_reason or 'shutdown'
        except Exception:
            if self._running():
                raise
            # The context went away under a call (shutdown from outside): a stop, not a crash.
            self.exit_reason = self.exit_reason or 'shutdown'
        finally:
            self.mode = 'stopped'
            try:
                self._maybe_publish_status(force=True)
            except Exception:  # context may be gone already
                pass
            self.write_report()
            try:
                executor.remove_node(self)
                if own:
                    executor.shutdown()
            except Exception:  # context may be gone already
                pass
        return 0

    def _wait_first_command(self, executor: SingleThreadedExecutor) -> None:
        self.mode = 'waiting_first_command'
        timeout = self._p['startup_timeout_s']
        got = self._hold(executor, lambda: self._answered and self._subscribers_ready(),
                         timeout)
        if not got and self._running():
            self.get_logger().warning(
                f'no command within startup_timeout_s={timeout:g} s: starting with the safe '
                'torque')
            self.counters['consecutive_missed'] = self._p['max_missed_commands']
        self.mode = 'running'

    def _count_published(self, topic: str) -> None:
        """Messages published per topic once the subscribers were ready (for loss checks)."""
        if self._ready_seen or self._subscribers_ready():
            self._ready_seen = True
            self.published[topic] = self.published.get(topic, 0) + 1
        phase = self.published_phase['after_first_step' if self._stepped
                                     else 'before_first_step']
        phase[topic] = phase.get(topic, 0) + 1

    def _subscribers_ready(self) -> bool:
        """Every publisher has min_subscribers matched subscriptions (DDS discovery done) and,
        with wait_for_subscriber, that node is subscribed and matched on each."""
        need, node = self._p['min_subscribers'], self._p['wait_for_subscriber']
        if need <= 0 and not node:
            return True
        return outputs_ready(self, (self.pub_clock, self.pub_joints, self.pub_wrench,
                                    self.pub_impacts, self.pub_status), need, node)

    def _run_lockstep(self, executor: SingleThreadedExecutor) -> None:
        self._wall_start = time.monotonic()
        self._sim_start = self.world.time
        # Bare commands carry no stamp: after republishing one state several times (start-up,
        # pause) or a reset, a controller may have bare answers to older copies in flight;
        # absorbing them for SETTLE_S before stepping keeps it from running one command ahead
        # for good. Stamped answers need no such wait (a second answer is a duplicate).
        settle = True
        while self._running() and not self._done():
            if self.paused or self._state_dirty:
                dirty, self._state_dirty = self._state_dirty, False
                settle = True
                if self.paused:
                    self.mode = 'paused'
                    self._hold(executor, lambda: not self.paused or self._state_dirty, 0.0)
                    continue
                if dirty:       # a reset: the new state (same stamp) needs its own answer
                    self._answered = False
                self.publish_state()
            if self.counters['consecutive_missed'] >= self._p['max_missed_commands']:
                self._hold_safe(executor)
                continue
            # Wait for the answer to the last publish.
            t_wait = time.perf_counter()
            got = self._answered
            if not got:
                deadline = time.monotonic() + self._p['command_timeout_s']
                got = self._spin_until(
                    executor, deadline,
                    lambda: self._answered or self._state_dirty or self.paused)
                if self._state_dirty or self.paused:
                    continue
                got = self._answered
            if got and settle and self._source is None:
                self._spin_until(executor, time.monotonic() + SETTLE_S,
                                 lambda: self._state_dirty or self.paused)
                if self._state_dirty or self.paused:
                    continue
            settle = False
            if got:
                self.counters['consecutive_missed'] = 0
            else:
                self.counters['missed_commands'] += 1
                self.counters['consecutive_missed'] += 1
                self._log_miss('miss', f'no command within command_timeout_s='
                               f'{self._p["command_timeout_s"]:g} s '
                               f'({self.counters["consecutive_missed"]} in a row)')
            safe = self.counters['consecutive_missed'] >= self._p['max_missed_commands']
            self.mode = 'safe' if safe or self._cmd_model is None else 'running'
            t_step = time.perf_counter()
            self.control_step(safe)
            t_publish = time.perf_counter()
            self.publish_state()
            self._maybe_publish_status()
            timing = self.lockstep_timing
            timing['steps'] += 1
            timing['wait_command_s'] += t_step - t_wait
            timing['physics_s'] += t_publish - t_step
            timing['publish_s'] += time.perf_counter() - t_publish

    def _run_realtime(self, executor: SingleThreadedExecutor) -> None:
        period = self.control_period_s
        self._wall_start = time.monotonic()
        self._sim_start = self.world.time
        next_tick = time.monotonic()
        while self._running() and not self._done():
            if self.paused:
                self.mode = 'paused'
                self._hold(executor, lambda: not self.paused, 0.0)
                next_tick = time.monotonic()
                continue
            self._state_dirty = False
            next_tick += period
            now = time.monotonic()
            if next_tick < now - 10 * period:  # far behind (e.g. debugger): resynchronise
                next_tick = now
            self._spin_until(executor, next_tick, lambda: False)
            if time.monotonic() - self._cmd_wall <= self._p['command_timeout_s']:
                self.counters['consecutive_missed'] = 0
            else:
                self.counters['missed_commands'] += 1
                self.counters['consecutive_missed'] += 1
            safe = self.counters['consecutive_missed'] >= self._p['max_missed_commands']
            self.mode = 'safe' if safe or self._cmd_model is None else 'running'
            self.control_step(safe)
            self.publish_state()
            self._maybe_publish_status()

    # ------------------------------------------------------------------ report
    def report(self) -> dict:
        """The exit report (JSON-safe)."""
        stats = self.world.stats
        names = self.world.joint_names
        report = self.status()
        report.update({
            'exit_reason': self.exit_reason,
            'rejected_commands': self.counters['commands_rejected'],
            'sim_time_s': self.world.time - self._sim_start,
            'robot': self.world.spec.name, 'joints': self.joints,
            'clipped_per_joint': {n: int(c) for n, c in zip(
                names, self.clipped_per_joint)},
            'max_abs_velocity_over_limit': {n: float(v) for n, v in zip(
                names, stats['max_dq_ratio'])},
            'position_limit_violations': {
                n: {'samples': int(s), 'max_rad': float(m)} for n, s, m in zip(
                    names, stats['q_limit_violation_samples'], stats['max_q_limit_violation'])},
            'contact_steps': int(stats['contact_steps']),
            'other_link_contact_steps': int(stats['other_contact_steps']),
            'parameters': {k: (list(v) if isinstance(v, (list, tuple)) else v)
                           for k, v in self._p.items()},
            'impacts': list(self.impacts_log),
            'impacts_left_out_of_report': self.impact_total - len(self.impacts_log),
            'published_after_subscribers_ready': dict(self.published),
            'published_before_first_step': dict(self.published_phase['before_first_step']),
            'published_after_first_step': dict(self.published_phase['after_first_step']),
            'first_step_time_ns': self._start_time_ns,
            'lockstep_ms_per_step': self._lockstep_ms(),
        })
        return report

    def _lockstep_ms(self) -> dict:
        """Mean wall time per lockstep period in each part [ms] (empty in real-time mode)."""
        timing = self.lockstep_timing
        steps = timing['steps']
        if not steps:
            return {}
        return {key[:-2] + '_ms': 1e3 * value / steps for key, value in timing.items()
                if key.endswith('_s')}

    def write_report(self) -> None:
        path = self._p.get('report_path')
        if not path:
            return
        try:
            tmp = f'{path}.tmp'
            with open(tmp, 'w') as stream:
                json.dump(self.report(), stream, indent=1, allow_nan=False, default=float)
            os.replace(tmp, path)
            self._log_late('info', f'report written to {path}')
        except (OSError, ValueError, TypeError) as exc:
            self._log_late('error', f'cannot write the report to {path}: {exc}')

    def _log_late(self, level: str, message: str) -> None:
        """Log also after the context is shut down (then to stderr, not to /rosout)."""
        if self.context.ok():
            getattr(self.get_logger(), level)(message)
        else:
            print(f'[{level.upper()}] [{NODE_NAME}]: {message}', file=sys.stderr)


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point: ``python -m sim_bridge.node --ros-args -p name:=value ...``."""
    args = list(sys.argv if argv is None else argv)
    # SIGINT/SIGTERM only set a flag the loops check: rclpy's own handler shuts the context
    # down under a running call (an RCLError traceback instead of a clean exit).
    if not init_rclpy(args, NODE_NAME, signal_handler_options=SignalHandlerOptions.NO):
        return 2
    _STOP['requested'] = False
    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    code = 0
    try:
        try:
            node = SimBridgeNode()
        except (ConfigurationError, ImpactQPError) as exc:
            get_logger(NODE_NAME).fatal(f'invalid configuration: {exc}')
            return 2
        code = node.run()
    except (KeyboardInterrupt, ExternalShutdownException, StopRequested):
        code = 0
    finally:
        if node is not None:
            node.world.close()
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return code


if __name__ == '__main__':
    sys.exit(main())
