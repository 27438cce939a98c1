# SPDX-License-Identifier: BSD-3-Clause
"""Record ROS 2 topics to a rosbag2-compatible MCAP bag (node ``impact_qp_recorder``).

Messages are taken serialized (``raw=True``) and written unchanged, with

- log time: the node clock when the message is taken (``/clock`` under ``use_sim_time``),
  as rosbag2 does for ``recv_timestamp``;
- publish time: the DDS source timestamp of the sample (``message_info['source_timestamp']``,
  the sender's system clock, as rosbag2 Jazzy does for ``send_timestamp``), or the log time
  when the middleware gives none.

Run: ``python -m impact_qp.nodes.recorder --ros-args -p output:=my_bag -p topics:=[/a,/b]``.
SIGINT and SIGTERM finish the bag (MCAP summary and ``metadata.yaml``) and exit 0. After a
SIGKILL, ``impact_qp bag-recover my_bag`` repairs it.
"""

import importlib
import sys
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Set, Tuple

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy)

from impact_qp.bag import BagError, BagWriter, format_qos_profiles
from impact_qp.core.params import ParamSpec, _p
from impact_qp.nodes.params import NodeParameters, node_entry

NODE_NAME = 'impact_qp_recorder'
DEFAULT_EXCLUDE = ['/rosout', '/parameter_events']
BATCH_SLEEP = 0.002  # s; see main()
DRAIN_TIMEOUT = 5.0  # s: at most this long to take what is queued after SIGINT/SIGTERM
COMPRESSIONS = ('zstd', 'lz4', 'none')

# Every parameter is fixed at start-up (the topics and the bag cannot change under a recording).
RECORDER_PARAMS: Tuple[ParamSpec, ...] = (
    _p('topics', 'string_array', [], 'topics to record; empty: every topic discovered (graph '
       're-checked every discovery_period s), minus exclude_topics. An entry /name:pkg/msg/Type '
       'is subscribed at once (reliable, volatile), before any publisher exists, so nothing '
       'its publishers send later is missed', live=False),
    _p('exclude_topics', 'string_array', list(DEFAULT_EXCLUDE), 'topics never recorded; pass '
       "[''] to exclude nothing", live=False),
    _p('output', 'string', '', 'bag directory to create (must not exist or be empty); default '
       'bag_<YYYYmmdd-HHMMSS> in the working directory', live=False),
    _p('chunk_size', 'int', 1024 * 1024, 'uncompressed MCAP chunk size in bytes', live=False,
       low=1024, high=1 << 30),
    _p('compression', 'string', 'zstd', 'chunk compression: zstd, lz4 or none', live=False,
       choices=COMPRESSIONS),
    _p('flush_period', 'double', 1.0, 'seconds (wall clock) between forced chunk flushes, '
       'bounding what a SIGKILL can lose; 0 flushes only when a chunk is full', live=False,
       low=0.0, high=3600.0),
    _p('discovery_period', 'double', 0.25, 'seconds (wall clock) between checks of the ROS '
       'graph for new topics', live=False, low=0.01, high=60.0),
    _p('transient_local_topics', 'string_array', ['/robot_description', '/tf_static'],
       'typed entries of topics subscribed transient local (latched by convention), so the '
       'sample published before the match is recorded too', live=False),
    _p('queue_depth', 'int', 1000, 'subscription history depth (keep last), large enough for '
       '1 kHz topics', live=False, low=1, high=100000),
)


def resolve_message_type(type_name: str) -> Any:
    """Return the Python class of ``pkg/msg/Type``."""
    try:
        from rosidl_runtime_py.utilities import get_message
    except ImportError:
        get_message = None
    if get_message is not None:
        return get_message(type_name)
    parts = type_name.split('/')
    if len(parts) != 3 or parts[1] != 'msg' or not all(parts):
        raise ValueError(f'{type_name!r} is not a message type name pkg/msg/Type')
    module = importlib.import_module(f'{parts[0]}.msg')
    return getattr(module, parts[2])


