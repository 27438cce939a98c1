# SPDX-License-Identifier: BSD-3-Clause
"""End-to-end tests of the recorder node, run as a separate process on an isolated ROS graph."""

import os
import signal
import struct
import subprocess
import sys
import time
from types import SimpleNamespace

from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from mcap.reader import make_reader
import pytest
import rclpy
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
import yaml
import zstandard

from impact_qp.bag import recover_bag, type_description_hash
from impact_qp.nodes.recorder import RecorderNode

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
JOINTS = ['j1', 'j2', 'j3', 'j4', 'j5', 'j6']
# Topic names of this file only, so that other nodes of this run (which leases its own domain
# as well) neither feed these bags nor count as matched subscribers.
JS = '/recorder_test/joint_states'
WRENCH = '/recorder_test/ft_sensor/wrench'
COMMANDS = '/recorder_test/effort_controller/commands'


@pytest.fixture
def ros(monkeypatch):
    """Give (node, env): a publisher node and the environment of a private ROS graph."""
    from impact_qp.study.engine import ros_domain
    with ros_domain() as domain:     # a lock-file lease: no other run on this host shares it
        monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))
        monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        env = dict(os.environ)
        env['PYTHONPATH'] = os.pathsep.join(filter(None, [REPO, env.get('PYTHONPATH')]))
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=domain)
        node = rclpy.create_node('recorder_test_publisher', context=context)
        try:
            yield node, env
        finally:
            node.destroy_node()
            context.try_shutdown()


class Recorder:
    """The recorder node in its own process group, always killed at the end."""

    def __init__(self, env, bag, topics, *params):
        args = ['-p', f'output:={bag}', '-p', 'topics:=[' + ','.join(topics) + ']']
        for param in params:
            args += ['-p', param]
        self.log_path = str(bag) + '.log'
        self._log = open(self.log_path, 'wb')
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'impact_qp.nodes.recorder', '--ros-args', *args],
            env=env, cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT,
            start_new_session=True)

    def log(self):
        with open(self.log_path) as stream:
            return stream.read()

    def stop(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)
        self._log.close()


def wait_matched(recorder, node, publishers, timeout=20.0, needed=None):
    """Wait until the recorder subscribed to every topic and each publisher matched it.

    ``needed`` maps a topic to the number of the recorder's subscriptions to wait for (1 by
    default; 2 for /clock under use_sim_time: the node's time source and the recording).
    """
    needed = needed or {}
    deadline = time.monotonic() + timeout
    while True:
        assert recorder.proc.poll() is None, recorder.log()
        assert time.monotonic() < deadline, 'recorder never subscribed:\n' + recorder.log()
        ready = True
        for pub in publishers:
            subs = node.get_subscriptions_info_by_topic(pub.topic_name)
            own = sum(s.node_name == 'impact_qp_recorder' for s in subs)
            if own < needed.get(pub.topic_name, 1) or pub.get_subscription_count() < len(subs):
                ready = False
        if ready:
            break
        time.sleep(0.02)
    time.sleep(0.1)


