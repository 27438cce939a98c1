# SPDX-License-Identifier: BSD-3-Clause
"""What the bridge publishes: the wrench, ``/joint_states``, ``/clock``, the impact records and
the status, and how many of each went out (before the first step, after it, and once every
subscriber was matched: the counts a recorder's bag is checked against).
"""

from __future__ import annotations

import json
import time
from typing import Dict, List

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import WrenchStamped
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from impact_qp.nodes.graph import flush_publishers, input_marks, outputs_ready

WRENCH_TOPIC = '/force_torque_sensor_broadcaster/wrench'
IMPACTS_TOPIC = '/sim_bridge/impacts'
STATUS_TOPIC = '/sim_bridge/status'
# How long a /joint_states reader without input marks is waited for at the start.
CONTROLLER_MARK_WAIT_S = 2.0
# ... and one whose node's name is not known yet (rmw's placeholder below), at most this long.
CONTROLLER_NAME_WAIT_S = 10.0
UNKNOWN_NODE_NAME = '_NODE_NAME_UNKNOWN_'
PUBLISHER_DEPTH = 1000   # samples kept for reliable redelivery per topic


def stamp_msg(ns: int) -> TimeMsg:
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def finite_list(values: np.ndarray) -> List[float]:
    """Plain floats with every non-finite value replaced by 0 (never publish NaN)."""
    arr = np.asarray(values, dtype=float)
    if np.isfinite(arr).all():
        return arr.tolist()
    return np.where(np.isfinite(arr), arr, 0.0).tolist()


