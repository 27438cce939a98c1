# SPDX-License-Identifier: BSD-3-Clause
"""What the controller pays for each /joint_states message it takes: serialized or not.

The controller's state reader takes the messages serialized and deserializes only the state it
answers (``impact_qp.nodes.controller.ControllerNode.on_joint_state``): a flood or a backlog
of copies costs it the raw take and the stamp read from the bytes. This publishes a burst of
6-joint states to two best-effort readers of one process, one raw and one not, and times the
take of each queue, in interleaved rounds. Run it from the checkout:

    .venv/bin/python bench/bench_state_take.py --rounds 5 --burst 3000
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]

from ros_helpers import isolate_domain  # noqa: E402

isolate_domain()

import rclpy  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from impact_qp.nodes.controller import cdr_header_stamp_ns  # noqa: E402


def _take(sub, per_message):
    taken = 0
    t0 = time.perf_counter()
    with sub.handle:
        while True:
            got = sub.handle.take_message(sub.msg_type, sub.raw)
            if got is None:
                break
            per_message(got[0])
            taken += 1
    return taken, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rounds', type=int, default=5)
    ap.add_argument('--burst', type=int, default=3000, help='states per round (≤ the depth)')
    args = ap.parse_args(argv)
    rclpy.init()
    node = rclpy.create_node('bench_state_take')
    qos = QoSProfile(depth=args.burst, reliability=ReliabilityPolicy.BEST_EFFORT)
    subs = {raw: node.create_subscription(JointState, '/joint_states', lambda m: None, qos,
                                          raw=raw) for raw in (False, True)}
    pub = node.create_publisher(JointState, '/joint_states', qos)
    end = time.monotonic() + 10.0
    while pub.get_subscription_count() < 2 and time.monotonic() < end:
        rclpy.spin_once(node, timeout_sec=0.05)
    msg = JointState(name=[f'joint_{i}' for i in range(6)], position=[0.1] * 6,
                     velocity=[0.2] * 6, effort=[0.3] * 6)
    cases = {'message (deserialized by the take)': (False, lambda m: m.header.stamp),
             'serialized, stamp read': (True, cdr_header_stamp_ns),
             'serialized, then deserialized': (True,
                                               lambda b: deserialize_message(b, JointState))}
    us = {name: [] for name in cases}
    for _ in range(args.rounds):
        for name, (raw, per_message) in cases.items():
            for i in range(args.burst):
                msg.header.stamp.nanosec = i
                pub.publish(msg)
            time.sleep(0.3)
            for other in (False, True):     # the other reader's copies are dropped untimed
                if other != raw:
                    _take(subs[other], lambda m: None)
            taken, seconds = _take(subs[raw], per_message)
            if taken:
                us[name].append(seconds / taken * 1e6)
    print(f'{args.rounds} rounds of {args.burst} states (6 joints), µs per taken state, '
          'median over rounds [min-max]:')
    for name, values in us.items():
        if values:
            print(f'  {name:36s} {statistics.median(values):6.1f}  '
                  f'[{min(values):.1f}-{max(values):.1f}]')
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