def _qos_dict(profile: QoSProfile) -> Dict[str, Any]:
    return {
        'history': profile.history,
        'depth': profile.depth,
        'reliability': profile.reliability,
        'durability': profile.durability,
        'deadline': profile.deadline.nanoseconds,
        'lifespan': profile.lifespan.nanoseconds,
        'liveliness': profile.liveliness,
        'liveliness_lease_duration': profile.liveliness_lease_duration.nanoseconds,
        'avoid_ros_namespace_conventions': profile.avoid_ros_namespace_conventions,
    }


class RecorderNode(Node):
    """Subscribe to topics as they appear in the graph and write them to a bag."""

    def __init__(self, **kwargs: Any):
        super().__init__(NODE_NAME, **kwargs)
        self.parameters = NodeParameters(self, RECORDER_PARAMS)
        values = self.parameters.values
        self._topics = values['topics']
        self._typed: Dict[str, str] = {}
        for entry in self._topics:
            if ':' in entry:
                name, type_name = entry.split(':', 1)
                self._typed[self.resolve_topic_name(name)] = type_name
        self._wanted_topics = {self.resolve_topic_name(t.split(':', 1)[0])
                               for t in self._topics if t}
        self._exclude = set(values['exclude_topics']) - {''}
        self._latched = set(values['transient_local_topics']) - {''}
        output = values['output'] or time.strftime('bag_%Y%m%d-%H%M%S')
        self._depth = values['queue_depth']
        self.writer = BagWriter(output, chunk_size=values['chunk_size'],
                                compression=values['compression'])
        self._recorded: Dict[str, Any] = {}
        self._skipped: Set[str] = set()
        self._write_failed: Set[str] = set()
        self.received = 0
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(values['discovery_period'], self.discover, clock=steady)
        flush_period = values['flush_period']
        if flush_period > 0.0:
            self.create_timer(flush_period, self.writer.flush, clock=steady)
        wanted = ', '.join(self._topics) if self._topics else 'all topics'
        self.get_logger().info(f'recording {wanted} to {self.writer.path}')
        for topic, type_name in self._typed.items():
            if topic not in self._exclude:
                self._subscribe(topic, [type_name], [])
        self.discover()

    def _wanted(self, topic: str) -> bool:
        if topic in self._exclude:
            return False
        return not self._wanted_topics or topic in self._wanted_topics

    def discover(self) -> None:
        """Subscribe to every wanted topic that now has a publisher."""
        if self.writer.closed:
            return
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recorded or topic in self._skipped or not self._wanted(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if not publishers:
                continue  # no offered QoS to match yet
            self._subscribe(topic, types, publishers)

    def _skip(self, topic: str, reason: str) -> None:
        self._skipped.add(topic)
        self.get_logger().error(f'not recording {topic}: {reason}')

    def _subscribe(self, topic: str, types: Sequence[str], publishers: Sequence[Any]) -> None:
        if len(types) != 1:
            self._skip(topic, f'it has several types {list(types)}')
            return
        type_name = types[0]
        try:
            msg_type = resolve_message_type(type_name)
        except Exception as err:  # noqa: B902 - any import failure means: skip the topic
            self._skip(topic, f'cannot load message type {type_name}: {err}')
            return
        # Without publishers (a typed entry of `topics`): reliable and volatile, which matches
        # every reliable publisher whatever its durability; the offered QoS stored is then the
        # subscription's own (the publishers are not known yet). The transient_local_topics
        # (/robot_description, /tf_static) are subscribed transient local instead: a volatile
        # reader would miss the one sample published before it matched.
        reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                       for p in publishers)
        transient = bool(publishers) and all(
            p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in publishers)
        if not publishers and topic in self._latched:
            transient = True    # a latched topic's publisher offers transient local
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=self._depth,
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient
                        else DurabilityPolicy.VOLATILE))
        type_hash = str(publishers[0].topic_type_hash) if publishers else ''
        offered = ([_qos_dict(p.qos_profile) for p in publishers] if publishers
                   else [_qos_dict(qos)])
        try:
            subscription = self.create_subscription(
                msg_type, topic, self._make_callback(topic), qos, raw=True)
        except Exception as err:  # noqa: B902 - never crash on one topic
            self._skip(topic, f'cannot subscribe: {type(err).__name__}: {err}')
            return
        try:
            self.writer.add_topic(
                topic, type_name, format_qos_profiles(offered),
                # No publisher yet (topics given with their types) or none that offers a
                # hash: the hash of the installed type description, as rosbag2 records it.
                type_description_hash=None if type_hash in ('', 'INVALID') else type_hash)
        except Exception as err:  # noqa: B902 - never crash on one topic
            self.destroy_subscription(subscription)
            self._skip(topic, f'{type(err).__name__}: {err}')
            return
        self._recorded[topic] = subscription
        self.get_logger().info(
            f'recording {topic} [{type_name}] ({"reliable" if reliable else "best effort"}, '
            f'{"transient local" if transient else "volatile"}, depth {self._depth})')

    def _make_callback(self, topic: str) -> Callable[[bytes, Dict[str, Any]], None]:
        clock = self.get_clock()
        write = self.writer.write
        recorded = self._recorded
        batch = self._depth

        def record(data: bytes, info: Dict[str, Any]) -> bool:
            log_time = clock.now().nanoseconds
            publish_time = info.get('source_timestamp') or log_time
            try:
                write(topic, data, log_time, publish_time)
            except BagError as err:
                if topic not in self._write_failed:
                    self._write_failed.add(topic)
                    self.get_logger().error(f'cannot write {topic}: {err}')
                return False
            self.received += 1
            return True

        def callback(data: bytes, info: Dict[str, Any]) -> None:
            if not record(data, info):
                return
            # Take what else is queued on this subscription now: one executor wake-up costs
            # far more than a take, so a backlog is cleared in one go instead of one by one.
            subscription = recorded.get(topic)
            if subscription is None:
                return
            for _ in range(batch):
                try:
                    with subscription.handle:
                        taken = subscription.handle.take_message(subscription.msg_type, True)
                except Exception:  # noqa: B902 - destroyed or unsupported: executor takes over
                    return
                if taken is None or not record(taken[0], taken[1]):
                    return

        return callback

    def close(self) -> None:
        """Finish the bag; idempotent."""
        if self.writer.closed:
            return
        self.writer.close()
        counts = self.writer.message_counts
        summary = ', '.join(f'{t}: {c}' for t, c in counts.items()) or 'no topic'
        self.get_logger().info(
            f'bag {self.writer.path} closed, {sum(counts.values())} messages ({summary})')


