# SPDX-License-Identifier: BSD-3-Clause
"""The start state's handshake on the reader's side (impact_qp.nodes.graph): the controller
marks its inputs pending, then matched once its state and wrench readers have both matched a
writer; the bridge sends the start state to a reader marked matched, waits while one is
marked pending, takes a reader without marks after CONTROLLER_MARK_WAIT_S, and waits for its
own command reader to match a controller's writer (an answer it cannot receive is lost).

Without it a best-effort reader lost the start state (its writer had matched it before it
matched the writer) in 5 of 14 loaded experiment runs, and the bag held it twice.
"""

import contextlib
import json
import sys
import time
from pathlib import Path

import pytest
from ros_helpers import isolate_domain, node_process

isolate_domain()

import rclpy  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Empty, Float64MultiArray, String  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from impact_qp.nodes.graph import (INPUTS_MATCHED_TOPIC, INPUTS_PENDING_TOPIC,  # noqa: E402
                                   input_marks)
from sim_bridge.node import EFFORT_TOPIC  # noqa: E402
from sim_bridge.outputs import CONTROLLER_MARK_WAIT_S, WRENCH_TOPIC  # noqa: E402

INTAKE = 'impact_qp_controller_intake'     # the controller's input node (nodes/fastwait.py)
AWAITED = 'handshake_recorder'             # the bridge's wait_for_subscriber in these tests


