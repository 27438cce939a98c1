# SPDX-License-Identifier: BSD-3-Clause
"""The bag writer: a rosbag2 (Jazzy, MCAP storage) bag from serialized CDR messages.

The MCAP file is written without user-space buffering, chunk by chunk, so a process killed with
SIGKILL leaves every finished chunk on disk (see :mod:`impact_qp.bag.recover`).
"""

import os
import threading
from typing import Any, Dict, Optional, Tuple

from mcap.writer import __version__ as _MCAP_VERSION
from mcap.writer import CompressionType, Writer

from impact_qp import __version__ as _IMPACT_QP_VERSION
from impact_qp.bag.definitions import message_definition_with_encoding, type_description_hash_of
from impact_qp.bag.errors import BagError
from impact_qp.bag.metadata import (
    _dump_yaml, _FileInfo, _INT64_MAX, _metadata_node, _parse_qos_yaml, _TopicInfo,
    _write_metadata_file)

LIBRARY = f'impact_qp/{_IMPACT_QP_VERSION} (mcap-python/{_MCAP_VERSION})'

_COMPRESSIONS = {
    'zstd': CompressionType.ZSTD,
    'lz4': CompressionType.LZ4,
    'none': CompressionType.NONE,
    '': CompressionType.NONE,
}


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