def messages(i):
    js = JointState(name=JOINTS, position=[i * 1e-3 + j for j in range(6)],
                    velocity=[-i * 1e-3] * 6, effort=[float(i % 25)] * 6)
    js.header.stamp = Time(sec=i // 1000, nanosec=(i % 1000) * 1000000)
    js.header.frame_id = 'base_link'
    wrench = WrenchStamped()
    wrench.header.frame_id = 'tool0'
    wrench.wrench.force.z = 57.0 + i
    wrench.wrench.torque.x = -0.5 * i
    command = Float64MultiArray(data=[i + 0.25 * j for j in range(6)])
    return js, wrench, command


def plain(topic, msg):
    if topic == JS:
        return (list(msg.name), list(msg.position), list(msg.velocity), list(msg.effort),
                msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id)
    if topic == WRENCH:
        return (msg.header.frame_id, msg.wrench.force.z, msg.wrench.torque.x)
    if topic == '/clock':
        return (msg.clock.sec, msg.clock.nanosec)
    return (list(msg.data),)


def read_bag(path):
    store = get_typestore(Stores.EMPTY)
    out = {}
    with Reader(str(path)) as reader:
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append(
                (stamp, plain(conn.topic, store.deserialize_cdr(raw, conn.msgtype))))
        counts = {c.topic: c.msgcount for c in reader.connections}
        hashes = {c.topic: (c.digest, store.hash_rihs01(c.msgtype)) for c in reader.connections}
    return out, counts, hashes


def complete_chunk_messages(path):
    """Count messages in the complete chunk records of a (truncated) MCAP file, by hand."""
    with open(path, 'rb') as stream:
        data = stream.read()
    total, pos = 0, 8
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        end = pos + 9 + length
        if end > len(data):
            break
        if opcode == 0x06:
            body = data[pos + 9:end]
            (size,) = struct.unpack_from('<Q', body, 16)
            (name_len,) = struct.unpack_from('<I', body, 28)
            assert body[32:32 + name_len] == b'zstd'
            (rec_len,) = struct.unpack_from('<Q', body, 32 + name_len)
            records = zstandard.ZstdDecompressor().decompress(
                body[40 + name_len:40 + name_len + rec_len], size)
            rpos = 0
            while rpos < len(records):
                total += records[rpos] == 0x05
                rpos += 9 + struct.unpack_from('<Q', records, rpos + 1)[0]
        pos = end
    return total


TOPICS = {JS: JointState, WRENCH: WrenchStamped,
          COMMANDS: Float64MultiArray}


def missing(sent, got):
    """Describe which sent messages are not in the bag (for failure messages)."""
    out = {}
    for topic, values in sent.items():
        have = {repr(v) for _, v in got.get(topic, [])}
        lost = [i for i, v in enumerate(values) if repr(v) not in have]
        out[topic] = f'{len(lost)} lost' + (f': {lost[:3]}...{lost[-3:]}' if lost else '')
    return out


def publish_at_1khz(publishers, start, stop):
    sent = {topic: [] for topic in TOPICS}
    t0 = time.perf_counter()
    for i in range(start, stop):
        for (topic, pub), msg in zip(publishers.items(), messages(i)):
            pub.publish(msg)
            sent[topic].append(plain(topic, msg))
        delay = t0 + (i - start + 1) * 1e-3 - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    return sent, time.perf_counter() - t0


def test_sigterm_closes_bag_with_every_message(ros, tmp_path):
    node, env = ros
    bag = tmp_path / 'run'
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    publishers = {t: node.create_publisher(cls, t, qos) for t, cls in TOPICS.items()}
    recorder = Recorder(env, bag, list(TOPICS))
    try:
        wait_matched(recorder, node, publishers.values())
        n = 1500
        before = time.time_ns()
        sent, elapsed = publish_at_1khz(publishers, 0, n)
        assert elapsed < 4.5  # about 1 kHz per topic (1.5 s unloaded)
        time.sleep(0.3)
        recorder.proc.send_signal(signal.SIGTERM)
        assert recorder.proc.wait(15) == 0, recorder.log()
        after = time.time_ns()
    finally:
        recorder.stop()

    assert sorted(os.listdir(bag)) == ['metadata.yaml', 'run_0.mcap']
    got, counts, hashes = read_bag(bag)
    assert counts == {t: n for t in TOPICS}, (missing(sent, got), recorder.log())
    for topic in TOPICS:
        assert [values for _, values in got[topic]] == sent[topic]
        assert hashes[topic][0] == hashes[topic][1]  # recorded type hash == rosbags' RIHS01
    with open(bag / 'metadata.yaml') as stream:
        info = yaml.safe_load(stream)['rosbag2_bagfile_information']
    assert info['message_count'] == 3 * n
    for entry in info['topics_with_message_count']:
        (offered,) = entry['topic_metadata']['offered_qos_profiles']
        assert offered['reliability'] == 'reliable' and offered['durability'] == 'volatile'
    # log time: receive time on the node clock; publish time: the sender's source timestamp
    with open(bag / 'run_0.mcap', 'rb') as stream:
        stamps = [(m.log_time, m.publish_time)
                  for _, _, m in make_reader(stream).iter_messages(log_time_order=False)]
    assert len(stamps) == 3 * n
    assert all(before <= pub <= log <= after for log, pub in stamps)
    assert sum(log > pub for log, pub in stamps) > 0.9 * len(stamps)
    assert 'closed, 4500 messages' in recorder.log()


def test_all_topics_on_sim_time_log_time_follows_clock(ros, tmp_path):
    node, env = ros
    bag = tmp_path / 'sim'
    clock_pub = node.create_publisher(Clock, '/clock', 300)
    data_pub = node.create_publisher(Float64MultiArray, COMMANDS, 300)
    recorder = Recorder(env, bag, [], 'use_sim_time:=true')  # every topic it discovers
    try:
        wait_matched(recorder, node, [clock_pub, data_pub], needed={'/clock': 2})
        sim0 = 5000 * 10 ** 9
        clock_pub.publish(Clock(clock=Time(sec=5000)))
        time.sleep(0.3)
        for i in range(1, 201):  # a 1 ms simulation step every 5 ms of wall time
            clock_pub.publish(Clock(clock=Time(sec=5000, nanosec=i * 1000000)))
            time.sleep(0.002)
            data_pub.publish(Float64MultiArray(data=[float(i)]))
            time.sleep(0.003)
        time.sleep(0.3)
        recorder.proc.send_signal(signal.SIGINT)
        assert recorder.proc.wait(15) == 0, recorder.log()
    finally:
        recorder.stop()
    got, counts, _ = read_bag(bag)
    assert counts[COMMANDS] == 200 and counts['/clock'] == 201
    assert '/rosout' not in counts and '/parameter_events' not in counts  # excluded
    assert [values for _, values in got[COMMANDS]] == [
        ([float(i)],) for i in range(1, 201)]
    assert [values for _, values in got['/clock']] == [(5000, i * 1000000) for i in range(201)]
    # The log time is the node clock, i.e. exactly the last /clock value received when the
    # message is taken: the step of message i, give or take what the recorder lags behind
    # (several steps when the machine is loaded), never the wall clock.
    steps = []
    for stamp, _ in got[COMMANDS]:
        step, rest = divmod(stamp - sim0, 1000000)
        assert rest == 0 and 0 <= step <= 200, stamp
        steps.append(step)
    assert steps == sorted(steps)
    lags = sorted(abs(step - i) for i, step in enumerate(steps, start=1))
    assert lags[len(lags) // 2] <= 10, lags


def test_sigkill_then_recover(ros, tmp_path):
    node, env = ros
    bag = tmp_path / 'killed'
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    publishers = {t: node.create_publisher(cls, t, qos) for t, cls in TOPICS.items()}
    recorder = Recorder(env, bag, list(TOPICS), 'chunk_size:=8192', 'flush_period:=0.0')
    try:
        wait_matched(recorder, node, publishers.values())
        sent, _ = publish_at_1khz(publishers, 0, 1200)
        time.sleep(0.3)
        os.killpg(recorder.proc.pid, signal.SIGKILL)
        assert recorder.proc.wait(10) == -signal.SIGKILL
    finally:
        recorder.stop()

    assert os.listdir(bag) == ['killed_0.mcap']  # no metadata.yaml, no summary
    complete = complete_chunk_messages(bag / 'killed_0.mcap')
    assert 0 < complete < 3 * 1200
    counts = recover_bag(str(bag))
    assert sum(counts.values()) >= complete
    assert sum(counts.values()) == complete
    assert sorted(os.listdir(bag)) == ['killed_0.mcap', 'killed_0.mcap.damaged', 'metadata.yaml']
    got, read_counts, _ = read_bag(bag)
    assert read_counts == counts
    for topic, values in got.items():  # each topic: exactly the first messages sent
        assert [v for _, v in values] == sent[topic][:len(values)]


def test_unresolvable_type_is_logged_once_and_skipped(ros, tmp_path, monkeypatch):
    node, _ = ros
    recorder = RecorderNode(context=node.context, parameter_overrides=[
        Parameter('output', value=str(tmp_path / 'ghost')),
        Parameter('topics', value=['/ghost', COMMANDS])])
    errors = []
    logger = recorder.get_logger()
    monkeypatch.setattr(recorder, 'get_logger', lambda: FakeLogger(logger, errors))
    monkeypatch.setattr(recorder, 'get_topic_names_and_types', lambda: [
        ('/ghost', ['ghost_msgs/msg/Nothing']), (COMMANDS, ['std_msgs/msg/Float64MultiArray']),
        ('/not_wanted', ['std_msgs/msg/String'])])
    offered = SimpleNamespace(qos_profile=QoSProfile(depth=10), topic_type_hash='INVALID')
    monkeypatch.setattr(recorder, 'get_publishers_info_by_topic', lambda topic: [offered])
    try:
        for _ in range(3):
            recorder.discover()
        assert recorder.writer.topics == {COMMANDS: 'std_msgs/msg/Float64MultiArray'}
        assert len(errors) == 1 and '/ghost' in errors[0] and 'ghost_msgs' in errors[0]
    finally:
        recorder.close()
        recorder.destroy_node()
    _, counts, _ = read_bag(tmp_path / 'ghost')
    assert counts == {COMMANDS: 0}
    # the publisher offered no hash: the installed type description's hash is recorded
    meta = yaml.safe_load((tmp_path / 'ghost' / 'metadata.yaml').read_text())
    hashes = {t['topic_metadata']['name']: t['topic_metadata']['type_description_hash']
              for t in meta['rosbag2_bagfile_information']['topics_with_message_count']}
    assert hashes == {COMMANDS: type_description_hash('std_msgs/msg/Float64MultiArray')}
    assert hashes[COMMANDS].startswith('RIHS01_')


class FakeLogger:
    def __init__(self, logger, errors):
        self._logger = logger
        self._errors = errors

    def error(self, text):
        self._errors.append(text)

    def __getattr__(self, name):
        return getattr(self._logger, name)
