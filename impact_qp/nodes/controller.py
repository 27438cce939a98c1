# SPDX-License-Identifier: BSD-3-Clause
"""ROS 2 node ``impact_qp_controller``: joint states + wrench in, effort and q̈ commands out.

It runs one :class:`impact_qp.core.controller.ImpactController` step per received joint state
(lockstep with the simulation bridge), translating messages only. Joints are matched by name.
Every effort command names the state it answers: a ``sensor_msgs/JointState`` on
``/effort_controller/joint_commands`` stamped with the answered state's stamp (the bare
Float64MultiArray commands are published as well). Only the newest queued state is answered;
states older than the last answered one are dropped, an identical copy of it is answered with
the same command. The first command after a start, a reset or a new time base moves from the
measured effort at a bounded rate (bumpless), and the first step waits for the first wrench.
Bad input never crashes the node nor reaches the command: it is counted, logged (rate-limited)
and answered with the damped, bounded, rate-limited fallback torque. A wall-clock watchdog
commands the fallback while the state is stale (e.g. the bridge died) and the node resumes when
states return.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets
import struct
import sys
import time
from typing import Dict, List, Optional

import numpy as np
import rclpy
from geometry_msgs.msg import WrenchStamped
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Empty, Float64MultiArray, MultiArrayDimension, String
from std_srvs.srv import Trigger

from impact_qp.core.config import CONTROLLER_PARAMS, ControllerConfig
from impact_qp.core.controller import ImpactController, StepOutput
from impact_qp.core.errors import ConfigurationError, ImpactQPError
from impact_qp.nodes.fastwait import Intake, take_all, take_latest
from impact_qp.nodes.graph import (INPUTS_MATCHED_TOPIC, INPUTS_PENDING_TOPIC, flush_publishers,
                                   outputs_ready)
from impact_qp.nodes.params import declare_all, install_callbacks, node_entry, warn_unknown
from impact_qp.stats import DurationHistogram
from impact_qp.status import STEP_STATUS_TOPIC_NAME, step_fields, step_label

NODE_NAME = 'impact_qp_controller'
EFFORT_TOPIC = '/effort_controller/commands'
# Stamped effort commands: names, effort, header.stamp = stamp of the answered /joint_states,
# header.frame_id = this node's source id (the convention of topic_based_ros2_control and Isaac
# Sim's ROS 2 bridge, plus the source).
JOINT_COMMAND_TOPIC = '/effort_controller/joint_commands'
ACCEL_TOPIC = '/acceleration_controller/commands'
STATUS_TOPIC = '~/status'
STEP_STATUS_TOPIC = '~/' + STEP_STATUS_TOPIC_NAME
ANSWER_PHASES = ('parse', 'step', 'publish_command', 'publish_arrays', 'publish_status')
ANSWER_WARMUP = 20      # first answers left out of answer_times (discovery, first solve)
WRENCH_TOPIC = '/force_torque_sensor_broadcaster/wrench'
ACCEPTED_WRENCH_FRAMES = ('world', 'base_link', 'base', '')
# An identical copy of the last answered state (a republish) is answered again at most this often.
DUPLICATE_ANSWER_PERIOD_S = 0.04
# No new state this long after an answer (a lockstep simulator waits for it): the stamped
# answer goes again, at most ANSWER_RESENDS_MAX times. A reliable sample held back on its way
# (in a CI run the answer reached the bridge only with the next sample on the same writer,
# 1 s later, after the bridge's command timeout) is released by the next one; the bridge
# takes a second answer to a stamp as a duplicate.
ANSWER_RESEND_S = 0.1
ANSWER_RESENDS_MAX = 2
# A state older than the last answered one starts a new time base (a restarted simulator) only
# once no newer-or-equal state has come for this long (wall time).
TIME_BASE_RESET_S = 1.0
# Each state callback drains the queued states for at most this long and answers the newest:
# long enough to empty a deep backlog (a flood, a stall), short enough that timers and services
# still run under a flood faster than the take.
STATE_DRAIN_BUDGET_S = 0.05
# A loop that did not run for this long was frozen (SIGSTOP, a debugger, swap): the other
# processes' shared-memory watchdogs have marked its port as broken and rebuild it, which
# usually takes well under a second and now and then leaves it deaf. The input subscriptions
# then stay where they are; the deafness clock below starts again at the resume. (Moving them
# to a new participant at once, as an earlier form did, made every stop wait for that
# participant's discovery: of 30 stops of 2 s at a load of 6-7, 9 came back after more than
# 1 s, up to 3.5 s, with it and none without, bench/stall_recovery.py, docs/reliability.md.)
STALL_S = 0.5
# The input subscriptions are moved to a new DDS participant (impact_qp.nodes.fastwait.Intake)
# while no state comes (the watchdog's stale state) for the stale limit, at most this often,
# once its state reader has had a writer for longer than the stale limit (deaf). A reader that
# matched only just now may not be matched on the writer's side yet: discovery on one host
# takes up to 3.5 s (of 30 rebuilds beside a writer at 2 Hz, 19 got their first sample after
# more than 1 s: bench/intake_discovery.py), and each side learns of the other at its own
# announcement. Rebuilding it then starts discovery again: of 25 runs of
# test_controller_node, 2 failed with three rebuilds in a row 2.3-3.0 s apart, each of a
# reader matched for under a second. A reader that has not matched is still being discovered,
# which a rebuild starts again too: that waits until the participant is
# INTAKE_DISCOVERY_GRACE_S old (on a 2-core machine loaded 6-9 deep, a stall rebuild was
# followed by two more 2 s apart and the controller got no state for over 2 s after a flood).
INTAKE_REBUILD_PERIOD_S = 2.0
INTAKE_DISCOVERY_GRACE_S = 6.0
# Before the first state: the readers matched this long ago and nothing came (see on_watchdog).
FIRST_STATE_GRACE_S = 10.0

_STOP = {'requested': False, 'signals': 0}


def intake_rebuild_due(silent_s: float, limit_s: float, age_s: float,
                       matched_s: Optional[float]) -> bool:
    """The watchdog's rule: rebuild the input participant after ``silent_s`` without any
    state (over the stale limit), at most every INTAKE_REBUILD_PERIOD_S of its ``age_s``, and
    only once its state reader has had a writer for ``matched_s`` over the stale limit (deaf;
    None: no writer) or it is INTAKE_DISCOVERY_GRACE_S old (no writer found: discovery would
    start again)."""
    deaf = matched_s is not None and matched_s > limit_s
    return (silent_s > limit_s and age_s >= INTAKE_REBUILD_PERIOD_S and
            (deaf or age_s >= INTAKE_DISCOVERY_GRACE_S))


def answer_resend_due(since_answer_s: float, state_since: bool, resends_left: int) -> bool:
    """The watchdog's rule for sending the last stamped answer again: ANSWER_RESEND_S after
    it (or after its last resend) with no state message since, while resends are left."""
    return since_answer_s >= ANSWER_RESEND_S and not state_since and resends_left > 0


_STATUS_ARRAYS = ('tau', 'ddq', 'predicted_dq_jump', 'predicted_dtau', 'f_qp', 'f_measured')
_FLOAT_TEMPLATES: Dict[int, str] = {}


def _json_floats(values: List[float]) -> str:
    """A JSON array of floats to 9 significant digits (2-3x cheaper than json's shortest
    round-trip repr; far below the precision of anything plotted). Non-finite: null."""
    if not all(math.isfinite(v) for v in values):
        return json.dumps([v if math.isfinite(v) else None for v in values])
    template = _FLOAT_TEMPLATES.get(len(values))
    if template is None:
        template = _FLOAT_TEMPLATES[len(values)] = '[' + ', '.join(['%.9g'] * len(values)) + ']'
    return template % tuple(values)


def _stamp_s(stamp) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def cdr_header_stamp_ns(data: bytes) -> Optional[int]:
    """The ``header.stamp`` [ns] of a serialized message that starts with a std_msgs/Header
    (XCDR1: a 4-byte encapsulation header, then int32 sec and uint32 nanosec in the byte
    order its second byte names), or None if the bytes cannot hold one."""
    if len(data) < 12 or data[0] != 0 or data[1] not in (0, 1):
        return None
    sec, nanosec = struct.unpack_from('<iI' if data[1] else '>iI', data, 4)
    return sec * 1_000_000_000 + nanosec


class ControllerNode(Node):
    """Thin ROS wrapper of the impact-aware controller."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        values = declare_all(self, CONTROLLER_PARAMS)
        self.core = ImpactController(ControllerConfig(**values))
        names = values['joints'] or self.core.model.joint_names
        if sorted(names) != sorted(self.core.model.joint_names):
            raise ConfigurationError(
                f'joints {names} must be a permutation of the model joints '
                f'{self.core.model.joint_names}')
        self.joint_names: List[str] = list(names)
        self._model_index = [self.core.model.joint_names.index(j) for j in self.joint_names]
        install_callbacks(self, CONTROLLER_PARAMS, lambda changes: self.core.check(**changes),
                          lambda changes: self.core.configure(**changes))
        self.unknown_parameters = warn_unknown(self)
        for message in self.core.warnings:
            self.get_logger().warning(message)

        # Outputs keep a deep history so a recorder acknowledging late loses nothing.
        out_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.joint_cmd_pub = self.create_publisher(JointState, JOINT_COMMAND_TOPIC, out_qos)
        self.effort_pub = self.create_publisher(Float64MultiArray, EFFORT_TOPIC, out_qos)
        self.accel_pub = self.create_publisher(Float64MultiArray, ACCEL_TOPIC, out_qos)
        self.status_pub = self.create_publisher(String, STATUS_TOPIC, out_qos)
        self.step_status_pub = self.create_publisher(Float64MultiArray, STEP_STATUS_TOPIC,
                                                     out_qos)
        # Deep enough that a flood of other states cannot push the bridge's state out of the
        # queue before the node takes it (the newest queued state is answered). Best effort,
        # as sensor data: a lost state is republished by the simulator while it waits, and a
        # reliable reader under a flood spends its time acknowledging and receiving
        # retransmissions of states that are already old (compatible with reliable writers).
        # Both live on a participant of their own that a stall or a stale input replaces
        # (Intake: a frozen process can come back deaf to its shared-memory port). Their
        # names are resolved here, remaps and namespace included.
        state_qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.BEST_EFFORT)
        state_topic = self.resolve_topic_name('/joint_states')
        wrench_topic = self.resolve_topic_name(WRENCH_TOPIC)

        # The wrench best effort too: a reliable reader delivers in order, so one wrench lost
        # on the way (a shared-memory port full under a flood) held every later one back
        # until the writer's next heartbeat (up to 3 s; seen as 2.2 s in the lockstep-fault
        # watcher), and the step would use a force that old. The newest is what counts.
        wrench_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)

        def subscribe(node):
            # The pending mark first, so that it is in the graph when the readers are.
            self._inputs_mark = (node, node.create_publisher(Empty, INPUTS_PENDING_TOPIC, 1))
            self._inputs_matched = False
            self._matched_wall = None        # both readers matched a writer (the mark)
            self._reader_matched_wall = None  # the state reader has had a writer since
            self.state_sub = node.create_subscription(JointState, state_topic,
                                                      self.on_joint_state, state_qos, raw=True)
            self.wrench_sub = node.create_subscription(WrenchStamped, wrench_topic,
                                                       self.on_wrench, wrench_qos)
            return [(self.state_sub, self.on_joint_state), (self.wrench_sub, self.on_wrench)]
        self.intake = Intake(self.get_name() + '_intake', subscribe,
                             self.context.get_domain_id())
        self._intake_built = self._state_msg_wall = time.monotonic()
        self._alive_wall = None      # the loop or the watchdog last ran (note_stall)
        # The watchdog runs on the steady clock: with use_sim_time a sim-time timer would stop
        # exactly when it is needed (the bridge, and so /clock, died).
        self.watchdog = self.create_timer(0.05, self.on_watchdog,
                                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.create_service(Trigger, '~/reset', self.on_reset)

        self._state_names: Optional[List[str]] = None   # names of the last valid state ...
        self._state_order = np.zeros(0, dtype=np.intp)    # ... and their model order
        self._status_constant = ('', None)                # (JSON fragment, its key)
        # The held fields of the last full status and its time (see impact_qp.status).
        self._status_held = None
        self._status_t = -math.inf
        self._step_msg = Float64MultiArray()
        n = self.core.n
        size = sum(length for _, length in step_fields(n))
        self._step_msg.layout.dim = [MultiArrayDimension(label=step_label(n), size=size,
                                                         stride=size)]
        self._step_buf = np.empty(size)
        self._outputs_ready = False
        self.force = np.zeros(3)
        self.force_stamp = -math.inf
        self.last_state_stamp = -math.inf
        self.last_state_wall = time.monotonic()
        self.last_q: Optional[np.ndarray] = None
        self.stale = False
        # Lockstep: the source id carried in frame_id, the last answered state (stamp, content,
        # wall time) and its command, for copies of it.
        self.source_id = f'{self.get_fully_qualified_name()}#{os.getpid()}-{secrets.token_hex(3)}'
        self._cmd_msg = JointState()
        self._cmd_msg.header.frame_id = self.source_id
        self._cmd_msg.name = list(self.joint_names)
        self._answered_ns: Optional[int] = None
        self._answered_key = None
        self._answered_source = ''
        self._answered_wall = -math.inf
        self._answered_cmd = None                 # (tau, ddq) in model order
        self._resent_wall = -math.inf             # the last answer or its last resend
        self._resends_left = 0
        self._forward_wall = -math.inf            # last state not older than the answered one
        self._wrench_seen = False
        self._held_state: Optional[JointState] = None   # the state not answered yet (waiting)
        # Bumpless: pending after a start, a reset or a new time base (the core narrows its
        # torque bounds around the measured effort from the next step); the last command
        # published (finite, unlike the core's last step output may be).
        self._ramp_pending = True
        self._prev_cmd: Optional[np.ndarray] = None
        self.counters: Dict[str, int] = {
            'states': 0, 'bad_state': 0, 'bad_wrench': 0, 'stamp_backwards': 0,
            'stale_commands': 0, 'unknown_joint_names': 0, 'waiting_for_subscribers': 0,
            'states_skipped': 0, 'stale_states': 0, 'duplicate_states': 0, 'reanswered': 0,
            'time_base_resets': 0, 'waiting_for_wrench': 0, 'bumpless_starts': 0,
            'intake_rebuilds': 0, 'stalls': 0, 'answers_resent': 0}
        self.step_times = DurationHistogram()      # constant memory, however long the run
        self.published = {'commands': 0, 'status': 0, 'step_status': 0}
        # Wall time of the answered states' phases, summed [s] (report: ms per answer):
        # parse (from the state's callback to the core step), step, the stamped command's
        # publish (what the simulator waits for), the bare effort's and q̈'s, the status's.
        self.answer_times = dict.fromkeys(ANSWER_PHASES, 0.0)
        self.answers = 0
        self._t_callback = self._t_command = 0.0
        self.max_torque_ratio = 0.0
        self._last_log: Dict[str, float] = {}
        self.get_logger().info(
            f'{NODE_NAME}: {self.core.model.spec.name}, {self.core.config.formulation} QP, '
            f'task set {self.core.config.task_set}, joints {self.joint_names}')

    # --------------------------------------------------------------- helpers
    def warn_limited(self, key: str, message: str, period_s: float = 2.0) -> None:
        """One log line per key and period, whatever the message rate."""
        now = time.monotonic()
        if now - self._last_log.get(key, -math.inf) >= period_s:
            self._last_log[key] = now
            self.get_logger().warning(message)

    def _array(self, values: np.ndarray, label: str) -> Float64MultiArray:
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(label=label, size=len(values), stride=len(values))]
        msg.data = values.tolist()
        return msg

    def publish_command(self, tau_model: np.ndarray, ddq_model: np.ndarray,
                        stamp=None) -> None:
        """Publish in the `joints` order; never a non-finite value.

        The stamped JointState (``stamp``: of the state answered) goes first, the bare arrays
        after it.
        """
        tau = np.asarray(tau_model, dtype=float)[self._model_index]
        ddq = np.asarray(ddq_model, dtype=float)[self._model_index]
        if not (np.all(np.isfinite(tau)) and np.all(np.isfinite(ddq))):
            hold = self.core.fallback_torque(None, self._prev_cmd)
            tau = hold[self._model_index]
            ddq = np.zeros_like(ddq)
            self.warn_limited('nan_out', 'non-finite command replaced by the fallback torque')
        lim = self.core.model.limits.tau_max[self._model_index]
        self.max_torque_ratio = max(self.max_torque_ratio, float(np.max(np.abs(tau) / lim)))
        msg = self._cmd_msg
        if stamp is not None:
            msg.header.stamp = stamp
        msg.effort = tau.tolist()
        self.joint_cmd_pub.publish(msg)
        self._t_command = time.perf_counter()
        self.effort_pub.publish(self._array(tau, 'joints'))
        self.accel_pub.publish(self._array(ddq, 'joints'))
        self.published['commands'] += 1
        tau_model_out = np.empty_like(tau)
        tau_model_out[self._model_index] = tau
        self._prev_cmd = tau_model_out
        self.core.last_tau = tau_model_out

    def publish_fallback(self, reason: str, stamp=None,
                         effort: Optional[np.ndarray] = None) -> None:
        """The core's damped, bounded, rate-limited fallback at the last good state, moving
        from the previous command (or, before any, from the measured ``effort``)."""
        previous = self._prev_cmd if self._prev_cmd is not None else effort
        tau = self.core.fallback_torque(None, previous)
        st = self.core.last_good_state
        ddq = np.zeros(self.core.n) if st is None else st.M_inv @ (tau - st.N)
        self.publish_command(tau, ddq, stamp)
        self.status_pub.publish(String(data=json.dumps({
            'status': 'fallback:' + reason, 'counters': self._all_counters()})))
        self.published['status'] += 1
        self._status_held = None           # the next step's status is published in full

    def _all_counters(self) -> Dict[str, int]:
        out = dict(self.counters)
        out.update(self.core.counters)
        return out

    # --------------------------------------------------------------- callbacks
    def on_wrench(self, msg: WrenchStamped) -> None:
        self._wrench_seen = True
        force = msg.wrench.force
        fx, fy, fz = force.x, force.y, force.z
        reason = None
        if not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
            reason = 'non-finite force'
        elif (magnitude := math.hypot(fx, fy, fz)) > self.core.config.max_force_magnitude:
            reason = f'absurd force magnitude {magnitude:.3g} N'
        elif msg.header.frame_id not in ACCEPTED_WRENCH_FRAMES:
            reason = (f'frame {msg.header.frame_id!r} is not world-aligned (accepted: '
                      f'{", ".join(repr(f) for f in ACCEPTED_WRENCH_FRAMES if f)})')
        if reason:
            self.counters['bad_wrench'] += 1
            self.warn_limited('wrench', f'wrench rejected: {reason}; using zero force')
            self.force = np.zeros(3)
            return
        self.force = np.array((fx, fy, fz))
        self.force_stamp = _stamp_s(msg.header.stamp)

    def _parse_state(self, msg: JointState):
        """(q, q̇) in model order, or raise ImpactQPError naming the problem."""
        model_names = self.core.model.joint_names
        if len(msg.name) != len(msg.position) or len(msg.name) != len(msg.velocity):
            raise ImpactQPError(f'joint state arrays differ in length: {len(msg.name)} names, '
                                f'{len(msg.position)} positions, {len(msg.velocity)} velocities')
        names = list(msg.name)
        if names == self._state_names:
            order = self._state_order              # the usual case: the same names every step
        else:
            index = {name: i for i, name in enumerate(names)}
            if len(index) != len(names):           # never "the last one wins"
                repeated = sorted({j for j in names if names.count(j) > 1})
                raise ImpactQPError(f'joint state names {repeated} more than once; each joint '
                                    f'must appear once ({", ".join(model_names)})')
            missing = [j for j in model_names if j not in index]
            if missing:
                self.counters['unknown_joint_names'] += 1
                unknown = [j for j in names if j not in model_names]
                raise ImpactQPError(f'joint state lacks {missing}' +
                                    (f' (unknown names: {unknown})' if unknown else ''))
            order = np.array([index[j] for j in model_names], dtype=np.intp)
            self._state_names, self._state_order = names, order
        q = np.asarray(msg.position, dtype=float)[order]
        dq = np.asarray(msg.velocity, dtype=float)[order]
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(dq))):
            raise ImpactQPError('joint state is not finite')
        return q, dq

    def _effort_of(self, msg: JointState) -> Optional[np.ndarray]:
        """The measured effort of a state in model order, if complete and finite."""
        try:
            if len(msg.effort) != len(msg.name):
                return None
            by_name = dict(zip(msg.name, msg.effort))
            effort = np.array([float(by_name[j]) for j in self.core.model.joint_names])
        except (KeyError, TypeError, ValueError):
            return None
        return effort if np.all(np.isfinite(effort)) else None

    def on_joint_state(self, msg: bytes) -> None:
        """Answer the newest queued state (a backlog after a stall or a flood is skipped).

        The state reader takes serialized messages: the copies a backlog or a flood skips are
        judged by the stamp read from their bytes (:func:`cdr_header_stamp_ns`; the take's cost
        against a deserialized one: bench/bench_state_take.py) and only the answered one is
        deserialized. Bytes that are no JointState are counted and the next newest is tried."""
        self._t_callback = time.perf_counter()
        self._state_msg_wall = time.monotonic()
        backlog = take_all(self.state_sub, max_count=1_000_000, budget_s=STATE_DRAIN_BUDGET_S)
        self.counters['states'] += 1 + len(backlog)
        candidates = [msg] + backlog
        self.counters['states_skipped'] += len(candidates) - 1
        # (stamp, arrival): the newest, the later of equal stamps; unreadable headers last
        keyed = [(-math.inf if stamp is None else stamp, i)
                 for i, stamp in enumerate(map(cdr_header_stamp_ns, candidates))]
        while keyed:
            best = max(keyed)
            data = candidates[best[1]]
            try:
                state = deserialize_message(bytes(data), JointState)
            except Exception as exc:  # noqa: B902 - any failure of foreign bytes
                self.counters['bad_state'] += 1
                self.warn_limited('state', f'joint state rejected: not a readable '
                                  f'sensor_msgs/JointState ({len(data)} bytes: {exc})')
                keyed.remove(best)
                continue
            self._answer_with_latest_wrench(state)
            return

    def _answer_with_latest_wrench(self, msg: JointState) -> None:
        """Answer ``msg`` with the newest wrench taken first: the bridge publishes a step's
        wrench just before its state, and a later executor wake-up would be a step late."""
        wrench = take_latest(self.wrench_sub)
        if wrench is not None:
            self.on_wrench(wrench)
        self._answer(msg)

    def rebuild_intake(self, reason: str) -> None:
        """Move the input subscriptions to a new participant (INTAKE_REBUILD_PERIOD_S)."""
        matched = (self.state_sub.get_publisher_count(), self.wrench_sub.get_publisher_count())
        age = time.monotonic() - self._intake_built
        self._unmark_inputs()
        self.intake.rebuild()
        self._intake_built = time.monotonic()
        self.counters['intake_rebuilds'] += 1
        self.warn_limited('intake', f'{reason}: joint state and wrench subscriptions moved to '
                          f'a new DDS participant (the old one {age:.1f} s old, its readers '
                          f'matched to {matched[0]} and {matched[1]} writers)')

    def note_stall(self, now: float) -> bool:
        """Called by the loop and the watchdog each time they run: True if neither ran for
        STALL_S (the process was frozen). The silence that makes the intake deaf is then
        counted from ``now``, when the node can listen again, not from the last state."""
        gap = 0.0 if self._alive_wall is None else now - self._alive_wall
        self._alive_wall = now if self._alive_wall is None else max(self._alive_wall, now)
        if gap <= STALL_S:
            return False
        self._state_msg_wall = max(self._state_msg_wall, now)
        self.counters['stalls'] += 1
        self.warn_limited('stall', f'the node did not run for {gap:.1f} s (frozen): its '
                          'inputs stay on their DDS participant unless no state comes for the '
                          'stale limit from now')
        return True

    def spin(self, executor, ok, service_period_s: float = 0.02) -> None:
        """Serve the input subscriptions at once and the rest through ``executor`` every
        period, noting a stall of the loop (STALL_S) first."""
        last_poll = 0.0
        while ok():
            self.note_stall(time.monotonic())   # a stop anywhere in the last pass shows here
            got = self.intake.wait(service_period_s)
            if not got and self._held_state is not None:
                # A state that came before the outputs were matched or the first wrench came:
                # answered as soon as they are, without waiting for the simulator's next copy.
                held, self._held_state = self._held_state, None
                self._answer_with_latest_wrench(held)
            now = time.monotonic()
            if not got or now - last_poll >= service_period_s:
                last_poll = now
                executor.spin_once(timeout_sec=0.0)

    def _restart(self) -> None:
        """Back to the approach phase (or contact, if touching) with a bumpless ramp."""
        self.core.reset()
        self._answered_ns = None
        self._answered_key = None
        self._ramp_pending = True

    def _answer(self, msg: JointState) -> None:
        now = time.monotonic()
        t_ns = _stamp_ns(msg.header.stamp)
        if self._answered_ns is not None:
            if t_ns < self._answered_ns:
                self.counters['stamp_backwards'] += 1
                source = msg.header.frame_id
                # The same (non-empty) source id: a copy of an old state (a backlog, a flood, a
                # replay), never a new time base; another or no id: a restarted simulator once
                # nothing newer has come for TIME_BASE_RESET_S.
                same_source = bool(source) and source == self._answered_source
                if same_source or now - self._forward_wall < TIME_BASE_RESET_S:
                    self.counters['stale_states'] += 1   # older than the last answered one
                    return
                self.counters['time_base_resets'] += 1
                self.warn_limited('stamp', f'joint state stamp went backwards ({t_ns * 1e-9:.6f} '
                                  f's < {self._answered_ns * 1e-9:.6f} s) and stays there: new '
                                  'time base, controller reset')
                self._restart()
                if self.force_stamp > t_ns * 1e-9:
                    # the last wrench is from the old time base: wait for one of the new
                    self.force = np.zeros(3)
                    self.force_stamp = -math.inf
                    self._wrench_seen = False
            else:
                self._forward_wall = now
                key = (tuple(msg.name), tuple(msg.position), tuple(msg.velocity))
                if t_ns == self._answered_ns and key == self._answered_key:
                    self.last_state_wall = now
                    if now - self._answered_wall < DUPLICATE_ANSWER_PERIOD_S or \
                            self._answered_cmd is None:
                        self.counters['duplicate_states'] += 1
                        return
                    # A copy of the answered state (the simulator republishes while it waits,
                    # e.g. the first answer was lost): the same command again.
                    self.counters['reanswered'] += 1
                    self._answered_wall = now
                    self.publish_command(*self._answered_cmd, msg.header.stamp)
                    return
        self._forward_wall = now
        try:
            q, dq = self._parse_state(msg)
        except (ImpactQPError, TypeError, ValueError) as exc:
            self.counters['bad_state'] += 1
            self.warn_limited('state', f'joint state rejected: {exc}; commanding fallback')
            self.publish_fallback('bad_state', msg.header.stamp, self._effort_of(msg))
            return
        t = t_ns * 1e-9
        if not self._outputs_matched():
            cfg = self.core.config
            self.counters['waiting_for_subscribers'] += 1
            self.last_state_wall = now   # states arrive: not stale, just waiting
            self.warn_limited('subs', f'waiting for {cfg.min_subscribers} subscriber(s)' +
                              (f' including {cfg.wait_for_subscriber}'
                               if cfg.wait_for_subscriber else '') +
                              ' on every output topic before answering (min_subscribers, '
                              'wait_for_subscriber)')
            self._held_state = msg    # answered once they are (the simulator sends it once)
            return
        if not self._wrench_seen:
            # The phase (approach or contact) depends on the force: never start without it.
            self.counters['waiting_for_wrench'] += 1
            self.last_state_wall = now
            self.warn_limited('wrench_wait', f'waiting for the first wrench on {WRENCH_TOPIC} '
                              'before the first step')
            self._held_state = msg
            return
        self._held_state = None
        self.last_state_stamp = t
        self.last_state_wall = now
        if self.stale:
            self.get_logger().info('joint states are back; resuming control')
            self.stale = False
        self.last_q = q
        if self._ramp_pending:
            self._ramp_pending = False
            if self.core.start_bumpless(self._effort_of(msg)):
                self.counters['bumpless_starts'] += 1
        t_step = time.perf_counter()
        try:
            out = self.core.step(t, q, dq, self.force)
        except Exception as exc:  # the core must not raise; never let the node die on it
            self.warn_limited('core', f'controller step raised {exc!r}; commanding fallback')
            self.publish_fallback('exception', msg.header.stamp, self._effort_of(msg))
            return
        if not out.ok:
            self.warn_limited('qp', f'step at t={t:.3f} s: {out.status}')
        self.step_times.add(out.step_time_s)
        tau, ddq = out.tau, out.ddq
        self._answered_ns = t_ns
        self._answered_key = (tuple(msg.name), tuple(msg.position), tuple(msg.velocity))
        self._answered_source = msg.header.frame_id
        self._answered_wall = self._resent_wall = now
        self._answered_cmd = (tau, ddq)
        self._resends_left = ANSWER_RESENDS_MAX
        # The effort command first: the bridge steps on it while the status is encoded.
        t_publish = time.perf_counter()
        self.publish_command(tau, ddq, msg.header.stamp)
        t_status = time.perf_counter()
        self.publish_status(out)
        self.answers += 1
        if self.answers > ANSWER_WARMUP:
            times = self.answer_times
            times['parse'] += t_step - self._t_callback
            times['step'] += t_publish - t_step
            times['publish_command'] += self._t_command - t_publish
            times['publish_arrays'] += t_status - self._t_command
            times['publish_status'] += time.perf_counter() - t_status

    def _status_key(self) -> tuple:
        cfg, core = self.core.config, self.core
        return (cfg.formulation, cfg.task_set, cfg.desired_force, core.dtau_max.tobytes(),
                core.model.limits.tau_max.tobytes(), core.normal.tobytes())

    def publish_status(self, out: StepOutput) -> None:
        """The step's status: step_status every step, the full JSON when due (see
        impact_qp.status)."""
        key = self._status_key()
        held = (out.status, out.qp_status, out.phase, out.tau_clipped,
                self.core.impacts_detected, self.counters['bumpless_starts'], key)
        since = out.t - self._status_t
        if held != self._status_held or not 0.0 <= since < self.core.config.status_period_s:
            self.status_pub.publish(String(data=self.status_json(out, key)))
            self.published['status'] += 1
            self._status_held = held
            self._status_t = out.t
        idx, buf, n = self._model_index, self._step_buf, self.core.n
        buf[0], buf[1], buf[2] = out.t, out.normal_velocity, float(out.impact_detected)
        buf[3:6] = out.f_qp
        buf[6:9] = out.f_measured
        buf[9:9 + n] = out.predicted_dq_jump[idx]
        buf[9 + n:] = out.predicted_dtau[idx]
        msg = self._step_msg
        msg.data = buf.tolist()
        self.step_status_pub.publish(msg)
        self.published['step_status'] += 1

    def status_json(self, out: StepOutput, key: Optional[tuple] = None) -> str:
        """The full status message as JSON (layout documented in docs/topics.md).

        The fields that only change with the parameters are encoded once per change."""
        if key is None:
            key = self._status_key()
        fragment, cached_key = self._status_constant
        if key != cached_key:
            fragment = json.dumps(self._status_constant_dict())[1:-1]
            self._status_constant = (fragment, key)
        dynamic = self._status_dynamic(out)
        arrays = ', '.join(f'"{name}": {_json_floats(dynamic.pop(name))}'
                           for name in _STATUS_ARRAYS)
        return '{' + fragment + ', ' + arrays + ', ' + json.dumps(dynamic)[1:]

    def _status_constant_dict(self) -> dict:
        idx = self._model_index
        cfg = self.core.config
        return {
            'formulation': cfg.formulation, 'task_set': cfg.task_set,
            'joints': self.joint_names,
            'dtau_bound': self.core.dtau_max[idx].tolist(),
            'tau_limit': self.core.model.limits.tau_max[idx].tolist(),
            'f_desired': float(cfg.desired_force),
            'wall_normal': self.core.normal.tolist(),
        }

    def _status_dynamic(self, out: StepOutput) -> dict:
        idx = self._model_index
        return {
            't': out.t, 'status': out.status, 'qp_status': out.qp_status, 'phase': out.phase,
            'tau': out.tau[idx].tolist(),
            'ddq': out.ddq[idx].tolist(),
            'predicted_dq_jump': out.predicted_dq_jump[idx].tolist(),
            'predicted_dtau': out.predicted_dtau[idx].tolist(),
            'f_qp': out.f_qp.tolist(),
            'f_measured': out.f_measured.tolist(),
            'normal_velocity': out.normal_velocity,
            'impact_detected': out.impact_detected,
            'impacts_detected': self.core.impacts_detected,
            'margins': {k: (v if math.isfinite(v) else None) for k, v in out.margins.items()},
            'solve_time_ms': out.solve_time_s * 1e3, 'step_time_ms': out.step_time_s * 1e3,
            'iterations': out.iterations, 'tau_clipped': out.tau_clipped,
            'counters': self._all_counters(),
        }

    def on_reset(self, request: Trigger.Request, response: Trigger.Response):
        """New episode: back to the approach phase; the next state becomes the reference."""
        self._restart()
        self.last_state_stamp = -math.inf
        response.success = True
        response.message = 'controller reset: approach phase, references from the next state'
        return response

    def _outputs_matched(self) -> bool:
        """The outputs' handshake (min_subscribers, wait_for_subscriber) is done: every output
        publisher has matched its subscribers. Checked until it holds once, then never again
        (a recorder that leaves later does not stop the loop)."""
        need, wait_for = self.core.config.min_subscribers, self.core.config.wait_for_subscriber
        if not self._outputs_ready and (not (need or wait_for) or outputs_ready(
                self, (self.joint_cmd_pub, self.effort_pub, self.accel_pub, self.status_pub,
                       self.step_status_pub), need, wait_for)):
            self._outputs_ready = True
        return self._outputs_ready

    def _mark_inputs_matched(self) -> None:
        """Once the state and wrench readers have each matched a writer and the outputs'
        handshake is done, replace the input node's pending mark by the matched one
        (impact_qp.nodes.graph): the simulator sends its start state once it sees it, a
        best-effort reader that has matched its writer receives it, and the controller answers
        it at once. Marked on the readers alone, a state that came before the recorder had
        matched the outputs waited for it, and past a second the simulator sent its start
        state again (a bag with two copies at t = 0 in a fresh-clone CI run). A rebuilt input
        node starts pending again."""
        if self._inputs_matched:
            return
        if self.state_sub.get_publisher_count() and self.wrench_sub.get_publisher_count() \
                and self._outputs_matched():
            node, pending = self._inputs_mark
            self._inputs_mark = (node, node.create_publisher(Empty, INPUTS_MATCHED_TOPIC, 1))
            self._inputs_matched = True
            self._matched_wall = time.monotonic()
            with contextlib.suppress(Exception):
                node.destroy_publisher(pending)

    def _unmark_inputs(self) -> None:
        """The old input node of a rebuild (kept, with its name) loses its mark."""
        node, pub = self._inputs_mark
        with contextlib.suppress(Exception):
            node.destroy_publisher(pub)

    def _state_reader_matched_s(self, now: float) -> Optional[float]:
        """How long the state reader of the current intake has had a writer (None: none)."""
        if not self.state_sub.get_publisher_count():
            self._reader_matched_wall = None
        elif self._reader_matched_wall is None:
            self._reader_matched_wall = now
        return None if self._reader_matched_wall is None else now - self._reader_matched_wall

    def on_watchdog(self) -> None:
        now = time.monotonic()
        self.note_stall(now)
        self._mark_inputs_matched()
        matched_s = self._state_reader_matched_s(now)   # every pass: since when, not whether
        if self.counters['states'] == 0:
            # Not one state yet, though the readers have matched the simulator's writers: it
            # sends its start state as soon as it sees them matched (or, running already, its
            # states at its rate), unless it still waits for another subscriber. After
            # FIRST_STATE_GRACE_S of that the participant is replaced (a controller started
            # beside a running bridge, after another was SIGKILLed, heard nothing for 60 s).
            quiet_s = now - max(self._matched_wall or now, self._state_msg_wall)
            if self._inputs_matched and quiet_s >= FIRST_STATE_GRACE_S:
                self.rebuild_intake(f'no joint state at all {FIRST_STATE_GRACE_S:g} s after '
                                    'the readers matched')
            return
        cfg = self.core.config
        # Wall-clock watchdog: the state is stale after stale_state_periods control periods,
        # and at least stale_state_min_s. In lockstep a fallback published too early would be
        # taken by the bridge as the answer to a slow step, so the floor is generous.
        limit = max(cfg.stale_state_periods * cfg.dt, cfg.stale_state_min_s)
        if time.monotonic() - self.last_state_wall > limit:
            if not self.stale:
                self.get_logger().warning(
                    f'no joint state for {limit:.2f} s: commanding the fallback torque')
                self.stale = True
            self.counters['stale_commands'] += 1
            self.publish_fallback('stale_state')
            # Deaf, not just refusing what comes (old copies, a bad state): nothing at all on
            # the state subscription for as long.
            now = time.monotonic()
            if intake_rebuild_due(now - self._state_msg_wall, limit, now - self._intake_built,
                                  matched_s):
                self.rebuild_intake(f'no joint state for {limit:.2f} s')
        elif answer_resend_due(now - self._resent_wall, self._state_msg_wall > self._answered_wall,
                               self._resends_left):
            self.resend_answer(now)

    def resend_answer(self, now: float) -> None:
        """The last stamped answer again, as it was published (answer_resend_due): only the
        stamped message, so bare commands, matched by arrival order, are never doubled."""
        self._resends_left -= 1
        self._resent_wall = now
        self.joint_cmd_pub.publish(self._cmd_msg)
        self.counters['answers_resent'] += 1

    def report(self) -> dict:
        return {
            'node': NODE_NAME, 'formulation': self.core.config.formulation,
            'task_set': self.core.config.task_set, 'counters': self._all_counters(),
            # f* in force at the end (a live change moves the task the run is judged by)
            'desired_force': self.core.config.desired_force,
            'impacts_detected': self.core.impacts_detected,
            'controller_step_ms': self.step_times.summary_ms(),
            'max_torque_ratio': self.max_torque_ratio,
            'published': dict(self.published),
            'answer_ms': {k: 1e3 * v / max(self.answers - ANSWER_WARMUP, 1)
                          for k, v in self.answer_times.items()},
        }

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait until every matched reliable reader has acknowledged the outputs, at most
        ``timeout_s`` in all: a recorder running behind gets the run's last commands."""
        return flush_publishers((self.joint_cmd_pub, self.effort_pub, self.accel_pub,
                                 self.status_pub, self.step_status_pub), timeout_s)

    def write_report(self) -> None:
        path = self.core.config.report_path
        if path:
            with open(path, 'w') as fh:
                json.dump(self.report(), fh, indent=1)


@node_entry(NODE_NAME, _STOP)
def main(argv=None) -> int:
    """Entry point of ``ros2 run impact_qp controller`` and ``impact_qp controller``
    (SIGINT/SIGTERM set _STOP, which the loop checks: node_entry)."""
    node = None
    code = 0
    try:
        node = ControllerNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        context = node.context
        node.spin(executor, lambda: not _STOP['requested'] and rclpy.ok(context=context))
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except ImpactQPError as exc:
        print(f'{NODE_NAME}: configuration error: {exc}', file=sys.stderr)
        code = 2
    except Exception:
        if not _STOP['requested'] and rclpy.ok():
            raise
        # the context went away under a call while stopping: a stop, not a crash
    finally:
        if node is not None:
            if rclpy.ok(context=node.context):
                node.flush()
            try:
                node.write_report()
            except OSError as exc:
                print(f'{NODE_NAME}: cannot write report: {exc}', file=sys.stderr)
            node.intake.close()
            node.destroy_node()
    return code


if __name__ == '__main__':
    sys.exit(main())
