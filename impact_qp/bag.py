"""Write, recover and index rosbag2-compatible MCAP bags without ROS.

A bag is a directory holding ``metadata.yaml`` (rosbag2 metadata, version 9 as written by
Jazzy) and one MCAP file ``<name>_0.mcap`` with profile ``ros2``: one schema per message type
(encoding ``ros2msg``, the full definition text as rosbag2's ``LocalMessageDefinitionSource``
builds it), one channel per topic (message encoding ``cdr``, metadata ``offered_qos_profiles``
and ``topic_type_hash``), and the serialized CDR messages, unchanged, in compressed chunks.

The MCAP file is written without user-space buffering, chunk by chunk, so a process killed with
SIGKILL leaves every finished chunk on disk; :func:`recover_bag` turns such a file back into a
complete bag. This module imports no ROS package: message definitions are read from the
``.msg`` files of the ament prefixes.
"""

import argparse
import dataclasses
import json
import os
import re
import sys
import threading
from typing import Any, Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.writer import __version__ as _MCAP_VERSION
from mcap.writer import CompressionType, Writer
import yaml

from impact_qp import __version__ as _IMPACT_QP_VERSION
from impact_qp.core.errors import ImpactQPError

__all__ = [
    'BagError',
    'BagWriter',
    'INFINITE_DURATION',
    'format_qos_profiles',
    'main',
    'message_definition',
    'message_definition_with_encoding',
    'rebuild_metadata',
    'recover_bag',
    'RecoveryResult',
    'type_description_hash',
]

METADATA_FILENAME = 'metadata.yaml'
METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
DAMAGED_SUFFIX = '.damaged'
#: rmw's RMW_DURATION_INFINITE as (sec, nsec), as rosbag2 writes it.
INFINITE_DURATION = (9223372036, 854775807)
_INT64_MAX = 2 ** 63 - 1
_DELIMITER = '=' * 80 + '\n'
LIBRARY = f'impact_qp/{_IMPACT_QP_VERSION} (mcap-python/{_MCAP_VERSION})'

_COMPRESSIONS = {
    'zstd': CompressionType.ZSTD,
    'lz4': CompressionType.LZ4,
    'none': CompressionType.NONE,
    '': CompressionType.NONE,
}


class BagError(ImpactQPError):
    """A bag cannot be written, read, recovered or described."""


# --------------------------------------------------------------------------------------------
# Message definitions (rosbag2_cpp LocalMessageDefinitionSource, reproduced byte for byte)
# --------------------------------------------------------------------------------------------

# foo_msgs/Bar or foo_msgs/msg/Bar (rosbag2 accepts srv/ too; services are not recorded here)
_PACKAGE_TYPENAME_RE = re.compile(r'^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$')
# Field types of a .msg file. Python's re and ECMAScript std::regex agree on this pattern:
# '^' only matches at the very start of the text, later fields start after a newline.
_MSG_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+', re.ASCII)
# #include "foo_msgs/msg/Bar.idl" in .idl files
_IDL_INCLUDE_RE = re.compile(r'(?:^|\n)#include\s+(?:"|<)([a-zA-Z0-9_/]+)\.idl(?:"|>)', re.ASCII)
_PRIMITIVE_TYPES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16', 'int32',
    'uint32', 'int64', 'uint64', 'string'))


def _prefix_dirs() -> List[str]:
    """Return the ament prefixes searched for interface files, in search order."""
    dirs: List[str] = []
    for entry in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if entry and entry not in dirs:
            dirs.append(entry)
    if sys.prefix not in dirs:
        dirs.append(sys.prefix)
    return dirs


class _DefinitionNotFound(BagError):
    """An interface file is missing in every searched prefix."""


