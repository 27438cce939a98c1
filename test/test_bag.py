# SPDX-License-Identifier: BSD-3-Clause
"""Tests of impact_qp.bag: definitions, writing, reading back, truncation and recovery."""

import os
import random
import shutil
import struct
import subprocess
import sys

from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import pytest
from rclpy.serialization import serialize_message
from rosbags.rosbag2 import Reader
from rosbags.typesys import get_types_from_msg, get_typestore, Stores
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
import yaml
import zstandard

import impact_qp
from impact_qp import bag as bagmod
from impact_qp.bag import (
    BagError, BagWriter, format_qos_profiles, main, message_definition, rebuild_metadata,
    recover_bag, type_description_hash)

DELIM = '=' * 80 + '\n'
SHARE = os.path.join(sys.prefix, 'share')
QOS = format_qos_profiles([{
    'history': 'keep_last', 'depth': 1000, 'reliability': 'reliable',
    'durability': 'volatile', 'deadline': None, 'lifespan': None, 'liveliness': 'automatic',
    'liveliness_lease_duration': None, 'avoid_ros_namespace_conventions': False}])
TOPICS = {
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/ft_sensor/wrench': 'geometry_msgs/msg/WrenchStamped',
    '/clock': 'rosgraph_msgs/msg/Clock',
    '/effort_controller/commands': 'std_msgs/msg/Float64MultiArray',
    '/status': 'std_msgs/msg/String',
}
JOINTS = ['shoulder_pan', 'shoulder_lift', 'elbow', 'wrist_1', 'wrist_2', 'wrist_3']


def msg_file(type_name):
    pkg, _, name = type_name.split('/')
    with open(os.path.join(SHARE, pkg, 'msg', name + '.msg'), 'rb') as stream:
        return stream.read().decode()


