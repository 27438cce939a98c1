# SPDX-License-Identifier: BSD-3-Clause
"""Reading damaged bags back: recovery of a killed recorder's bag, metadata rebuild.

``impact_qp bag-recover BAG`` (:func:`main`) keeps every complete MCAP chunk, rewrites a valid
MCAP file and rebuilds ``metadata.yaml``.
"""

import argparse
import dataclasses
import os
import sys
from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema
from mcap.stream_reader import breakup_chunk, StreamReader
from mcap.writer import CompressionType, Writer

from impact_qp.bag.errors import BagError
from impact_qp.bag.metadata import (
    _FileInfo, _metadata_node, _TopicInfo, _write_metadata_file, METADATA_FILENAME)
from impact_qp.bag.writer import _COMPRESSIONS, _UnbufferedFile, LIBRARY

DAMAGED_SUFFIX = '.damaged'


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
