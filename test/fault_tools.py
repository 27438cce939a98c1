# SPDX-License-Identifier: BSD-3-Clause
"""Fault injectors run as third processes by the fault tests.

``python test/fault_tools.py feed``: publish /joint_states (frame_id ``feeder``) and the wrench at
500 Hz, and answer every other /joint_states with a stamped zero command, until killed.

``python test/fault_tools.py stops MODULE N REPORT ARGS...``: import MODULE once, then N times
fork a child running ``MODULE.main(ARGS)``, send it SIGINT or SIGTERM (alternately) after a
random 0.05-0.6 s (``{i}`` in ARGS becomes the start's number), and record its exit code and
whether its output holds a traceback (JSON).

``python test/fault_tools.py flood RATE_HZ SECONDS REPORT``: republish /joint_states at
RATE_HZ for SECONDS: copies of the latest state received, one in five an older one (up to 20
states back). It also publishes, from a second "controller", stamped answers to the latest
state (source ``rogue``, zero torque) and bare zero commands, 100 per second each. It sleeps
between 1 ms wake-ups (a flood of messages, not a busy loop). Writes the counts achieved to
REPORT (JSON; ``behind``: messages it could not publish in time on this machine).
"""

import collections
import json
import random
import sys
import time

import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray


def flood(rate_hz: float, seconds: float, report: str, min_states: int = 0) -> int:
    """Flood /joint_states and send rogue commands; see the module docstring. The flood goes
    on after ``seconds`` (up to three times as long) until it sent ``min_states`` states: on a
    loaded machine the publisher reaches a fraction of ``rate_hz``."""
    rclpy.init()
    node = rclpy.create_node('fault_flood')
    recent = collections.deque(maxlen=20)
    node.create_subscription(JointState, '/joint_states', lambda m: recent.append(m), 10)
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    states = node.create_publisher(JointState, '/joint_states', qos)
    stamped = node.create_publisher(JointState, '/effort_controller/joint_commands', qos)
    bare = node.create_publisher(Float64MultiArray, '/effort_controller/commands', qos)
    rng = random.Random(1)
    counts = {'states': 0, 'rogue_stamped': 0, 'rogue_bare': 0}
    # A message flood, not a CPU hog: wake up every millisecond and publish the messages due
    # since the last wake-up (a busy loop would take a whole core of a 2-core machine from the
    # processes under test).
    tick = 0.001
    burst = int(rate_hz * 0.01) + 1      # at most 10 ms worth of messages per wake-up
    start = last = time.monotonic()
    credit = 0.0
    next_rogue = start
    while time.monotonic() - start < seconds or (
            counts['states'] < min_states and time.monotonic() - start < 3 * seconds):
        now = time.monotonic()
        rclpy.spin_once(node, timeout_sec=0.0)
        credit += rate_hz * (now - last)
        last = now
        if credit > burst:               # far behind (a slow machine): do not catch up
            counts['behind'] = counts.get('behind', 0) + int(credit) - burst
            credit = float(burst)
        while recent and credit >= 1.0:
            msg = recent[-1] if rng.random() > 0.2 else rng.choice(list(recent))
            states.publish(msg)
            counts['states'] += 1
            credit -= 1.0
        if recent and now >= next_rogue:
            latest = recent[-1]
            cmd = JointState(name=list(latest.name), effort=[0.0] * len(latest.name))
            cmd.header.stamp = latest.header.stamp
            cmd.header.frame_id = 'rogue'
            stamped.publish(cmd)
            bare.publish(Float64MultiArray(data=[0.0] * len(latest.name)))
            counts['rogue_stamped'] += 1
            counts['rogue_bare'] += 1
            next_rogue += 0.01
        time.sleep(max(0.0, tick - (time.monotonic() - now)))
    counts['seconds'] = time.monotonic() - start
    counts['state_rate_hz'] = counts['states'] / counts['seconds']
    with open(report, 'w') as out:
        json.dump(counts, out)
    node.destroy_node()
    rclpy.shutdown()
    return 0


