# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp bag-info BAG``: what ``ros2 bag info`` prints, from the bag's metadata.yaml.

For users without rosbag2's C++ tools. The layout follows ``ros2 bag info`` (Jazzy): files,
size, storage, duration, start and end, message count and one line per topic with its type,
count and serialization format. Times are UTC.
"""

from __future__ import annotations

import datetime
from pathlib import Path
import sys
from typing import List, Optional

import yaml

from impact_qp.bag.errors import BagError


def _size(n_bytes: int) -> str:
    if n_bytes < 1024:
        return f'{n_bytes} B'
    value = n_bytes / 1024.0
    for unit in ('KiB', 'MiB'):
        if value < 1024.0:
            return f'{value:.1f} {unit}'
        value /= 1024.0
    return f'{value:.1f} GiB'


def _time(ns: int) -> str:
    stamp = datetime.datetime.fromtimestamp(ns // 1_000_000_000, tz=datetime.timezone.utc)
    return f'{stamp:%b %e %Y %H:%M:%S}.{ns % 1_000_000_000:09d} ({ns / 1e9:.9f})'


def bag_info(bag: str) -> str:
    """The ``ros2 bag info`` text of a rosbag2 bag directory (raises BagError)."""
    root = Path(bag)
    meta_path = root / 'metadata.yaml'
    if not meta_path.is_file():
        raise BagError(f'{bag}: no metadata.yaml (not a rosbag2 bag directory; a bag whose '
                       'recorder was killed can be recovered with impact_qp bag-recover)')
    try:
        info = yaml.safe_load(meta_path.read_text())['rosbag2_bagfile_information']
    except (yaml.YAMLError, KeyError, TypeError) as exc:
        raise BagError(f'{meta_path}: not rosbag2 metadata ({exc})') from exc
    files = info.get('relative_file_paths') or sorted(p.name for p in root.glob('*.mcap'))
    size = sum((root / f).stat().st_size for f in files if (root / f).is_file())
    start = int(info['starting_time']['nanoseconds_since_epoch'])
    duration = int(info['duration']['nanoseconds'])
    topics = info.get('topics_with_message_count') or []
    label = 18
    lines = [f'{"Files:":<{label}} ' + ('\n' + ' ' * (label + 1)).join(files),
             f'{"Bag size:":<{label}} {_size(size)}',
             f'{"Storage id:":<{label}} {info.get("storage_identifier", "")}',
             f'{"ROS Distro:":<{label}} {info.get("ros_distro", "jazzy")}',
             f'{"Duration:":<{label}} {duration / 1e9:.9f}s',
             f'{"Start:":<{label}} {_time(start)}',
             f'{"End:":<{label}} {_time(start + duration)}',
             f'{"Messages:":<{label}} {info.get("message_count", 0)}']
    rows: List[str] = []
    for entry in topics:
        meta = entry['topic_metadata']
        rows.append(f'Topic: {meta["name"]} | Type: {meta["type"]} | Count: '
                    f'{entry["message_count"]} | Serialization Format: '
                    f'{meta.get("serialization_format", "cdr")}')
    head = f'{"Topic information:":<{label}} '
    lines.append(head + ('\n' + ' ' * len(head)).join(rows))
    lines.append(f'{"Service:":<{label}} 0')
    lines.append(f'{"Service information:":<{label}} ')
    return '\n'.join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0] in ('-h', '--help'):
        print('usage: impact_qp bag-info BAG\n\nPrint what `ros2 bag info BAG` prints, from the '
              "bag's metadata.yaml.")
        return 0 if args and args[0] in ('-h', '--help') else 2
    try:
        print(bag_info(args[0]))
    except BagError as exc:
        print(f'impact_qp bag-info: {exc}', file=sys.stderr)
        return 1
    return 0