class _Resolver:
    """Build full definitions the way rosbag2's LocalMessageDefinitionSource does."""

    def __init__(self, prefixes: Sequence[str]):
        self.prefixes = list(prefixes)
        self._texts: Dict[Tuple[str, str], str] = {}

    def _load(self, type_name: str, fmt: str) -> str:
        key = (type_name, fmt)
        if key in self._texts:
            return self._texts[key]
        match = _PACKAGE_TYPENAME_RE.match(type_name)
        if match is None:
            raise BagError(
                f'message type name {type_name!r} not understood: expected pkg/msg/Type')
        package, name = match.group(1), match.group(2)
        relative = os.path.join('share', package, 'msg', name + '.' + fmt)
        for prefix in self.prefixes:
            path = os.path.join(prefix, relative)
            if os.path.isfile(path):
                with open(path, 'rb') as stream:
                    text = stream.read().decode('utf-8')
                self._texts[key] = text
                return text
        raise _DefinitionNotFound(
            f'no {relative} for message type {type_name!r} in any of '
            f'{self.prefixes} (AMENT_PREFIX_PATH, then sys.prefix)')

    @staticmethod
    def _dependencies(text: str, fmt: str, package: str) -> List[str]:
        deps = set()
        if fmt == 'msg':
            for match in _MSG_FIELD_TYPE_RE.finditer(text):
                field_type = match.group(1)
                if field_type in _PRIMITIVE_TYPES:
                    continue
                deps.add(field_type if '/' in field_type else package + '/' + field_type)
        else:
            deps.update(match.group(1) for match in _IDL_INCLUDE_RE.finditer(text))
        return sorted(deps)  # std::set<std::string> order

    def full_text(self, root_type: str, fmt: str) -> str:
        seen = set()
        tag = 'MSG' if fmt == 'msg' else 'IDL'

        def append(type_name: str, depth: int) -> str:
            if depth <= 0:
                raise BagError(f'maximum recursion depth resolving definition of {root_type}')
            text = self._load(type_name, fmt)
            match = _PACKAGE_TYPENAME_RE.match(type_name)
            result = text
            for dep in self._dependencies(text, fmt, match.group(1)):
                if dep not in seen:
                    seen.add(dep)
                    result += '\n' + _DELIMITER + f'{tag}: {dep}\n' + append(dep, depth - 1)
            return result

        if fmt == 'msg':
            return append(root_type, 50)
        return _DELIMITER + f'IDL: {root_type}\n' + append(root_type, 50)


def message_definition_with_encoding(type_name: str) -> Tuple[str, str]:
    """
    Return ``(encoding, text)`` of the full definition of ``type_name``, as rosbag2 does.

    The ``.msg`` form (encoding ``ros2msg``) is tried first; when a ``.msg`` file of the type or
    of a nested type is missing, rosbag2 falls back to the ``.idl`` files (``ros2idl``).

    :raises BagError: when neither form can be found.
    """
    resolver = _Resolver(_prefix_dirs())
    try:
        return 'ros2msg', resolver.full_text(type_name, 'msg')
    except _DefinitionNotFound as msg_error:
        try:
            return 'ros2idl', resolver.full_text(type_name, 'idl')
        except _DefinitionNotFound:
            raise BagError(str(msg_error)) from None


def type_description_hash(type_name: str) -> str:
    """
    Return the REP-2011 type hash (``RIHS01_...``) of ``pkg/msg/Type``, or ``''``.

    It is read from the ``share/<pkg>/msg/<Type>.json`` type description that rosidl installs
    next to the ``.msg`` file; an empty string means no such file was found.
    """
    match = _PACKAGE_TYPENAME_RE.match(type_name)
    if match is None:
        return ''
    full_name = f'{match.group(1)}/msg/{match.group(2)}'
    relative = os.path.join('share', match.group(1), 'msg', match.group(2) + '.json')
    for prefix in _prefix_dirs():
        path = os.path.join(prefix, relative)
        if not os.path.isfile(path):
            continue
        try:
            with open(path, 'rb') as stream:
                hashes = json.load(stream).get('type_hashes', [])
        except (OSError, ValueError, AttributeError):
            return ''
        for entry in hashes:
            if isinstance(entry, dict) and entry.get('type_name') == full_name:
                return str(entry.get('hash_string', ''))
        return ''
    return ''


def message_definition(type_name: str) -> str:
    """
    Return the full ``ros2msg`` definition of a message type, byte for byte as rosbag2 writes.

    The text is the type's own ``.msg`` file, unchanged (comments and blank lines kept),
    followed by each nested type once, depth first, the nested types of one file in sorted
    order; each nested definition comes after a newline, a line of 80 ``=`` and a line
    ``MSG: <name>`` where ``<name>`` is spelled as in the field declaration (usually
    ``pkg/Type``, e.g. ``MSG: std_msgs/Header``), as rosbag2_cpp does.

    :param type_name: ``pkg/msg/Type`` or ``pkg/Type``.
    :raises BagError: when a ``.msg`` file is missing; the message names the type and the
        searched prefixes.
    """
    return _Resolver(_prefix_dirs()).full_text(type_name, 'msg')