def feed() -> int:
    """Messages flowing for the stop test (see the module docstring)."""
    from geometry_msgs.msg import WrenchStamped
    rclpy.init()
    node = rclpy.create_node('fault_feeder')
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    states = node.create_publisher(JointState, '/joint_states', qos)
    wrench = node.create_publisher(WrenchStamped, '/force_torque_sensor_broadcaster/wrench', qos)
    answers = node.create_publisher(JointState, '/effort_controller/joint_commands', qos)
    names = ['shoulder_pan_joint', 'shoulder_lift_joint', 'elbow_joint', 'wrist_1_joint',
             'wrist_2_joint', 'wrist_3_joint']

    def answer(msg):
        if msg.header.frame_id != 'feeder':
            cmd = JointState(name=list(msg.name), effort=[0.0] * len(msg.name))
            cmd.header.stamp = msg.header.stamp
            cmd.header.frame_id = 'feeder'
            answers.publish(cmd)
    node.create_subscription(JointState, '/joint_states', answer, qos)
    stamp = 0
    try:
        while rclpy.ok():
            stamp += 5_000_000
            w = WrenchStamped()
            w.header.frame_id = 'world'
            w.header.stamp.sec, w.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
            wrench.publish(w)
            js = JointState(name=names, position=[0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0],
                            velocity=[0.0] * 6, effort=[0.0] * 6)
            js.header = w.header
            js.header.frame_id = 'feeder'
            states.publish(js)
            rclpy.spin_once(node, timeout_sec=0.002)
    except KeyboardInterrupt:
        pass
    return 0


def stops(module: str, count: int, report: str, args) -> int:
    """Fork ``count`` children running the node; stop each with a signal (see docstring)."""
    import importlib
    import os
    import select
    import signal
    import tempfile
    main = importlib.import_module(module).main
    rng = random.Random(7)
    results = []
    for i in range(count):
        sig = signal.SIGINT if i % 2 == 0 else signal.SIGTERM
        log = tempfile.TemporaryFile()
        started_r, started_w = os.pipe()
        pid = os.fork()
        if pid == 0:   # the child: the node, its output into the log
            os.close(started_r)
            os.setpgrp()
            os.dup2(log.fileno(), 1)
            os.dup2(log.fileno(), 2)
            import faulthandler     # a child that hangs dumps its threads' stacks on SIGUSR1
            faulthandler.register(signal.SIGUSR1, all_threads=True)
            code = 1
            try:
                # The delay counts from here, the node's main: a signal the parent sent while
                # a loaded host had not run the child that far came before any handler of the
                # node, and a SIGINT that a shell's background job inherits as ignored was
                # lost (the node then ran on: 1 of 100 stops killed after 20 s).
                os.write(started_w, b'1')
                os.close(started_w)
                code = main(['node'] + [a.replace('{i}', str(i)) for a in args])
            except BaseException:
                import traceback
                traceback.print_exc()
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code if isinstance(code, int) else 1)
        os.close(started_w)
        select.select([started_r], [], [], 20.0)
        os.close(started_r)
        time.sleep(rng.uniform(0.05, 0.6))
        os.kill(pid, sig)
        deadline = time.monotonic() + 20.0
        status = None
        while time.monotonic() < deadline:
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            time.sleep(0.01)
        else:
            os.kill(pid, signal.SIGUSR1)      # where it hangs, into its log
            time.sleep(1.0)
            os.kill(pid, signal.SIGKILL)
            _, status = os.waitpid(pid, 0)
        log.seek(0)
        text = log.read().decode(errors='replace')
        hung = os.waitstatus_to_exitcode(status) == -signal.SIGKILL
        results.append({'signal': int(sig), 'exit': os.waitstatus_to_exitcode(status),
                        'traceback': 'Traceback' in text,
                        'tail': text[-4000:] if hung else
                        text[-600:] if 'Traceback' in text else ''})
    with open(report, 'w') as out:
        json.dump(results, out)
    return 0


if __name__ == '__main__':
    if sys.argv[1] == 'feed':
        sys.exit(feed())
    if sys.argv[1] == 'stops':
        sys.exit(stops(sys.argv[2], int(sys.argv[3]), sys.argv[4], sys.argv[5:]))
    if sys.argv[1] == 'flood':
        sys.exit(flood(float(sys.argv[2]), float(sys.argv[3]), sys.argv[4],
                       int(sys.argv[5]) if len(sys.argv) > 5 else 0))
    sys.exit(f'unknown command {sys.argv[1:]}')
