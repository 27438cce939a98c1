# SPDX-License-Identifier: BSD-3-Clause
"""The controller node as a separate process: bad input, stale state, parameter services.

Every case is published from this (other) process over DDS. For each: the node keeps running,
publishes no NaN, keeps the torque within the limits and counts the event in its status.
"""

import json
import math
import struct
import time

import numpy as np
import pytest
from ros_helpers import isolate_domain, node_process, spin_until

isolate_domain()

import rclpy  # noqa: E402
from geometry_msgs.msg import WrenchStamped  # noqa: E402
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rcl_interfaces.srv import (DescribeParameters, GetParameters, ListParameters,  # noqa: E402
                                SetParameters)
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

NAMES = ['shoulder_pan_joint', 'shoulder_lift_joint', 'elbow_joint', 'wrist_1_joint',
         'wrist_2_joint', 'wrist_3_joint']
Q0 = [0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0]
TAU_MAX = np.array([150, 150, 150, 28, 28, 28], dtype=float)


class Probe:
    """The test's side of the graph: publishes states and wrenches, collects the answers."""

    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node('controller_probe')
        self.commands, self.status = [], []
        self.node.create_subscription(Float64MultiArray, '/effort_controller/commands',
                                      lambda m: self.commands.append(list(m.data)), 100)
        # The stamped answers, by the stamp of the state they answer: the stale-state watchdog
        # also publishes (bare and stamped) commands, which must not pass for an answer.
        self.answers = {}
        self.answer_stamps = []       # every stamped command's stamp, in arrival order
        self.answers_sub = self.node.create_subscription(
            JointState, '/effort_controller/joint_commands', self._on_answer, 100)
        self.status_sub = self.node.create_subscription(
            String, '/impact_qp_controller/status',
            lambda m: self.status.append(json.loads(m.data)), 100)
        self.state_pub = self.node.create_publisher(JointState, '/joint_states', 10)
        self.wrench_pub = self.node.create_publisher(
            WrenchStamped, '/force_torque_sensor_broadcaster/wrench', 10)
        self.stamp = 0

    def _on_answer(self, msg):
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.answers[stamp] = list(msg.effort)
        self.answer_stamps.append(stamp)

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown()

    def spin_until(self, predicate, timeout_s=10.0, proc=None):
        return spin_until(rclpy, self.node, predicate, timeout_s, proc)

    def send_state(self, names=NAMES, position=Q0, velocity=None, stamp_ns=None,
                   timeout_s=5.0):
        msg = JointState()
        self.stamp = self.stamp + 5_000_000 if stamp_ns is None else stamp_ns
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(self.stamp, 1_000_000_000)
        msg.name = list(names)
        msg.position = [float(v) for v in position]
        msg.velocity = [0.0] * len(position) if velocity is None else [float(v) for v in velocity]
        m = len(self.status)
        self.answers.pop(self.stamp, None)
        # After a second without states the controller moves its inputs to a new participant
        # (controller.INTAKE_REBUILD_PERIOD_S): publish once that one has matched. The count
        # can still include the old participant's reader, so a state the new one has not
        # matched yet is lost: the same state goes again every 0.5 s until it is answered.
        self.spin_until(lambda: self.state_pub.get_subscription_count() >= 1, timeout_s)

        def answered():
            return self.stamp in self.answers and any(
                s.get('t') == pytest.approx(self.stamp * 1e-9, abs=1e-12)
                or (s['status'].startswith('fallback') and s['status'] != 'fallback:stale_state')
                for s in self.status[m:])
        end = time.monotonic() + timeout_s
        while True:
            self.state_pub.publish(msg)
            if self.spin_until(answered, min(0.5, max(0.0, end - time.monotonic()))):
                break
            assert time.monotonic() < end, 'no command and status answered'
        return np.array(self.answers[self.stamp])

    def first_answer(self, proc, log):
        """Wrench and state again until the controller answers, within 30 s.

        The controller answers once it has a wrench and sees a subscriber on each of its
        outputs; its side of discovery may lag the probe's, and a state it gets before then is
        dropped (counted, not answered). The first step also builds the solver's workspace."""
        for _ in range(15):
            self.send_wrench((0.0, 0.0, 0.0))
            try:
                return self.send_state(timeout_s=2.0)
            except AssertionError:
                assert proc.poll() is None, log.read_text()
        pytest.fail('no first answer in 30 s:\n' + log.read_text())

    def send_wrench(self, force, frame='world'):
        msg = WrenchStamped()
        msg.header.frame_id = frame
        msg.wrench.force.x, msg.wrench.force.y, msg.wrench.force.z = [float(v) for v in force]
        self.spin_until(lambda: self.wrench_pub.get_subscription_count() >= 1, 5.0)
        self.wrench_pub.publish(msg)
        self.spin_until(lambda: False, 0.1)

    def call(self, srv_type, name, request):
        client = self.node.create_client(srv_type, f'/impact_qp_controller/{name}')
        assert client.wait_for_service(10.0)
        future = client.call_async(request)
        rclpy.spin_until_future_complete(self.node, future, timeout_sec=10.0)
        self.node.destroy_client(client)
        return future.result()

    def set(self, name, value):
        req = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return self.call(SetParameters, 'set_parameters', req).results[0]

    def get(self, name):
        value = self.call(GetParameters, 'get_parameters',
                          GetParameters.Request(names=[name])).values[0]
        return Parameter.from_parameter_msg(
            type('P', (), {'name': name, 'value': value})()).value


