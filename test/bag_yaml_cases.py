# SPDX-License-Identifier: BSD-3-Clause
"""Fixed inputs of the metadata.yaml emitter test (test/test_bag_yaml.py).

``test/data/legacy_metadata.yaml`` and ``test/data/legacy_edge_cases.yaml`` hold what the
hand-written YAML emitter of impact_qp.bag (before it became a package and used PyYAML) wrote
for exactly these inputs, one YAML document per case, in this order. Changing an input here
means the references no longer describe it: do not.
"""

RIHS = 'RIHS01_' + '0123456789abcdef' * 4
T0 = 1_700_000_000_000_000_000


def metadata_cases(meta):
    """Return ``[(name, node)]``: rosbag2 metadata built by ``meta._metadata_node``.

    :param meta: the module holding ``_TopicInfo``, ``_FileInfo``, ``_metadata_node`` and
        ``format_qos_profiles``.
    """
    class Enum:  # like rclpy's policy enums: only ``name`` is read
        def __init__(self, name):
            self.name = name

    one = meta.format_qos_profiles([{
        'history': 'keep_last', 'depth': 1000, 'reliability': 'reliable',
        'durability': 'volatile', 'deadline': None, 'lifespan': None,
        'liveliness': 'automatic', 'liveliness_lease_duration': None,
        'avoid_ros_namespace_conventions': False}])
    two = meta.format_qos_profiles([
        {'history': Enum('KEEP_ALL'), 'depth': 0, 'reliability': Enum('BEST_EFFORT'),
         'durability': Enum('TRANSIENT_LOCAL'), 'deadline': (1, 500),
         'lifespan': 2_500_000_000, 'liveliness': Enum('MANUAL_BY_TOPIC'),
         'liveliness_lease_duration': {'sec': 3, 'nsec': 4},
         'avoid_ros_namespace_conventions': True},
        {'history': None, 'depth': 7, 'deadline': {'nanoseconds': 0},
         'lifespan': 2 ** 63 - 1, 'liveliness_lease_duration': [0, 1]},
    ])
    topics = [
        meta._TopicInfo('/joint_states', 'sensor_msgs/msg/JointState', one, RIHS, 608),
        meta._TopicInfo('/force_torque_sensor_broadcaster/wrench',
                        'geometry_msgs/msg/WrenchStamped', two, '', 0),
        meta._TopicInfo('/status', 'std_msgs/msg/String', '', '', 23),
    ]
    files = [meta._FileInfo('run_0.mcap', T0, T0 + 3_000_000_000, 631),
             meta._FileInfo('run_1.mcap', 0, 0, 0)]
    return [
        ('recorded', meta._metadata_node(topics, files)),
        ('sim_time', meta._metadata_node(topics[:1], [meta._FileInfo('b_0.mcap', 0, 0, 1)])),
        ('empty', meta._metadata_node([], [])),
        ('no_messages', meta._metadata_node(topics[2:], [meta._FileInfo('e_0.mcap', 0, 0, 0)])),
    ]


def edge_cases():
    """Return YAML nodes with scalars that need quoting, empty and nested collections."""
    return [
        {'empty': '', 'none': None, 'list': [], 'map': {}, 'true_text': 'true',
         'yes_text': 'yes', 'int_text': '123', 'float_text': '1.5', 'colon': 'a: b', 'dash': '- x',
         'hash': '#c', 'tilde': '~', 'null_text': 'null', 'trailing': 'x ', 'leading': ' x',
         'quote': "it's", 'double': 'say "hi"', 'unicode': 'ünïcode', 'newline': 'a\nb',
         'tab': 'a\tb', 'long': 'word ' * 40 + 'end', 'path': '/a/b_c-d.e',
         'bool': True, 'bool_false': False, 'int': -42, 'big': 2 ** 63 - 1, 'float': 0.25,
         'nested': [[1, 2], [], {}, {'k': [3, {'z': None}]}, 'plain', ''],
         'deep': {'a': {'b': {'c': ['d']}}, 'e': {}}},
        [{'history': 'keep_last', 'depth': 1}],
        [],
        {},
        ['a', ['b', ['c']], {'d': 'e', 'f': []}],
    ]