type_description_hash_of = type_description_hash  # name not shadowed by parameters


# --------------------------------------------------------------------------------------------
# YAML in the style of yaml-cpp (block style, two-space indentation)
# --------------------------------------------------------------------------------------------

_PLAIN_RE = re.compile(r'[A-Za-z0-9_/.\-][A-Za-z0-9_/.\-: ]*')


def _scalar(value: Any) -> str:
    if value is None:
        return '~'
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    text = str(value)
    if _PLAIN_RE.fullmatch(text) and not text.endswith(' ') and ': ' not in text:
        try:
            if yaml.safe_load(text) == text:
                return text
        except yaml.YAMLError:
            pass
    return json.dumps(text)


def _emit(node: Any, indent: int) -> List[str]:
    pad = ' ' * indent
    lines: List[str] = []
    if isinstance(node, Mapping):
        for key, value in node.items():
            if isinstance(value, Mapping) and value:
                lines.append(f'{pad}{key}:')
                lines.extend(_emit(value, indent + 2))
            elif isinstance(value, (list, tuple)) and value:
                lines.append(f'{pad}{key}:')
                lines.extend(_emit(value, indent + 2))
            else:
                lines.append(f'{pad}{key}: {_inline(value)}')
    elif isinstance(node, (list, tuple)):
        for item in node:
            if isinstance(item, (Mapping, list, tuple)) and item:
                sub = _emit(item, indent + 2)
                sub[0] = pad + '- ' + sub[0][indent + 2:]
                lines.extend(sub)
            else:
                lines.append(f'{pad}- {_inline(item)}')
    else:
        lines.append(pad + _scalar(node))
    return lines


def _inline(value: Any) -> str:
    if isinstance(value, Mapping):
        return '{}' if not value else json.dumps(value)
    if isinstance(value, (list, tuple)):
        return '[]' if not value else json.dumps(list(value))
    return _scalar(value)


def _dump_yaml(node: Any) -> str:
    if isinstance(node, (Mapping, list, tuple)) and not node:
        return _inline(node)
    return '\n'.join(_emit(node, 0))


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


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------