@pytest.fixture(scope='module')
def controller(tmp_path_factory):
    log = tmp_path_factory.mktemp('ctl') / 'controller.log'
    # The full status at every step (status_period_s 0): these tests read each answer's status.
    # The default (step_status every step, the full one when due) is test_status's. No delay
    # hypothesis (uncertainty_delay_steps 0): these tests compare the answers to one state sent
    # again, which a late command still in flight would change (core/robust.py).
    with node_process('impact_qp.nodes.controller',
                      ['--ros-args', '-p', 'stale_state_periods:=10', '-p',
                       'status_period_s:=0.0', '-p', 'uncertainty_delay_steps:=0'],
                      log) as proc:
        probe = Probe()
        try:
            # Both directions matched before the first state: an answer published before the
            # probe's subscriptions match is lost.
            assert probe.spin_until(lambda: probe.state_pub.get_subscription_count() > 0 and
                                    probe.wrench_pub.get_subscription_count() > 0 and
                                    probe.answers_sub.get_publisher_count() > 0 and
                                    probe.status_sub.get_publisher_count() > 0, 30,
                                    proc), log.read_text()
            probe.first_answer(proc, log)
            yield probe, proc, log
        finally:
            probe.close()


def finite_and_bounded(cmd):
    return np.all(np.isfinite(cmd)) and np.all(np.abs(cmd) <= TAU_MAX * (1 + 1e-9))


def last_counters(probe):
    full = [s for s in probe.status if 'counters' in s]
    return full[-1]['counters']


def test_reordered_joint_names_simply_work(controller):
    probe, proc, _ = controller
    # Let a bumpless window left by an earlier test (0.1 tau_max per step) reach the command
    # of this state first: the two answers are then those of the same state.
    for _ in range(20):
        probe.send_state()
    a = probe.send_state()
    b = probe.send_state(names=NAMES[::-1], position=Q0[::-1])
    assert np.allclose(a, b, atol=1e-6)
    assert probe.status[-1]['status'] == 'ok'


@pytest.mark.parametrize('case', ['nan_position', 'inf_velocity', 'unknown_name',
                                  'missing_name', 'wrong_length', 'duplicate_name'])
def test_bad_joint_state_is_answered_safely_and_counted(controller, case):
    probe, proc, _ = controller
    before = last_counters(probe)['bad_state']
    names, pos, vel = list(NAMES), list(Q0), [0.0] * 6
    if case == 'nan_position':
        pos[1] = math.nan
    elif case == 'inf_velocity':
        vel[2] = math.inf
    elif case == 'unknown_name':
        names[3] = 'elbow_joint_typo'
    elif case == 'missing_name':
        names, pos, vel = names[:5], pos[:5], vel[:5]
    elif case == 'wrong_length':
        pos = pos[:4]
    elif case == 'duplicate_name':
        # Every joint present, one of them twice with another value: never "the last wins".
        names, pos, vel = names + [NAMES[1]], pos + [0.5], vel + [0.0]
    cmd = probe.send_state(names=names, position=pos, velocity=vel)
    assert finite_and_bounded(cmd)
    assert probe.status[-1]['status'].startswith('fallback:')
    assert last_counters(probe)['bad_state'] == before + 1
    assert proc.poll() is None
    assert probe.status[-1]['status'].startswith('fallback')
    cmd = probe.send_state()                      # and it recovers on the next good state
    assert probe.status[-1]['status'] == 'ok' and finite_and_bounded(cmd)