def make_message(topic, i, rng):
    """Return (message, plain values to compare) for message number i of a topic."""
    stamp = Time(sec=1000 + i // 1000, nanosec=(i % 1000) * 1000000)
    if topic == '/joint_states':
        values = [rng.uniform(-3, 3) for _ in range(18)]
        msg = JointState(name=JOINTS, position=values[:6], velocity=values[6:12],
                         effort=values[12:])
        msg.header.stamp = stamp
        msg.header.frame_id = 'base_link'
        return msg, (JOINTS, values, stamp.sec, stamp.nanosec)
    if topic == '/ft_sensor/wrench':
        values = [rng.uniform(-100, 100) for _ in range(6)]
        msg = WrenchStamped()
        msg.header.stamp = stamp
        msg.header.frame_id = 'tool0'
        w = msg.wrench
        w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z = values
        return msg, ('tool0', values)
    if topic == '/clock':
        return Clock(clock=stamp), (stamp.sec, stamp.nanosec)
    if topic == '/effort_controller/commands':
        values = [rng.uniform(-25, 25) for _ in range(6)]
        msg = Float64MultiArray(data=values)
        msg.layout.dim = [MultiArrayDimension(label='joints', size=6, stride=6)]
        return msg, (values, 'joints')
    text = f'status {i} ünïcode'
    return String(data=text), (text,)


def plain(topic, msg):
    """Return the comparable values of a decoded message (rosbags or mcap_ros2 objects)."""
    if topic == '/joint_states':
        values = list(msg.position) + list(msg.velocity) + list(msg.effort)
        return (list(msg.name), values, msg.header.stamp.sec, msg.header.stamp.nanosec)
    if topic == '/ft_sensor/wrench':
        f, t = msg.wrench.force, msg.wrench.torque
        return (msg.header.frame_id, [f.x, f.y, f.z, t.x, t.y, t.z])
    if topic == '/clock':
        return (msg.clock.sec, msg.clock.nanosec)
    if topic == '/effort_controller/commands':
        return (list(msg.data), msg.layout.dim[0].label)
    return (msg.data,)


def write_bag(path, counts, chunk_size=1024 * 1024, compression='zstd', seed=1):
    """Write a bag; return {topic: [(log_ns, publish_ns, values), ...]} in write order."""
    rng = random.Random(seed)
    sent = {topic: [] for topic in TOPICS}
    writer = BagWriter(path, chunk_size=chunk_size, compression=compression)
    for topic, type_name in TOPICS.items():
        writer.add_topic(topic, type_name, QOS)
    t0 = 1_700_000_000_000_000_000
    order = [t for t in TOPICS for _ in range(counts[t])]
    rng.shuffle(order)
    index = dict.fromkeys(TOPICS, 0)
    for k, topic in enumerate(order):
        msg, values = make_message(topic, index[topic], rng)
        index[topic] += 1
        log_ns = t0 + k * 1_000_000
        pub_ns = log_ns - 250_000
        writer.write(topic, serialize_message(msg), log_ns, pub_ns)
        sent[topic].append((log_ns, pub_ns, values))
    writer.close()
    return sent


def walk_chunks(path):
    """Parse MCAP chunk records independently of mcap: [(start, end, message_count)]."""
    with open(path, 'rb') as stream:
        data = stream.read()
    assert data[:8] == b'\x89MCAP0\r\n'
    chunks = []
    pos = 8
    while pos + 9 <= len(data):
        opcode = data[pos]
        (length,) = struct.unpack_from('<Q', data, pos + 1)
        end = pos + 9 + length
        if opcode == 0x06 and end <= len(data):
            body = data[pos + 9:end]
            (size,) = struct.unpack_from('<Q', body, 16)
            (name_len,) = struct.unpack_from('<I', body, 28)
            compression = body[32:32 + name_len].decode()
            offset = 32 + name_len
            (rec_len,) = struct.unpack_from('<Q', body, offset)
            records = body[offset + 8:offset + 8 + rec_len]
            if compression == 'zstd':
                records = zstandard.ZstdDecompressor().decompress(records, size)
            assert compression in ('zstd', '')
            count, rpos = 0, 0
            while rpos < len(records):
                (rlen,) = struct.unpack_from('<Q', records, rpos + 1)
                count += records[rpos] == 0x05
                rpos += 9 + rlen
            chunks.append((pos, end, count))
        if opcode == 0x02:  # footer
            break
        pos = end
    return chunks


def read_rosbags(path):
    """Read a bag with rosbags, types built only from the bag's own definitions."""
    store = get_typestore(Stores.EMPTY)
    out = {}
    with Reader(path) as reader:
        for conn in reader.connections:
            store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        for conn, stamp, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            out.setdefault(conn.topic, []).append((stamp, plain(conn.topic, msg)))
        counts = {c.topic: c.msgcount for c in reader.connections}
        hashes = {c.msgtype: store.hash_rihs01(c.msgtype) for c in reader.connections}
    return out, counts, hashes


# -------------------------------------------------------------------------------------------
# Message definitions
# -------------------------------------------------------------------------------------------

def test_joint_state_definition_is_rosbag2_concatenation():
    text = message_definition('sensor_msgs/msg/JointState')
    expected = (msg_file('sensor_msgs/msg/JointState')
                + '\n' + DELIM + 'MSG: std_msgs/Header\n' + msg_file('std_msgs/msg/Header')
                + '\n' + DELIM + 'MSG: builtin_interfaces/Time\n'
                + msg_file('builtin_interfaces/msg/Time'))
    assert text == expected
    # comments and blank lines are kept, and the short form pkg/msg/Type is accepted
    assert text.startswith('# This is a message that holds data to describe the state')
    assert '\n\nstd_msgs/Header header\n' in text
    assert message_definition('sensor_msgs/JointState') == text


def test_nested_definitions_depth_first_sorted():
    wrench = message_definition('geometry_msgs/msg/WrenchStamped')
    expected = (msg_file('geometry_msgs/msg/WrenchStamped')
                + '\n' + DELIM + 'MSG: geometry_msgs/Wrench\n'
                + msg_file('geometry_msgs/msg/Wrench')
                + '\n' + DELIM + 'MSG: geometry_msgs/Vector3\n'
                + msg_file('geometry_msgs/msg/Vector3')
                + '\n' + DELIM + 'MSG: std_msgs/Header\n' + msg_file('std_msgs/msg/Header')
                + '\n' + DELIM + 'MSG: builtin_interfaces/Time\n'
                + msg_file('builtin_interfaces/msg/Time'))
    assert wrench == expected
    multi = message_definition('std_msgs/msg/Float64MultiArray')
    assert [line for line in multi.splitlines() if line.startswith('MSG: ')] == [
        'MSG: std_msgs/MultiArrayLayout', 'MSG: std_msgs/MultiArrayDimension']
    assert message_definition('std_msgs/msg/String') == msg_file('std_msgs/msg/String')


def test_definition_parsing_rules_of_rosbag2(tmp_path, monkeypatch):
    share = tmp_path / 'share'
    (share / 'fake_msgs' / 'msg').mkdir(parents=True)
    (share / 'other_msgs' / 'msg').mkdir(parents=True)
    outer = ('# fake_msgs/Bogus commented_out\n'
             'int32 CONSTANT=3\n'
             'string<=5 bounded\n'
             '\n'
             '  Inner[] items   # relative name, unbounded array\n'
             'other_msgs/Zeta[<=3] zetas\n'
             'other_msgs/msg/Alpha alpha\n'
             'Inner again\n')
    (share / 'fake_msgs' / 'msg' / 'Outer.msg').write_bytes(outer.encode())
    (share / 'fake_msgs' / 'msg' / 'Inner.msg').write_bytes(b'float64 x\r\nother_msgs/Zeta z\n')
    (share / 'other_msgs' / 'msg' / 'Zeta.msg').write_bytes(b'uint8[4] data')
    (share / 'other_msgs' / 'msg' / 'Alpha.msg').write_bytes(b'bool flag\n')
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    text = message_definition('fake_msgs/msg/Outer')
    # std::set order: 'fake_msgs/Inner' < 'other_msgs/Zeta' < 'other_msgs/msg/Alpha';
    # Zeta is reached first through Inner, and '\r\n' is kept as it is
    assert text == (outer
                    + '\n' + DELIM + 'MSG: fake_msgs/Inner\nfloat64 x\r\nother_msgs/Zeta z\n'
                    + '\n' + DELIM + 'MSG: other_msgs/Zeta\nuint8[4] data'
                    + '\n' + DELIM + 'MSG: other_msgs/msg/Alpha\nbool flag\n')


def test_idl_fallback_when_msg_file_missing(tmp_path, monkeypatch):
    msg_dir = tmp_path / 'share' / 'idl_msgs' / 'msg'
    msg_dir.mkdir(parents=True)
    only = ('#include "idl_msgs/msg/Dep.idl"\n\nmodule idl_msgs {\n  module msg {\n'
            '    struct Only {\n      idl_msgs::msg::Dep d;\n    };\n  };\n};\n')
    dep = ('module idl_msgs {\n  module msg {\n    struct Dep {\n      double x;\n    };\n'
           '  };\n};\n')
    (msg_dir / 'Only.idl').write_text(only)
    (msg_dir / 'Dep.idl').write_text(dep)
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    assert bagmod.message_definition_with_encoding('idl_msgs/msg/Only') == (
        'ros2idl', DELIM + 'IDL: idl_msgs/msg/Only\n' + only
        + '\n' + DELIM + 'IDL: idl_msgs/msg/Dep\n' + dep)
    with pytest.raises(BagError, match='Only.msg'):
        message_definition('idl_msgs/msg/Only')


def test_unknown_type_names_type_and_directories(tmp_path, monkeypatch):
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(tmp_path))
    with pytest.raises(BagError) as info:
        message_definition('nonexistent_msgs/msg/Thing')
    assert 'nonexistent_msgs/msg/Thing' in str(info.value)
    assert str(tmp_path) in str(info.value) and sys.prefix in str(info.value)
    with pytest.raises(BagError, match='not understood'):
        message_definition('not a type')