class _UnbufferedFile:
    """A write-only file without user-space buffer: every write reaches the kernel at once."""

    def __init__(self, path: str):
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0

    def write(self, data: bytes) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
            self._pos += written
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        """Nothing to flush: data is never buffered in the process."""

    def fsync(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class BagWriter:
    """
    Write a rosbag2 (Jazzy, MCAP storage) bag from serialized CDR messages.

    Chunks are compressed (zstd by default) and written to the file as soon as they are full
    (``chunk_size`` bytes of uncompressed records) or when :meth:`flush` is called, so a killed
    process loses at most the chunk in progress; :func:`recover_bag` repairs the rest.
    :meth:`close` writes the MCAP summary (statistics, indexes) and ``metadata.yaml``; it is
    idempotent and may be called from a signal handler, even one that interrupted a write.

    :param bag_dir: Bag directory; created, and must be empty if it exists.
    :param storage_name: Stem of the MCAP file (default: the directory's name); the file is
        ``<storage_name>_0.mcap`` as rosbag2 names it.
    :param chunk_size: Uncompressed chunk size in bytes.
    :param compression: ``'zstd'``, ``'lz4'`` or ``'none'``.
    """

    def __init__(self, bag_dir: str, storage_name: Optional[str] = None, *,
                 chunk_size: int = 1024 * 1024, compression: str = 'zstd'):
        bag_dir = os.path.abspath(os.fspath(bag_dir))
        if compression not in _COMPRESSIONS:
            raise BagError(
                f'unknown compression {compression!r}: use one of zstd, lz4, none')
        if int(chunk_size) < 1:
            raise BagError(f'chunk_size must be positive, got {chunk_size}')
        if os.path.exists(bag_dir):
            if not os.path.isdir(bag_dir):
                raise BagError(f'bag path {bag_dir} exists and is not a directory')
            if os.listdir(bag_dir):
                raise BagError(f'bag directory {bag_dir} exists and is not empty')
        else:
            os.makedirs(bag_dir)
        stem = storage_name or os.path.basename(bag_dir)
        self.path = bag_dir
        self.relative_file_path = f'{stem}_0.mcap'
        self.mcap_path = os.path.join(bag_dir, self.relative_file_path)
        self.compression = compression or 'none'
        self._file = _UnbufferedFile(self.mcap_path)
        self._writer = Writer(
            self._file, chunk_size=int(chunk_size), compression=_COMPRESSIONS[compression])
        self._writer.start(profile='ros2', library=LIBRARY)
        self._topics: Dict[str, _TopicInfo] = {}
        self._channels: Dict[str, int] = {}
        self._schemas: Dict[str, int] = {}
        self._sequences: Dict[str, int] = {}
        self._start_ns = _INT64_MAX
        self._end_ns = 0
        self._count = 0
        self._lock = threading.RLock()
        self._busy = False
        self._close_pending = False
        self._closed = False
        self.metadata_path: Optional[str] = None

    # -- state ---------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        """Whether :meth:`close` has finished the file."""
        return self._closed

    @property
    def message_counts(self) -> Dict[str, int]:
        """Messages written so far, per topic."""
        return {name: info.count for name, info in self._topics.items()}

    @property
    def topics(self) -> Dict[str, str]:
        """Registered topics and their types."""
        return {name: info.type for name, info in self._topics.items()}

    def __enter__(self) -> 'BagWriter':
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    def _enter(self, what: str) -> None:
        if self._closed or self._close_pending:
            raise BagError(f'cannot {what}: bag {self.path} is closed')
        self._busy = True

    def _leave(self) -> None:
        self._busy = False
        if self._close_pending:
            self.close()

    # -- writing -------------------------------------------------------------------------------
    def add_topic(self, name: str, type_name: str, qos_profiles_yaml: str = '', *,
                  type_description_hash: Optional[str] = None,
                  definition: Optional[Tuple[str, str]] = None) -> int:
        """
        Register a topic: its schema (once per type) and its channel. Return the channel id.

        :param name: Fully qualified topic name, e.g. ``/joint_states``.
        :param type_name: ``pkg/msg/Type``.
        :param qos_profiles_yaml: Offered QoS profiles as rosbag2 Jazzy serializes them (see
            :func:`format_qos_profiles`); empty for none.
        :param type_description_hash: REP-2011 hash (``RIHS01_...``); ``None`` (default) reads
            it with :func:`type_description_hash`, ``''`` leaves it empty.
        :param definition: ``(encoding, text)`` to use instead of reading the installed
            interface files.
        :raises BagError: when the type's definition is not found, the topic exists with
            another type, or the QoS YAML is invalid.
        """
        with self._lock:
            if name in self._topics:
                if self._topics[name].type != type_name:
                    raise BagError(
                        f'topic {name} already registered with type {self._topics[name].type},'
                        f' not {type_name}')
                return self._channels[name]
            _parse_qos_yaml(qos_profiles_yaml)
            if type_description_hash is None:
                type_description_hash = type_description_hash_of(type_name)
            if type_name not in self._schemas:
                encoding, text = definition or message_definition_with_encoding(type_name)
            self._enter('add a topic')
            try:
                if type_name not in self._schemas:
                    self._schemas[type_name] = self._writer.register_schema(
                        name=type_name, encoding=encoding, data=text.encode('utf-8'))
                channel_id = self._writer.register_channel(
                    topic=name, message_encoding='cdr', schema_id=self._schemas[type_name],
                    metadata={'offered_qos_profiles': qos_profiles_yaml or '',
                              'topic_type_hash': type_description_hash or ''})
                self._channels[name] = channel_id
                self._topics[name] = _TopicInfo(
                    name, type_name, qos_profiles_yaml or '', type_description_hash or '')
                self._sequences[name] = 0
            finally:
                self._leave()
            return channel_id

    def write(self, topic: str, cdr_bytes: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """
        Write one serialized message unchanged.

        :param topic: A topic registered with :meth:`add_topic`.
        :param cdr_bytes: The CDR-serialized message (with its 4-byte encapsulation header).
        :param log_time_ns: Receive time in nanoseconds (rosbag2's ``recv_timestamp``).
        :param publish_time_ns: Send time in nanoseconds (default: ``log_time_ns``).
        """
        with self._lock:
            channel_id = self._channels.get(topic)
            if channel_id is None:
                raise BagError(f'topic {topic} is not registered in bag {self.path}')
            log_time = int(log_time_ns)
            publish_time = log_time if publish_time_ns is None else int(publish_time_ns)
            if log_time < 0 or publish_time < 0:
                raise BagError(f'negative timestamp on {topic}: {log_time}, {publish_time}')
            self._enter('write')
            try:
                sequence = self._sequences[topic]
                self._writer.add_message(
                    channel_id=channel_id, log_time=log_time, data=cdr_bytes,
                    publish_time=publish_time, sequence=sequence & 0xFFFFFFFF)
                self._sequences[topic] = sequence + 1
                self._topics[topic].count += 1
                self._count += 1
                self._start_ns = min(self._start_ns, log_time)
                self._end_ns = max(self._end_ns, log_time)
            finally:
                self._leave()

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the kernel (it survives a SIGKILL)."""
        with self._lock:
            if self._closed or self._busy:
                return
            self._enter('flush')
            try:
                self._writer.flush()
            finally:
                self._leave()

    def _metadata(self) -> Dict[str, Any]:
        files = [_FileInfo(self.relative_file_path, self._start_ns, self._end_ns, self._count)]
        return _metadata_node(list(self._topics.values()), files)

    def close(self) -> None:
        """
        Finish the MCAP file (summary, statistics, indexes) and write ``metadata.yaml``.

        Idempotent. Called while a write is in progress (from a signal handler that
        interrupted it), it only marks the bag, and the interrupted call closes it on return.
        """
        with self._lock:
            if self._closed:
                return
            if self._busy:
                self._close_pending = True
                return
            self._closed = True
            self._close_pending = False
            node = self._metadata()
            try:
                self._writer.add_metadata(
                    'rosbag2', {'serialized_metadata': _dump_yaml(node) + '\n'})
                self._writer.finish()
                self._file.fsync()
            finally:
                self._file.close()
            self.metadata_path = _write_metadata_file(self.path, node)

    def __del__(self) -> None:
        # Best effort for a writer that was never closed; never raise from a finalizer.
        try:
            if not self._closed:
                self.close()
        except Exception:  # noqa: B902
            pass


# --------------------------------------------------------------------------------------------
# Reading, recovery, metadata rebuild
# --------------------------------------------------------------------------------------------

class _Truncated(McapError):
    """The file ended inside a record."""


class _StrictInput:
    """A reader whose short reads raise, so no truncated record is ever half-parsed."""

    def __init__(self, stream: Any):
        self._stream = stream
        self.offset = 0

    def read(self, size: int = -1) -> bytes:
        data = self._stream.read(size)
        if size is not None and size >= 0 and len(data) < size:
            raise _Truncated(f'file ends at byte {self.offset + len(data)}')
        self.offset += len(data)
        return data


@dataclasses.dataclass
class _Scan:
    header: Optional[Header] = None
    schemas: Dict[int, Schema] = dataclasses.field(default_factory=dict)
    channels: Dict[int, Channel] = dataclasses.field(default_factory=dict)
    messages: List[Message] = dataclasses.field(default_factory=list)
    metadata: List[Metadata] = dataclasses.field(default_factory=list)
    attachments: List[Attachment] = dataclasses.field(default_factory=list)
    chunks: int = 0
    bad_chunks: int = 0
    compression: str = ''
    good_bytes: int = 0
    error: str = ''


def _scan_stream(path: str) -> _Scan:
    """Read every complete record of a possibly truncated MCAP file, in file order."""
    scan = _Scan()
    with open(path, 'rb') as raw:
        strict = _StrictInput(raw)
        reader = StreamReader(strict, emit_chunks=True, record_size_limit=2 ** 32)
        records: Iterator[Any] = iter(reader.records)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except Exception as err:  # noqa: B902 - any damage ends the readable part
                scan.error = f'{type(err).__name__}: {err}'
                break
            scan.good_bytes = strict.offset
            if isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception:  # noqa: B902 - a damaged chunk is skipped
                    scan.bad_chunks += 1
                    continue
                scan.chunks += 1
                scan.compression = scan.compression or record.compression
                _collect(scan, inner)
            elif isinstance(record, Header):
                scan.header = record
            else:
                _collect(scan, [record])
    return scan


def _collect(scan: _Scan, records: Iterable[Any]) -> None:
    for record in records:
        if isinstance(record, Message):
            scan.messages.append(record)
        elif isinstance(record, Schema):
            scan.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            scan.channels.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            scan.metadata.append(record)
        elif isinstance(record, Attachment):
            scan.attachments.append(record)


def _summary(path: str) -> Optional[Any]:
    """Return the summary of a complete MCAP file, or ``None`` when the file is damaged."""
    try:
        with open(path, 'rb') as stream:
            reader = make_reader(stream)
            reader.get_header()
            summary = reader.get_summary()
    except Exception:  # noqa: B902 - any failure means: not a complete file
        return None
    if summary is None or summary.statistics is None:
        return None
    return summary


def _mcap_files(bag_dir: str) -> List[str]:
    if not os.path.isdir(bag_dir):
        raise BagError(f'bag directory {bag_dir} does not exist')
    files = sorted(name for name in os.listdir(bag_dir) if name.endswith('.mcap'))
    if not files:
        raise BagError(f'no .mcap file in {bag_dir}')
    return files


def _describe_file(path: str, topics: Dict[str, _TopicInfo]) -> _FileInfo:
    """Collect topics and counts of a complete MCAP file (from its summary when possible)."""
    summary = _summary(path)
    name = os.path.basename(path)
    if summary is not None:
        schemas, channels = summary.schemas, summary.channels
        stats = summary.statistics
        counts = dict(stats.channel_message_counts)
        info = _FileInfo(name, stats.message_start_time, stats.message_end_time,
                         stats.message_count)
    else:
        scan = _scan_stream(path)
        if scan.error:
            raise BagError(f'{path} is damaged ({scan.error}); run recover_bag on it')
        schemas, channels = scan.schemas, scan.channels
        counts = {}
        for message in scan.messages:
            counts[message.channel_id] = counts.get(message.channel_id, 0) + 1
        times = [m.log_time for m in scan.messages]
        info = _FileInfo(name, min(times, default=0), max(times, default=0), len(times))
    for channel_id, channel in sorted(channels.items()):
        schema = schemas.get(channel.schema_id)
        type_name = schema.name if schema is not None else ''
        topic = topics.get(channel.topic)
        if topic is None:
            topic = topics[channel.topic] = _TopicInfo(
                channel.topic, type_name, channel.metadata.get('offered_qos_profiles', ''),
                channel.metadata.get('topic_type_hash', ''))
        topic.count += counts.get(channel_id, 0)
    return info


def rebuild_metadata(bag_dir: str) -> Dict[str, int]:
    """
    Write ``metadata.yaml`` for a bag directory whose MCAP file(s) are complete.

    An existing ``metadata.yaml`` is replaced. Return the message count per topic.

    :raises BagError: when there is no MCAP file or one is damaged (use :func:`recover_bag`).
    """
    bag_dir = os.path.abspath(os.fspath(bag_dir))
    topics: Dict[str, _TopicInfo] = {}
    files = [_describe_file(os.path.join(bag_dir, name), topics)
             for name in _mcap_files(bag_dir)]
    _write_metadata_file(bag_dir, _metadata_node(list(topics.values()), files))
    return {name: info.count for name, info in topics.items()}


@dataclasses.dataclass
class RecoveryResult:
    """What :func:`recover_bag` did."""

    counts: Dict[str, int]
    repaired: List[str]
    damaged_copies: List[str]
    dropped_bytes: int
    complete_chunks: int
    metadata_written: bool


def _rewrite(path: str, scan: _Scan) -> str:
    """Write the records of ``scan`` to a new complete MCAP next to ``path``; return its path."""
    tmp = path + '.recovering'
    if os.path.exists(tmp):
        os.remove(tmp)
    out = _UnbufferedFile(tmp)
    try:
        compression = _COMPRESSIONS.get(scan.compression or 'zstd', CompressionType.ZSTD)
        writer = Writer(out, compression=compression)
        header = scan.header
        writer.start(profile=header.profile if header else 'ros2',
                     library=f'{LIBRARY} recovered from {header.library if header else "?"}')
        schema_ids = {}
        for old_id, schema in scan.schemas.items():
            schema_ids[old_id] = writer.register_schema(
                name=schema.name, encoding=schema.encoding, data=schema.data)
        channel_ids = {}
        for old_id, channel in scan.channels.items():
            channel_ids[old_id] = writer.register_channel(
                topic=channel.topic, message_encoding=channel.message_encoding,
                schema_id=schema_ids.get(channel.schema_id, 0), metadata=channel.metadata)
        for message in scan.messages:
            if message.channel_id not in channel_ids:
                continue  # its channel record was in a lost chunk: undecodable
            writer.add_message(
                channel_id=channel_ids[message.channel_id], log_time=message.log_time,
                data=message.data, publish_time=message.publish_time,
                sequence=message.sequence)
        for attachment in scan.attachments:
            writer.add_attachment(attachment.create_time, attachment.log_time,
                                  attachment.name, attachment.media_type, attachment.data)
        for metadata in scan.metadata:
            if metadata.name != 'rosbag2':  # stale: describes the bag before the crash
                writer.add_metadata(metadata.name, metadata.metadata)
        writer.finish()
        out.fsync()
    except BaseException:
        out.close()
        os.remove(tmp)
        raise
    out.close()
    return tmp


def _recover(bag_dir: str) -> RecoveryResult:
    bag_dir = os.path.abspath(os.fspath(bag_dir))
    names = _mcap_files(bag_dir)
    result = RecoveryResult({}, [], [], 0, 0, False)
    plans = []
    for name in names:
        path = os.path.join(bag_dir, name)
        if _summary(path) is not None:
            continue
        scan = _scan_stream(path)
        usable = [m for m in scan.messages if m.channel_id in scan.channels]
        if not usable:
            size = os.path.getsize(path)
            raise BagError(
                f'nothing recoverable in {path} ({size} bytes): no complete chunk with '
                f'messages ({scan.error or "no messages"})')
        plans.append((path, scan))
    for path, scan in plans:
        tmp = _rewrite(path, scan)
        damaged = path + DAMAGED_SUFFIX
        index = 1
        while os.path.exists(damaged):
            damaged = f'{path}{DAMAGED_SUFFIX}.{index}'
            index += 1
        result.dropped_bytes += os.path.getsize(path) - scan.good_bytes
        result.complete_chunks += scan.chunks
        os.replace(path, damaged)
        os.replace(tmp, path)
        result.repaired.append(path)
        result.damaged_copies.append(damaged)
    metadata_path = os.path.join(bag_dir, METADATA_FILENAME)
    if plans or not os.path.exists(metadata_path):
        result.counts = rebuild_metadata(bag_dir)
        result.metadata_written = True
    else:
        topics: Dict[str, _TopicInfo] = {}
        for name in names:
            _describe_file(os.path.join(bag_dir, name), topics)
        result.counts = {name: info.count for name, info in topics.items()}
    return result


def recover_bag(bag_dir: str) -> Dict[str, int]:
    """
    Repair a bag whose writer was killed (truncated MCAP file, no ``metadata.yaml``).

    Every complete record of a damaged MCAP file is read with mcap's non-seeking stream reader
    (chunks are checked against their CRC; the truncated tail is dropped). The records are
    written to a new, complete MCAP file under the original name; the damaged file is kept as
    ``<name>.mcap.damaged``. ``metadata.yaml`` is then rebuilt. Complete MCAP files are left
    as they are, and a complete bag lacking ``metadata.yaml`` only gets one.

    :returns: message count per topic of the repaired bag.
    :raises BagError: when no message can be recovered (nothing is changed then).
    """
    return _recover(bag_dir).counts


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command line: ``impact_qp bag-recover BAG``."""
    parser = argparse.ArgumentParser(
        prog='impact_qp bag-recover',
        description='Repair a bag directory whose recorder was killed: keep every complete '
                    'MCAP chunk, rewrite a valid MCAP file and rebuild metadata.yaml.')
    parser.add_argument('bag', metavar='BAG', help='bag directory')
    args = parser.parse_args(argv)
    try:
        result = _recover(args.bag)
    except BagError as err:
        print(f'impact_qp bag-recover: error: {err}', file=sys.stderr)
        return 1
    for path, damaged in zip(result.repaired, result.damaged_copies):
        print(f'repaired {path} ({result.complete_chunks} complete chunks, '
              f'{result.dropped_bytes} bytes dropped); damaged file kept as {damaged}')
    if not result.repaired:
        print(f'{args.bag}: MCAP file(s) complete, nothing to repair')
    if result.metadata_written:
        print(f'wrote {os.path.join(args.bag, METADATA_FILENAME)}')
    width = max((len(topic) for topic in result.counts), default=5)
    for topic, count in result.counts.items():
        print(f'{topic:<{width}}  {count}')
    print(f'{"total":<{width}}  {sum(result.counts.values())}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