def test_unreadable_bytes_on_joint_states_are_counted_and_skipped(controller):
    """Bytes that are no JointState (a foreign writer) reach the controller's serialized
    reader: rejected and counted, never answered; the next good state is answered."""
    probe, proc, log = controller
    before = last_counters(probe)['bad_state']
    # A readable header, newer than the good state that follows (so that it is the first one
    # tried, alone or in one backlog with it), then a string length that cannot be.
    stamp = probe.stamp + 5_000_001
    garbage = b'\x00\x01\x00\x00' + struct.pack('<iI', *divmod(stamp, 1_000_000_000)) + \
        b'\xf0\xff\xff\xff' + b'\x00' * 16
    probe.state_pub.publish(garbage)
    probe.spin_until(lambda: False, 0.2)
    cmd = probe.send_state()
    assert finite_and_bounded(cmd) and probe.status[-1]['status'] == 'ok'
    assert last_counters(probe)['bad_state'] == before + 1, log.read_text()[-2000:]
    assert stamp not in probe.answers and proc.poll() is None


@pytest.mark.parametrize('force,frame', [((math.nan, 0, 0), 'world'),
                                         ((1e9, 0, 0), 'world'),
                                         ((-30.0, 0, 0), 'tool0_rotated')])
def test_bad_wrench_is_rejected_and_counted(controller, force, frame):
    probe, proc, _ = controller
    before = last_counters(probe)['bad_wrench']
    probe.send_wrench(force, frame)
    cmd = probe.send_state()
    assert finite_and_bounded(cmd)
    assert last_counters(probe)['bad_wrench'] == before + 1
    assert all(math.isfinite(v) for v in probe.status[-1]['f_measured'])
    assert proc.poll() is None


def test_stamp_going_backwards_is_counted_and_handled(controller):
    """A state older than the last answered one is dropped (a backlog, a replay); once only
    older states come (a restarted simulator), they start a new time base."""
    probe, proc, _ = controller
    before = last_counters(probe)
    probe.send_state(stamp_ns=10_000_000_000)
    msg = JointState(name=NAMES, position=Q0, velocity=[0.0] * 6)
    msg.header.stamp.sec = 1
    probe.state_pub.publish(msg)                   # right after a newer one: dropped
    probe.spin_until(lambda: False, 1.1)
    assert not [s for s in probe.status if s.get('t') == 1.0], 'an older state was answered'
    cmd = probe.send_state(stamp_ns=1_005_000_000)  # nothing newer for 1 s: new time base
    assert finite_and_bounded(cmd)
    after = last_counters(probe)
    assert after['stamp_backwards'] == before['stamp_backwards'] + 2, after
    assert after['stale_states'] == before['stale_states'] + 1, after
    assert after['time_base_resets'] == before['time_base_resets'] + 1, after


def test_old_states_of_the_same_source_never_start_a_new_time_base(controller):
    """States older than the answered one from the same source id (copies: a flood, a
    replay) are dropped however long they come; another source id is a restarted simulator,
    taken as a new time base once nothing newer has come for 1 s."""
    probe, proc, _ = controller

    def state(stamp_ns, source):
        msg = JointState(name=NAMES, position=Q0, velocity=[0.0] * 6)
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
        msg.header.frame_id = source
        return msg
    msg = state(50_000_000_000, 'sim#1')
    m = len(probe.status)
    probe.state_pub.publish(msg)
    assert probe.spin_until(lambda: any(s.get('t') == 50.0 for s in probe.status[m:]), 5.0)
    before = last_counters(probe)
    for i in range(15):                      # 1.5 s of copies of older states, same source
        probe.state_pub.publish(state(49_000_000_000 + i * 5_000_000, 'sim#1'))
        probe.spin_until(lambda: False, 0.1)

    def came_and_dropped():
        # Every copy that came was dropped: counted stale, or skipped as the older part of a
        # backlog taken in one go (under load two copies can come together). The state reader
        # is best effort, so a copy can also be lost on the way.
        c = last_counters(probe)
        came = c['states'] - before['states']
        dropped = (c['stale_states'] - before['stale_states'] +
                   c['states_skipped'] - before['states_skipped'])
        return came, dropped, c
    probe.spin_until(lambda: came_and_dropped()[0] >= 15, 3.0)
    came, dropped, after = came_and_dropped()
    answered = [s['t'] for s in probe.status[m:] if 't' in s]
    assert answered == [50.0], answered
    assert after['time_base_resets'] == before['time_base_resets'], after
    assert came >= 10 and dropped == came, (came, dropped, after)
    # a new simulator process (another id) from t = 0.1 s: a new time base
    n = len(probe.status)
    probe.state_pub.publish(state(100_000_000, 'sim#2'))
    assert probe.spin_until(lambda: any(s.get('t') == 0.1 for s in probe.status[n:]), 5.0), \
        probe.status[n:]
    assert last_counters(probe)['time_base_resets'] == before['time_base_resets'] + 1


