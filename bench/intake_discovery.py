# SPDX-License-Identifier: BSD-3-Clause
"""How long a rebuilt input participant takes to match a writer and get its first sample.

A writer process publishes joint states at ``--rate-hz``; this process holds the controller's
kind of intake (``impact_qp.nodes.fastwait.Intake``, best-effort reader) and rebuilds it
``--rebuilds`` times, each 1 s after the last one got its first sample. For each rebuild it
prints the seconds until the new state reader had a writer (``get_publisher_count``) and until
its first sample, then the distribution. That time is the discovery the controller's
rebuild rule (``impact_qp.nodes.controller.intake_rebuild_due``) waits for. Run it from the
checkout whose code it measures, on a domain of its own:

    .venv/bin/python bench/intake_discovery.py --rebuilds 40 --rate-hz 2
"""

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]

TOPIC = '/joint_states'


def writer(rate_hz: float, duration_s: float) -> int:
    import rclpy
    from sensor_msgs.msg import JointState
    rclpy.init()
    node = rclpy.create_node('intake_discovery_writer')
    pub = node.create_publisher(JointState, TOPIC, 10)
    from rclpy.executors import ExternalShutdownException
    end = time.monotonic() + duration_s
    try:
        while time.monotonic() < end:
            pub.publish(JointState(name=['j'], position=[0.0], velocity=[0.0]))
            rclpy.spin_once(node, timeout_sec=1.0 / rate_hz)
    except (ExternalShutdownException, KeyboardInterrupt):   # the main process's terminate
        pass
    return 0


def reader(rebuilds: int, timeout_s: float) -> list:
    import rclpy  # noqa: F401 (initialised by the Intake, in its own context)
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState

    from impact_qp.nodes.fastwait import Intake
    got = []

    def on_state(msg):
        got.append(time.monotonic())

    def make(node):
        sub = node.create_subscription(JointState, TOPIC, on_state, qos_profile_sensor_data)
        return [(sub, on_state)]
    intake = Intake('intake_discovery', make)
    rows = []
    try:
        for k in range(rebuilds):
            t0 = time.monotonic()
            intake.rebuild()
            n, matched = len(got), None
            while len(got) == n and time.monotonic() - t0 < timeout_s:
                intake.wait(0.01)
                if matched is None and intake.subscriptions[0].get_publisher_count():
                    matched = time.monotonic() - t0
            first = got[n] - t0 if len(got) > n else None
            rows.append((matched, first))
            print(f'rebuild {k + 1:3d}: matched after '
                  f'{"never" if matched is None else f"{matched:.2f} s"}, first sample after '
                  f'{"never" if first is None else f"{first:.2f} s"}', flush=True)
            settle = time.monotonic() + 1.0
            while time.monotonic() < settle:
                intake.wait(0.05)
    finally:
        intake.close()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rebuilds', type=int, default=40)
    ap.add_argument('--rate-hz', type=float, default=2.0, help="the writer's rate")
    ap.add_argument('--timeout-s', type=float, default=10.0, help='per rebuild')
    ap.add_argument('--role', choices=('main', 'writer'), default='main',
                    help=argparse.SUPPRESS)
    ap.add_argument('--duration-s', type=float, default=0.0, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.rebuilds < 1 or args.rate_hz <= 0 or args.timeout_s <= 0:
        ap.error('--rebuilds, --rate-hz and --timeout-s must be positive')
    if args.role == 'writer':
        return writer(args.rate_hz, args.duration_s)
    from ros_helpers import isolate_domain
    print(f'ROS domain {isolate_domain()}, localhost discovery', flush=True)
    duration = args.rebuilds * (args.timeout_s + 1.5) + 10.0
    proc = subprocess.Popen([sys.executable, __file__, '--role', 'writer', '--rate-hz',
                             str(args.rate_hz), '--duration-s', str(duration)],
                            env=dict(os.environ))
    try:
        time.sleep(2.0)
        rows = reader(args.rebuilds, args.timeout_s)
    finally:
        proc.terminate()
        proc.wait(10)
    for label, i in (('matched', 0), ('first sample', 1)):
        times = sorted(r[i] for r in rows if r[i] is not None)
        never = sum(r[i] is None for r in rows)
        if times:
            print(f'{label}: median {times[len(times) // 2]:.2f} s, largest {times[-1]:.2f} s, '
                  f'over 1 s {sum(t > 1.0 for t in times)} of {len(rows)}, never {never}')
        else:
            print(f'{label}: never, in {len(rows)} rebuilds')
    return 0


if __name__ == '__main__':
    sys.exit(main())
