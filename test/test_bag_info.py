# SPDX-License-Identifier: BSD-3-Clause
"""`impact_qp bag-info BAG` prints what `ros2 bag info` prints, from the bag's metadata."""

from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from std_msgs.msg import String

from impact_qp.bag import BagWriter, format_qos_profiles
from impact_qp.bag.info import bag_info, main

QOS = format_qos_profiles([{'history': 'keep_last', 'depth': 10, 'reliability': 'reliable',
                            'durability': 'volatile'}])


def test_bag_info_lists_every_topic_with_its_count(tmp_path, capsys):
    bag = tmp_path / 'bag'
    writer = BagWriter(str(bag))
    writer.add_topic('/a', 'std_msgs/msg/String', QOS)
    writer.add_topic('/b', 'std_msgs/msg/String', QOS)
    t0 = 1_700_000_000 * 10 ** 9
    for i in range(5):
        writer.write('/a', serialize_message(String(data=f'a{i}')), t0 + i * 10 ** 9, t0)
    writer.write('/b', serialize_message(String(data='b')), t0 + 2 * 10 ** 9, t0)
    writer.close()
    text = bag_info(str(bag))
    with AnyReader([bag]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        duration_ns = reader.end_time - 1 - reader.start_time    # rosbags: end exclusive
    assert counts == {'/a': 5, '/b': 1}
    assert 'Messages:          6' in text
    assert 'Topic: /a | Type: std_msgs/msg/String | Count: 5 | Serialization Format: cdr' in text
    assert 'Topic: /b | Type: std_msgs/msg/String | Count: 1 | Serialization Format: cdr' in text
    assert f'Duration:          {duration_ns / 1e9:.9f}s' in text and duration_ns == 4 * 10 ** 9
    assert 'Nov 14 2023 22:13:20.000000000 (1700000000.000000000)' in text   # Start, UTC
    assert main([str(bag)]) == 0 and 'Topic information:' in capsys.readouterr().out
    assert main([str(tmp_path / 'missing')]) == 1
    assert 'no metadata.yaml' in capsys.readouterr().err
