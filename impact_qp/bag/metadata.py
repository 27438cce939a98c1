# SPDX-License-Identifier: BSD-3-Clause
"""rosbag2's ``metadata.yaml`` (version 9, as Jazzy writes it) and the offered-QoS YAML.

The YAML is written in the style of yaml-cpp, which rosbag2 uses: block style, two-space
indentation, sequences indented under their key.
"""

import dataclasses
import os
from typing import Any, Dict, Iterable, List, Mapping, Sequence

import yaml

from impact_qp.bag.errors import BagError

METADATA_FILENAME = 'metadata.yaml'
METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
#: rmw's RMW_DURATION_INFINITE as (sec, nsec), as rosbag2 writes it.
INFINITE_DURATION = (9223372036, 854775807)
_INT64_MAX = 2 ** 63 - 1


# --------------------------------------------------------------------------------------------
# YAML in the style of yaml-cpp (PyYAML, block style, two-space indentation)
# --------------------------------------------------------------------------------------------

class _YamlCppDumper(yaml.SafeDumper):
    """PyYAML's safe dumper, writing the way yaml-cpp (rosbag2's YAML library) does.

    Block style with two-space indentation, sequences indented under their key, ``~`` for
    null, plain scalars where YAML allows them and double quotes otherwise (``""`` for an empty
    string, ``"true"`` for the text true), no anchors and aliases, no line folding.
    """

    def increase_indent(self, flow: bool = False, indentless: bool = False) -> None:
        super().increase_indent(flow, False)  # "key:\n  - item", not "key:\n- item"

    def choose_scalar_style(self) -> str:
        style = super().choose_scalar_style()
        return '"' if style == "'" else style

    def ignore_aliases(self, data: Any) -> bool:
        return True


_YamlCppDumper.add_representer(
    type(None), lambda dumper, _: dumper.represent_scalar('tag:yaml.org,2002:null', '~'))
_YamlCppDumper.add_representer(tuple, yaml.SafeDumper.represent_list)


def _dump_yaml(node: Any) -> str:
    """Return ``node`` as YAML text in yaml-cpp's style, without the final newline."""
    text = yaml.dump(node, Dumper=_YamlCppDumper, default_flow_style=False, sort_keys=False,
                     allow_unicode=True, width=1 << 30, indent=2)
    return text[:-1] if text.endswith('\n') else text


def _duration(value: Any) -> Dict[str, int]:
    """Convert nanoseconds, ``(sec, nsec)`` or ``{'sec', 'nsec'}`` to rosbag2's mapping."""
    if isinstance(value, Mapping):
        if 'nanoseconds' in value:
            value = int(value['nanoseconds'])
        else:
            return {'sec': int(value.get('sec', 0)), 'nsec': int(value.get('nsec', 0))}
    if isinstance(value, (tuple, list)):
        return {'sec': int(value[0]), 'nsec': int(value[1])}
    if value is None or int(value) >= _INT64_MAX:
        return {'sec': INFINITE_DURATION[0], 'nsec': INFINITE_DURATION[1]}
    return {'sec': int(value) // 1000000000, 'nsec': int(value) % 1000000000}


def _policy(value: Any, default: str) -> str:
    if value is None:
        return default
    name = getattr(value, 'name', value)
    return str(name).lower()


def format_qos_profiles(profiles: Iterable[Mapping[str, Any]]) -> str:
    """
    Format offered QoS profiles as the YAML string rosbag2 Jazzy stores in a channel.

    Each profile is a mapping with ``history``, ``depth``, ``reliability``, ``durability``,
    ``deadline``, ``lifespan``, ``liveliness``, ``liveliness_lease_duration`` and
    ``avoid_ros_namespace_conventions``. Policies may be strings (``'reliable'``) or enums whose
    ``name`` gives it (rclpy's ``ReliabilityPolicy.RELIABLE``); durations may be nanoseconds,
    ``(sec, nsec)`` or ``{'sec', 'nsec'}`` (``None`` means infinite).
    """
    nodes = []
    for profile in profiles:
        nodes.append({
            'history': _policy(profile.get('history'), 'unknown'),
            'depth': int(profile.get('depth', 0)),
            'reliability': _policy(profile.get('reliability'), 'unknown'),
            'durability': _policy(profile.get('durability'), 'unknown'),
            'deadline': _duration(profile.get('deadline')),
            'lifespan': _duration(profile.get('lifespan')),
            'liveliness': _policy(profile.get('liveliness'), 'unknown'),
            'liveliness_lease_duration': _duration(profile.get('liveliness_lease_duration')),
            'avoid_ros_namespace_conventions': bool(
                profile.get('avoid_ros_namespace_conventions', False)),
        })
    return _dump_yaml(nodes)


def _parse_qos_yaml(text: str) -> List[Any]:
    if not text or not text.strip():
        return []
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise BagError(f'offered_qos_profiles is not valid YAML: {err}') from None
    if value is None:
        return []
    if not isinstance(value, list):
        raise BagError('offered_qos_profiles must be a YAML sequence of QoS profiles')
    return value


# --------------------------------------------------------------------------------------------
# metadata.yaml
# --------------------------------------------------------------------------------------------

@dataclasses.dataclass
class _TopicInfo:
    name: str
    type: str
    qos_yaml: str
    type_hash: str
    count: int = 0


@dataclasses.dataclass
class _FileInfo:
    path: str
    start_ns: int
    end_ns: int
    count: int


def _metadata_node(topics: Sequence[_TopicInfo], files: Sequence[_FileInfo]) -> Dict[str, Any]:
    counted = [f for f in files if f.count]
    total = sum(f.count for f in files)
    start = min((f.start_ns for f in counted), default=_INT64_MAX)
    end = max((f.end_ns for f in counted), default=start)
    return {
        'version': METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': end - start if counted else 0},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': total,
        'topics_with_message_count': [
            {
                'topic_metadata': {
                    'name': t.name,
                    'type': t.type,
                    'serialization_format': 'cdr',
                    'offered_qos_profiles': _parse_qos_yaml(t.qos_yaml),
                    'type_description_hash': t.type_hash,
                },
                'message_count': t.count,
            } for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f.path for f in files],
        'files': [
            {
                'path': f.path,
                'starting_time': {
                    'nanoseconds_since_epoch': f.start_ns if f.count else _INT64_MAX},
                'duration': {'nanoseconds': f.end_ns - f.start_ns if f.count else 0},
                'message_count': f.count,
            } for f in files],
        'custom_data': None,
        'ros_distro': ROS_DISTRO,
    }


def _write_metadata_file(bag_dir: str, node: Mapping[str, Any]) -> str:
    path = os.path.join(bag_dir, METADATA_FILENAME)
    tmp = path + '.tmp'
    text = _dump_yaml({'rosbag2_bagfile_information': node}) + '\n'
    with open(tmp, 'w', encoding='utf-8') as stream:
        stream.write(text)
        stream.flush()
        os.fsync(stream.fileno())
    os.replace(tmp, path)
    return path