# Set by SIGINT/SIGTERM (node_entry): the first ends the recording, a second the drain.
_STOP: Dict[str, Any] = {'requested': False, 'signals': 0}


@node_entry(NODE_NAME, _STOP)
def main(argv: Optional[List[str]] = None) -> int:
    """Run the recorder until SIGINT or SIGTERM; return the exit code (a second signal
    cuts the drain short: node_entry counts them)."""
    node = None
    code = 0
    try:
        node = RecorderNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        last = node.received
        while rclpy.ok() and not _STOP['requested']:
            executor.spin_once(timeout_sec=0.1)
            if node.received != last:
                # Messages are flowing: let a few queue up, the callbacks take them in one
                # go. This divides the executor's per-wake-up cost (~0.25 ms) among them.
                last = node.received
                time.sleep(BATCH_SLEEP)
        # Drain what is already queued, until the subscriptions are quiet for 0.25 s.
        deadline = time.monotonic() + DRAIN_TIMEOUT
        quiet_since = time.monotonic()
        last = node.received
        while rclpy.ok() and _STOP['signals'] < 2 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.02)
            if node.received != last:
                last = node.received
                quiet_since = time.monotonic()
            elif time.monotonic() - quiet_since > 0.25:
                break
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (BagError, ValueError) as err:
        print(f'{NODE_NAME}: error: {err}', file=sys.stderr)
        code = 1
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
    return code


if __name__ == '__main__':
    sys.exit(main())