class BridgeOutputs:
    """The bridge's publishers on ``node`` and the count of what they published.

    ``state_source_id`` goes in the ``frame_id`` of ``/joint_states`` (a controller tells a
    restarted simulator from copies of old states by it). Publishes are counted once
    ``min_subscribers`` (and ``wait_for_subscriber``) are satisfied, and per phase (before and
    after the first control step, :attr:`stepped`).
    """

    def __init__(self, node: Node, joints: List[str], state_source_id: str,
                 min_subscribers: int, wait_for_subscriber: str) -> None:
        self._node = node
        # Deep enough that a recorder acknowledging late never loses a sample.
        reliable = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                              history=HistoryPolicy.KEEP_LAST, depth=PUBLISHER_DEPTH)
        latched = QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST, depth=100,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_clock = node.create_publisher(Clock, '/clock', reliable)
        self.pub_joints = node.create_publisher(JointState, '/joint_states', reliable)
        self.pub_wrench = node.create_publisher(WrenchStamped, WRENCH_TOPIC, reliable)
        self.pub_impacts = node.create_publisher(String, IMPACTS_TOPIC, latched)
        self.pub_status = node.create_publisher(String, STATUS_TOPIC, reliable)
        self._need = min_subscribers
        self._subscriber = wait_for_subscriber
        self._controller_seen = 0.0    # when the first reader came into view (any kind)
        self.controller_start = None   # why the start state went out (for the report)
        self._wrench_msg = WrenchStamped()
        self._joint_msg = JointState()
        self._joint_msg.name = list(joints)
        self._joint_msg.header.frame_id = state_source_id
        self.published: Dict[str, int] = {}
        # Per topic, before and after the first control step: the republished start state
        # may reach a subscriber that matched while the others were still being discovered,
        # so only the second count is exact against a recorder (see docs/recording.md).
        self.published_phase: Dict[str, Dict[str, int]] = {'before_first_step': {},
                                                           'after_first_step': {}}
        self.stepped = False
        self._ready_seen = False

    def flush(self, timeout_s: float = 1.0) -> bool:
        """Wait until every matched reliable reader has acknowledged what was published (the
        last state and /clock of a run must reach the recorder before the process exits)."""
        return flush_publishers((self.pub_wrench, self.pub_joints, self.pub_clock,
                                 self.pub_impacts, self.pub_status), timeout_s)

    def subscribers_ready(self) -> bool:
        """Every publisher has min_subscribers matched subscriptions (DDS discovery done) and,
        with wait_for_subscriber, that node is subscribed and matched on each."""
        if self._need <= 0 and not self._subscriber:
            return True
        return outputs_ready(self._node, (self.pub_clock, self.pub_joints, self.pub_wrench,
                                          self.pub_impacts, self.pub_status),
                             self._need, self._subscriber)

    def controller_in_view(self) -> bool:
        """Without a handshake True; with one, a node other than ``wait_for_subscriber``
        subscribes to /joint_states (the controller the first state is for) and has marked
        its inputs matched (``impact_qp.nodes.graph``), so that the start state goes out once
        and reaches it. While a reader's inputs are marked pending, it is waited for; a
        reader with no marks (a controller of another package) is taken after
        CONTROLLER_MARK_WAIT_S in view, and the start state's once-a-second republishing
        covers a copy it lost."""
        if self._need <= 0 and not self._subscriber:
            return True
        infos = [i for i in self._node.get_subscriptions_info_by_topic(
            self.pub_joints.topic_name) if i.node_name != self._subscriber]
        if not infos:
            return False
        marks = [input_marks(self._node, i.node_name, i.node_namespace) for i in infos]
        matched = [i.node_name for i, m in zip(infos, marks) if 'matched' in m]
        # A reader whose node is not known yet (its endpoint discovered before its node's
        # graph information: '_NODE_NAME_UNKNOWN_') may be a controller whose marks are not in
        # view yet: waited for like a pending one, for at most CONTROLLER_NAME_WAIT_S.
        unnamed = any(i.node_name == UNKNOWN_NODE_NAME for i in infos)
        now = time.monotonic()
        self._controller_seen = self._controller_seen or now
        seen_s = now - self._controller_seen
        if not matched and (any(marks) or seen_s < CONTROLLER_MARK_WAIT_S or
                            (unnamed and seen_s < CONTROLLER_NAME_WAIT_S)):
            return False
        if self.controller_start is None:
            self.controller_start = (f'{matched[0]} marked its inputs matched' if matched else
                                     f'{infos[0].node_name} in view for '
                                     f'{CONTROLLER_MARK_WAIT_S:g} s without marks')
        return True

    def _count(self, topic: str) -> None:
        """Messages published per topic once the subscribers were ready (for loss checks)."""
        if self._ready_seen or self.subscribers_ready():
            self._ready_seen = True
            self.published[topic] = self.published.get(topic, 0) + 1
        phase = self.published_phase['after_first_step' if self.stepped
                                     else 'before_first_step']
        phase[topic] = phase.get(topic, 0) + 1

    def state(self, stamp_ns: int, wrench_frame: str, force: np.ndarray, torque: np.ndarray,
              q: np.ndarray, dq: np.ndarray, effort: np.ndarray) -> None:
        """The wrench, /joint_states, then /clock (all stamped ``stamp_ns``).

        The controller answers /joint_states after taking the wrench, so those two go first;
        /clock follows while the controller is already computing (each publish costs a DDS
        delivery per matched reader, on the lockstep's critical path).
        """
        stamp = stamp_msg(stamp_ns)
        wmsg = self._wrench_msg
        wmsg.header.stamp = stamp
        wmsg.header.frame_id = wrench_frame
        fx, fy, fz = finite_list(force)
        tx, ty, tz = finite_list(torque)
        wmsg.wrench.force.x, wmsg.wrench.force.y, wmsg.wrench.force.z = fx, fy, fz
        wmsg.wrench.torque.x, wmsg.wrench.torque.y, wmsg.wrench.torque.z = tx, ty, tz
        self.pub_wrench.publish(wmsg)
        self._count('wrench')
        js = self._joint_msg
        js.header.stamp = stamp
        js.position = finite_list(q)
        js.velocity = finite_list(dq)
        js.effort = finite_list(effort)
        self.pub_joints.publish(js)
        self._count('/joint_states')
        self.pub_clock.publish(Clock(clock=stamp))
        self._count('/clock')

    def status(self, status: dict) -> None:
        self.pub_status.publish(String(data=json.dumps(status)))
        self._count(STATUS_TOPIC)

    def impact(self, record: dict) -> None:
        self.pub_impacts.publish(String(data=json.dumps(record)))
        self._count(IMPACTS_TOPIC)