def test_qos_yaml_is_yaml_cpp_style():
    assert QOS == (
        '- history: keep_last\n  depth: 1000\n  reliability: reliable\n'
        '  durability: volatile\n  deadline:\n    sec: 9223372036\n    nsec: 854775807\n'
        '  lifespan:\n    sec: 9223372036\n    nsec: 854775807\n  liveliness: automatic\n'
        '  liveliness_lease_duration:\n    sec: 9223372036\n    nsec: 854775807\n'
        '  avoid_ros_namespace_conventions: false')
    assert format_qos_profiles([]) == '[]'


# -------------------------------------------------------------------------------------------
# Writing and reading back
# -------------------------------------------------------------------------------------------

COUNTS = {'/joint_states': 400, '/ft_sensor/wrench': 300, '/clock': 250,
          '/effort_controller/commands': 120, '/status': 37}


def test_round_trip_rosbags_and_mcap(tmp_path):
    path = str(tmp_path / 'run1')
    sent = write_bag(path, COUNTS, chunk_size=32 * 1024)
    assert sorted(os.listdir(path)) == ['metadata.yaml', 'run1_0.mcap']

    # rosbags, with types built only from the definitions stored in the bag
    got, counts, hashes = read_rosbags(path)
    assert counts == COUNTS
    for topic, messages in sent.items():
        assert [stamp for stamp, _ in got[topic]] == [log for log, _, _ in messages]
        assert [values for _, values in got[topic]] == [values for _, _, values in messages]
    for type_name in TOPICS.values():  # .json hash of the installed type == rosbags' hash
        assert hashes[type_name] == type_description_hash(type_name)

    # mcap's reader and the mcap_ros2 decoder
    decoded = {topic: [] for topic in TOPICS}
    with open(os.path.join(path, 'run1_0.mcap'), 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        summary = reader.get_summary()
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            decoded[channel.topic].append(
                (message.log_time, message.publish_time, message.sequence,
                 plain(channel.topic, msg)))
    assert header.profile == 'ros2' and header.library.startswith('impact_qp/')
    assert summary.statistics.message_count == sum(COUNTS.values())
    assert len(summary.chunk_indexes) > 3
    assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert schema.encoding == 'ros2msg' and schema.name == TOPICS[channel.topic]
        assert schema.data.decode() == message_definition(schema.name)
        assert channel.metadata['offered_qos_profiles'] == QOS
        assert channel.metadata['topic_type_hash'] == type_description_hash(schema.name)
    for topic, messages in sent.items():
        assert [(log, pub, seq, values) for log, pub, seq, values in decoded[topic]] == [
            (log, pub, seq, values) for seq, (log, pub, values) in enumerate(messages)]


def test_metadata_yaml_version_9(tmp_path):
    path = str(tmp_path / 'meta')
    sent = write_bag(path, COUNTS)
    with open(os.path.join(path, 'metadata.yaml')) as stream:
        info = yaml.safe_load(stream)['rosbag2_bagfile_information']
    logs = [log for messages in sent.values() for log, _, _ in messages]
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['ros_distro'] == 'jazzy'
    assert info['message_count'] == sum(COUNTS.values())
    assert info['starting_time']['nanoseconds_since_epoch'] == min(logs)
    assert info['duration']['nanoseconds'] == max(logs) - min(logs)
    assert info['relative_file_paths'] == ['meta_0.mcap']
    assert info['files'] == [{
        'path': 'meta_0.mcap', 'starting_time': {'nanoseconds_since_epoch': min(logs)},
        'duration': {'nanoseconds': max(logs) - min(logs)},
        'message_count': sum(COUNTS.values())}]
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert info['custom_data'] is None
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {name: t['message_count'] for name, t in topics.items()} == COUNTS
    for name, entry in topics.items():
        meta = entry['topic_metadata']
        assert meta['type'] == TOPICS[name] and meta['serialization_format'] == 'cdr'
        assert meta['offered_qos_profiles'] == yaml.safe_load(QOS)
        assert meta['type_description_hash'].startswith('RIHS01_')
    # rebuilding from the MCAP alone gives the same file, byte for byte
    with open(os.path.join(path, 'metadata.yaml'), 'rb') as stream:
        original = stream.read()
    os.remove(os.path.join(path, 'metadata.yaml'))
    assert rebuild_metadata(path) == COUNTS
    with open(os.path.join(path, 'metadata.yaml'), 'rb') as stream:
        assert stream.read() == original


def test_lz4_and_empty_topic(tmp_path):
    path = str(tmp_path / 'lz4bag')
    counts = dict(COUNTS, **{'/status': 0})
    sent = write_bag(path, counts, chunk_size=8192, compression='lz4')
    got, got_counts, _ = read_rosbags(path)
    assert got_counts == counts and '/status' not in got
    assert [v for _, v in got['/clock']] == [v for _, _, v in sent['/clock']]


def test_writer_errors_and_idempotent_close(tmp_path):
    (tmp_path / 'full').mkdir()
    (tmp_path / 'full' / 'x').write_text('x')
    with pytest.raises(BagError, match='not empty'):
        BagWriter(str(tmp_path / 'full'))
    writer = BagWriter(str(tmp_path / 'ok'), storage_name='custom')
    assert writer.mcap_path.endswith('custom_0.mcap')
    writer.add_topic('/status', 'std_msgs/msg/String')
    assert writer.add_topic('/status', 'std_msgs/msg/String') == 1
    with pytest.raises(BagError, match='already registered'):
        writer.add_topic('/status', 'std_msgs/msg/Float64')
    with pytest.raises(BagError, match='not registered'):
        writer.write('/other', b'\x00\x01\x00\x00', 1)
    with pytest.raises(BagError):
        writer.add_topic('/bad', 'nonexistent_msgs/msg/Thing')
    writer.write('/status', serialize_message(String(data='a')), 10, 5)
    writer.close()
    writer.close()
    with pytest.raises(BagError, match='closed'):
        writer.write('/status', serialize_message(String(data='b')), 11)
    _, counts, _ = read_rosbags(str(tmp_path / 'ok'))
    assert counts == {'/status': 1}


def test_close_from_signal_handler_during_write(tmp_path, monkeypatch):
    writer = BagWriter(str(tmp_path / 'sig'))
    writer.add_topic('/status', 'std_msgs/msg/String')
    inner = writer._writer
    real_add = inner.add_message

    def interrupted(**kwargs):  # a signal handler runs close() in the middle of a write
        writer.close()
        assert not writer.closed  # deferred until the write is complete
        real_add(**kwargs)

    monkeypatch.setattr(inner, 'add_message', interrupted)
    writer.write('/status', serialize_message(String(data='last words')), 42)
    assert writer.closed
    got, counts, _ = read_rosbags(str(tmp_path / 'sig'))
    assert counts == {'/status': 1} and got['/status'] == [(42, ('last words',))]


# -------------------------------------------------------------------------------------------
# Truncation and recovery
# -------------------------------------------------------------------------------------------

def test_recover_truncated_bag_at_many_offsets(tmp_path):
    source = str(tmp_path / 'src')
    counts = {'/joint_states': 600, '/ft_sensor/wrench': 600, '/clock': 300,
              '/effort_controller/commands': 200, '/status': 50}
    sent = write_bag(source, counts, chunk_size=16 * 1024)
    mcap_path = os.path.join(source, 'src_0.mcap')
    chunks = walk_chunks(mcap_path)
    assert len(chunks) >= 10 and sum(c for _, _, c in chunks) == sum(counts.values())
    with open(mcap_path, 'rb') as stream:
        full = stream.read()
    with open(mcap_path, 'rb') as stream:  # our walker agrees with the chunk index
        index = make_reader(stream).get_summary().chunk_indexes
    assert [(c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in index] == [
        (start, end) for start, end, _ in chunks]
    sent_all = sorted((log, topic, values) for topic, messages in sent.items()
                      for log, _, values in messages)

    cuts = [chunks[0][1],                    # exactly at the end of the first chunk
            chunks[0][1] + 7,                # inside the first chunk's message indexes
            (chunks[3][0] + chunks[3][1]) // 2,  # in the middle of a chunk
            chunks[5][0] + 3,                # inside a chunk's record header
            chunks[-1][1] - 1,               # one byte short of the last chunk
            len(full) - 30]                  # inside the summary (footer missing)
    for k, cut in enumerate(cuts):
        bag = tmp_path / f'cut{k}'
        bag.mkdir()
        (bag / f'cut{k}_0.mcap').write_bytes(full[:cut])
        expected = sum(c for _, end, c in chunks if end <= cut)
        result = recover_bag(str(bag))
        assert sum(result.values()) == expected, (k, cut)
        assert (bag / f'cut{k}_0.mcap.damaged').read_bytes() == full[:cut]
        got, got_counts, _ = read_rosbags(str(bag))
        assert got_counts == result and set(result) == set(TOPICS)
        recovered = sorted((stamp, topic, values) for topic, msgs in got.items()
                           for stamp, values in msgs)
        assert recovered == sent_all[:expected]  # chunks hold consecutive messages

    # nothing recoverable: cut inside the first chunk; the file is left untouched
    bag = tmp_path / 'hopeless'
    bag.mkdir()
    (bag / 'hopeless_0.mcap').write_bytes(full[:chunks[0][1] - 10])
    with pytest.raises(BagError, match='nothing recoverable'):
        recover_bag(str(bag))
    assert sorted(os.listdir(bag)) == ['hopeless_0.mcap']


def test_recover_complete_bag_and_cli(tmp_path, capsys):
    path = str(tmp_path / 'whole')
    write_bag(path, COUNTS, chunk_size=16 * 1024)
    os.remove(os.path.join(path, 'metadata.yaml'))
    assert recover_bag(path) == COUNTS  # complete MCAP: only metadata.yaml is written
    assert sorted(os.listdir(path)) == ['metadata.yaml', 'whole_0.mcap']
    assert recover_bag(path) == COUNTS

    cut = str(tmp_path / 'cli')
    shutil.copytree(path, cut)
    os.remove(os.path.join(cut, 'metadata.yaml'))
    mcap_path = os.path.join(cut, 'whole_0.mcap')
    data = open(mcap_path, 'rb').read()
    chunks = walk_chunks(mcap_path)
    with open(mcap_path, 'wb') as stream:
        stream.write(data[:chunks[-1][0] + 100])
    expected = sum(c for _, end, c in chunks[:-1])
    assert len(chunks) > 3
    assert main([cut]) == 0
    out = capsys.readouterr().out
    width = max(len(topic) for topic in TOPICS)
    assert f'{"total":<{width}}  {expected}\n' in out
    assert 'damaged file kept as' in out

    garbage = tmp_path / 'garbage'
    garbage.mkdir()
    (garbage / 'garbage_0.mcap').write_bytes(b'not an mcap file at all')
    assert main([str(garbage)]) == 1
    assert 'nothing recoverable' in capsys.readouterr().err
    assert main([str(tmp_path / 'missing')]) == 1
    assert 'does not exist' in capsys.readouterr().err


def test_bag_module_imports_no_ros():
    code = ('import sys, impact_qp.bag; print(sorted(m for m in sys.modules if m.startswith('
            '("rclpy", "rosidl", "rpyutils")) or m.split(".")[0].endswith(("_msgs", '
            '"_interfaces"))))')
    root = os.path.dirname(os.path.dirname(os.path.abspath(impact_qp.__file__)))
    env = dict(os.environ, PYTHONPATH=root)  # this checkout's impact_qp, not an installed one
    out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                         text=True, timeout=20, check=True).stdout
    assert out.strip() == '[]'