class Graph:
    """A node of the test's own context, spun while waiting."""

    def __init__(self, name):
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin(self, seconds, until=lambda: False, proc=None):
        """Spin for up to ``seconds``; True as soon as ``until()``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until():
                return True
            assert proc is None or proc.poll() is None, 'the node process exited'
            self.executor.spin_once(timeout_sec=0.02)
        return until()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def graph():
    g = Graph('handshake_probe')
    yield g
    g.close()


def test_controller_marks_its_inputs_matched_once_both_readers_have_a_writer(graph, tmp_path):
    with node_process('impact_qp.nodes.controller', [], tmp_path / 'controller.log') as proc:
        def marks():
            return input_marks(graph.node, INTAKE, '/')
        log = tmp_path / 'controller.log'
        assert graph.spin(60, lambda: bool(marks()), proc), log.read_text()
        # No writer of either input: pending, for as long as that lasts (the controller checks
        # every 50 ms).
        assert not graph.spin(1.0, lambda: marks() != {'pending'}, proc), marks()
        state_pub = graph.node.create_publisher(JointState, '/joint_states', 10)
        assert graph.spin(10, lambda: state_pub.get_subscription_count() >= 1, proc)
        # The state reader matched, the wrench reader has no writer yet: still pending.
        assert not graph.spin(1.0, lambda: marks() != {'pending'}, proc), marks()
        graph.node.create_publisher(WrenchStamped, WRENCH_TOPIC, 10)
        assert graph.spin(30, lambda: marks() == {'matched'}, proc), marks()
        names = dict(graph.node.get_publisher_names_and_types_by_node(INTAKE, '/'))
        assert '/' + INTAKE + INPUTS_MATCHED_TOPIC[1:] in names
        assert '/' + INTAKE + INPUTS_PENDING_TOPIC[1:] not in names


def test_controller_marks_matched_only_once_its_outputs_handshake_is_done(graph, tmp_path):
    """With wait_for_subscriber, the mark waits for that node on every output too: a state
    sent on the readers' mark alone waited for the recorder, and after a second the simulator
    sent its start state again (two copies at t = 0 in a fresh-clone CI run's bag)."""
    late = 'late_recorder'
    args = ['--ros-args', '-p', 'min_subscribers:=1', '-p', f'wait_for_subscriber:={late}']
    with node_process('impact_qp.nodes.controller', args, tmp_path / 'controller.log') as proc:
        def marks():
            return input_marks(graph.node, INTAKE, '/')
        log = tmp_path / 'controller.log'
        assert graph.spin(60, lambda: bool(marks()), proc), log.read_text()
        state_pub = graph.node.create_publisher(JointState, '/joint_states', 10)
        wrench_pub = graph.node.create_publisher(WrenchStamped, WRENCH_TOPIC, 10)
        assert graph.spin(30, lambda: state_pub.get_subscription_count() >= 1 and
                          wrench_pub.get_subscription_count() >= 1, proc)
        # Both readers matched, no recorder on the outputs: pending for as long as that lasts.
        assert not graph.spin(2.0, lambda: marks() != {'pending'}, proc), marks()
        recorder = Graph(late)
        try:
            for msg_type, topic in ((JointState, '/effort_controller/joint_commands'),
                                    (Float64MultiArray, EFFORT_TOPIC),
                                    (Float64MultiArray, '/acceleration_controller/commands'),
                                    (String, '/impact_qp_controller/status'),
                                    (Float64MultiArray, '/impact_qp_controller/step_status')):
                recorder.node.create_subscription(msg_type, topic, lambda m: None, 10)
            assert graph.spin(30, lambda: marks() == {'matched'}, proc), marks()
        finally:
            recorder.close()


@contextlib.contextmanager
def bridge_and_controller(tmp_path, controller_name, commands=True):
    """A bridge with a handshake, the node it waits for (collecting /joint_states) and a
    controller's node with only its command publisher on it (none if not ``commands``):
    (bridge process, states, controller node)."""
    recorder, controller = Graph(AWAITED), Graph(controller_name)
    if commands:
        controller.node.create_publisher(Float64MultiArray, EFFORT_TOPIC, 10)
    reliable = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    states = []
    recorder.node.create_subscription(JointState, '/joint_states', states.append, reliable)
    for msg_type, topic in ((Clock, '/clock'), (WrenchStamped, WRENCH_TOPIC),
                            (String, '/sim_bridge/impacts'), (String, '/sim_bridge/status')):
        recorder.node.create_subscription(msg_type, topic, lambda m: None, reliable)
    args = ['--ros-args', '-p', 'min_subscribers:=1', '-p', f'wait_for_subscriber:={AWAITED}',
            '-p', 'marker_rate_hz:=0.0', '-p', 'startup_timeout_s:=0.0',
            '-p', f'report_path:={tmp_path / "bridge_report.json"}']
    try:
        with node_process('sim_bridge.node', args, tmp_path / 'bridge.log') as proc:
            def first_state(timeout_s):
                """True once the awaited node has a state, within ``timeout_s``."""
                return recorder.spin(timeout_s, lambda: bool(states), proc)
            yield first_state, controller.node
    finally:
        recorder.close()
        controller.close()


def start_state_for(tmp_path):
    return json.loads((tmp_path / 'bridge_report.json').read_text())['start_state_for']


def test_bridge_waits_for_a_pending_reader_and_sends_once_it_is_matched(tmp_path):
    with bridge_and_controller(tmp_path, 'pending_controller') as (first_state, node):
        # The controller's order: the pending mark, then the reader.
        pending = node.create_publisher(Empty, INPUTS_PENDING_TOPIC, 1)
        node.create_subscription(JointState, '/joint_states', lambda m: None,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        # Twice the wait for a reader without marks: no state while it is pending.
        assert not first_state(2 * CONTROLLER_MARK_WAIT_S + 1.0)
        node.create_publisher(Empty, INPUTS_MATCHED_TOPIC, 1)
        node.destroy_publisher(pending)
        assert first_state(30), (tmp_path / 'bridge.log').read_text()
    assert start_state_for(tmp_path) == 'pending_controller marked its inputs matched'


def test_bridge_takes_a_reader_without_marks_after_the_wait(tmp_path):
    with bridge_and_controller(tmp_path, 'foreign_controller') as (first_state, node):
        t_reader = time.monotonic()
        node.create_subscription(JointState, '/joint_states', lambda m: None, 10)
        assert first_state(60), (tmp_path / 'bridge.log').read_text()
        waited = time.monotonic() - t_reader
    print(f'start state {waited:.2f} s after the reader without marks was made')
    # The bridge can see the reader no earlier than it was made.
    assert waited >= CONTROLLER_MARK_WAIT_S
    assert start_state_for(tmp_path).startswith('foreign_controller in view for')


def test_bridge_waits_for_a_command_writer_before_the_start_state(tmp_path):
    """A controller marked matched, but no command publisher the bridge has matched yet (a
    bridge restarted beside a running controller, before discovery is done): its answer
    would be lost, and the start state waits; it goes out once the writer has matched."""
    with bridge_and_controller(tmp_path, 'quiet_controller', commands=False) as (
            first_state, node):
        node.create_publisher(Empty, INPUTS_MATCHED_TOPIC, 1)
        node.create_subscription(JointState, '/joint_states', lambda m: None,
                                 QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        assert not first_state(2 * CONTROLLER_MARK_WAIT_S + 1.0)
        node.create_publisher(Float64MultiArray, EFFORT_TOPIC, 10)
        assert first_state(30), (tmp_path / 'bridge.log').read_text()
    assert start_state_for(tmp_path) == 'quiet_controller marked its inputs matched'
