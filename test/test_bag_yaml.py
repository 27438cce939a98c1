# SPDX-License-Identifier: BSD-3-Clause
"""metadata.yaml written with PyYAML: the same document as the former hand-written emitter.

The references in test/data/ are what impact_qp.bag wrote, before it used PyYAML, for the
fixed inputs of test/bag_yaml_cases.py. rosbag2 (yaml-cpp) reads these documents; so does
rosbags, whose reader is checked on a bag written now.
"""

import io
import os
import pathlib

from bag_yaml_cases import edge_cases, metadata_cases
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability, QosHistory, QosReliability
from ruamel.yaml import YAML
from std_msgs.msg import String
import yaml

import impact_qp.bag as bagmod
from impact_qp.bag import metadata as bagmeta

DATA = pathlib.Path(__file__).resolve().parent / 'data'


def reference(name):
    """The documents of a reference file, as text, in order."""
    docs = (DATA / name).read_text(encoding='utf-8').split('\n---\n')
    assert docs[-1] == ''
    return docs[:-1]


def yaml12(text):
    """Parse as YAML 1.2 (ruamel, the loader of rosbags; yaml-cpp reads YAML 1.2 too)."""
    return YAML(typ='safe', pure=True).load(io.StringIO(text))


def test_metadata_documents_equal_the_former_emitter_output():
    cases = metadata_cases(bagmeta)
    old_docs = reference('legacy_metadata.yaml')
    assert len(old_docs) == len(cases) == 4
    for (name, node), old in zip(cases, old_docs):
        new = bagmeta._dump_yaml({'rosbag2_bagfile_information': node})
        assert yaml.safe_load(new) == yaml.safe_load(old), name
        assert yaml12(new) == yaml12(old), name
        assert new == old, name  # byte for byte, too, for rosbag2's metadata


def test_scalars_and_collections_parse_as_the_former_emitter_wrote_them():
    cases = edge_cases()
    old_docs = reference('legacy_edge_cases.yaml')
    assert len(old_docs) == len(cases)
    for node, old in zip(cases, old_docs):
        new = bagmeta._dump_yaml(node)
        assert yaml.safe_load(new) == yaml.safe_load(old) == node
        assert yaml12(new) == yaml12(old) == node
    text = bagmeta._dump_yaml(cases[0])
    for line in ('empty: ""', 'none: ~', 'true_text: "true"', 'int_text: "123"',
                 'colon: "a: b"', 'trailing: "x "', 'newline: "a\\nb"', 'list: []', 'map: {}',
                 'nested:\n  - - 1\n    - 2\n  - []'):
        assert line in text, line
    shared = {'sec': 1, 'nsec': 2}
    assert '&' not in bagmeta._dump_yaml([{'deadline': shared, 'lifespan': shared}])


def test_metadata_value_types_rosbag2_reads():
    """Version 9: QoS profiles a sequence of mappings (the channel keeps them as a string),
    times and counts integers in nanoseconds, the hash a string, custom_data null."""
    _, node = metadata_cases(bagmeta)[0]
    node = yaml.safe_load(bagmeta._dump_yaml({'rosbag2_bagfile_information': node}))[
        'rosbag2_bagfile_information']
    assert list(node) == [
        'version', 'storage_identifier', 'duration', 'starting_time', 'message_count',
        'topics_with_message_count', 'compression_format', 'compression_mode',
        'relative_file_paths', 'files', 'custom_data', 'ros_distro']
    assert node['version'] == 9 and node['custom_data'] is None
    for key, inner in (('duration', 'nanoseconds'), ('starting_time', 'nanoseconds_since_epoch')):
        assert isinstance(node[key][inner], int)
    for entry in node['topics_with_message_count']:
        meta = entry['topic_metadata']
        assert list(meta) == ['name', 'type', 'serialization_format', 'offered_qos_profiles',
                              'type_description_hash']
        assert isinstance(meta['type_description_hash'], str)
        assert isinstance(meta['offered_qos_profiles'], list)
        for profile in meta['offered_qos_profiles']:
            assert isinstance(profile['history'], str) and isinstance(profile['depth'], int)
            assert all(isinstance(v, int) for v in profile['deadline'].values())
    for entry in node['files']:
        assert isinstance(entry['starting_time']['nanoseconds_since_epoch'], int)
        assert isinstance(entry['duration']['nanoseconds'], int)


def test_rosbags_reads_a_bag_written_now(tmp_path):
    path = tmp_path / 'now'
    qos = bagmod.format_qos_profiles([{
        'history': 'keep_last', 'depth': 10, 'reliability': 'best_effort',
        'durability': 'transient_local', 'deadline': None, 'lifespan': None,
        'liveliness': 'automatic', 'liveliness_lease_duration': None}])
    with bagmod.BagWriter(str(path)) as writer:
        writer.add_topic('/status', 'std_msgs/msg/String', qos)
        writer.add_topic('/quiet', 'std_msgs/msg/String', '')
        for i in range(5):
            writer.write('/status', serialize_message(String(data=f'm{i}')), 1000 + i)
    with AnyReader([path]) as reader:
        assert reader.message_count == 5 and reader.start_time == 1000
        connections = {c.topic: c for c in reader.connections}
        assert {t: c.msgcount for t, c in connections.items()} == {'/status': 5, '/quiet': 0}
        assert connections['/status'].digest == bagmod.type_description_hash(
            'std_msgs/msg/String')
        (profile,) = connections['/status'].ext.offered_qos_profiles
        assert (profile.history, profile.depth, profile.reliability, profile.durability) == (
            QosHistory.KEEP_LAST, 10, QosReliability.BEST_EFFORT,
            QosDurability.TRANSIENT_LOCAL)
        assert connections['/quiet'].ext.offered_qos_profiles == []
        got = [reader.deserialize(raw, conn.msgtype).data
               for conn, _, raw in reader.messages()]
    assert got == [f'm{i}' for i in range(5)]
    with open(os.path.join(path, 'metadata.yaml'), encoding='utf-8') as stream:
        text = stream.read()
    assert yaml.safe_load(text) == yaml12(text)


def test_every_former_public_name_is_still_importable():
    for name in ('BagError', 'BagWriter', 'DAMAGED_SUFFIX', 'INFINITE_DURATION', 'LIBRARY',
                 'METADATA_FILENAME', 'METADATA_VERSION', 'ROS_DISTRO', 'RecoveryResult',
                 'format_qos_profiles', 'main', 'message_definition',
                 'message_definition_with_encoding', 'rebuild_metadata', 'recover_bag',
                 'type_description_hash', 'type_description_hash_of'):
        assert hasattr(bagmod, name), name
    assert set(bagmod.__all__) <= set(dir(bagmod))