def test_an_answer_without_a_next_state_goes_again_stamped_only(controller):
    """A lockstep simulator waits for the answer: with no new state ANSWER_RESEND_S after it,
    the stamped answer goes again, ANSWER_RESENDS_MAX times, the same command; the bare
    command (matched by arrival order) is never doubled. Before the stale limit (1 s)."""
    from impact_qp.nodes.controller import ANSWER_RESEND_S, ANSWER_RESENDS_MAX
    probe, proc, _ = controller
    cmd = probe.send_state()
    before = last_counters(probe)['answers_resent']    # as of this answer
    k, n = len(probe.answer_stamps), len(probe.commands)
    stamp = probe.stamp
    probe.spin_until(lambda: False, ANSWER_RESEND_S * (ANSWER_RESENDS_MAX + 2) + 0.2)
    again = probe.answer_stamps[k:]
    assert again == [stamp] * ANSWER_RESENDS_MAX, again
    assert probe.answers[stamp] == pytest.approx(list(cmd), abs=0.0)
    assert len(probe.commands) == n, 'a bare command went again'
    probe.send_state()
    assert last_counters(probe)['answers_resent'] == before + ANSWER_RESENDS_MAX


def test_stale_state_gives_fallback_commands_then_resumes(controller):
    probe, proc, _ = controller
    probe.send_state()
    n, m = len(probe.commands), len(probe.status)
    # No state for > stale_state_min_s (1 s, the floor of stale_state_periods x dt): the watchdog
    # commands the fallback repeatedly.

    def stale():
        return [s for s in probe.status[m:] if s.get('status') == 'fallback:stale_state']
    assert probe.spin_until(lambda: len(stale()) >= 3, 3.0)
    assert len(probe.commands) >= n + 3
    assert all(finite_and_bounded(np.array(c)) for c in probe.commands[n:])
    stale = stale()
    assert stale and stale[-1]['counters']['stale_commands'] >= 3
    probe.send_state()
    assert probe.status[-1]['status'] == 'ok'


def test_parameter_services_list_describe_get_set(controller):
    probe, proc, _ = controller
    names = probe.call(ListParameters, 'list_parameters', ListParameters.Request()).result.names
    for expected in ('desired_force', 'formulation', 'impulsive_torque_max', 'restitution_max',
                     'robot', 'control_rate_hz', 'w_orientation'):
        assert expected in names
    desc = probe.call(DescribeParameters, 'describe_parameters',
                      DescribeParameters.Request(names=['restitution_max', 'robot']))
    rest, robot = desc.descriptors
    assert rest.type == ParameterType.PARAMETER_DOUBLE and rest.description
    assert rest.floating_point_range[0].from_value == 0.0
    assert rest.floating_point_range[0].to_value == 1.0
    assert robot.read_only and 'read-only' in robot.description
    assert probe.get('desired_force') == 57.0
    # Invalid values: rejected with a reason naming the valid range; old value kept.
    res = probe.set('restitution_max', 1.5)
    assert not res.successful and '1.0' in res.reason
    res = probe.set('control_rate_hz', -5.0)
    assert not res.successful
    res = probe.set('impulsive_torque_max', [1.0, 2.0])
    assert not res.successful and '6 values' in res.reason
    res = probe.set('robot', 'panda')
    assert not res.successful and 'read-only' in res.reason
    assert probe.get('restitution_max') == 0.8
    # An integer for a double is accepted on purpose.
    res = probe.set('desired_force', 60)
    assert res.successful, res.reason
    assert probe.get('desired_force') == 60.0
    probe.send_state()
    assert probe.status[-1]['f_desired'] == 60.0     # in effect at the next step
    res = probe.set('formulation', 'generic')
    assert res.successful
    probe.send_state()
    assert probe.status[-1]['formulation'] == 'generic'
    assert proc.poll() is None
