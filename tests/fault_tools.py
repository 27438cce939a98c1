"""Fault injectors run as third processes by the fault tests.

``python tests/fault_tools.py flood RATE_HZ SECONDS REPORT``: republish /joint_states at
RATE_HZ for SECONDS: copies of the latest state received, one in five an older one (up to 20
states back). It also publishes, from a second "controller", stamped answers to the latest
state (source ``rogue``, zero torque) and bare zero commands, 100 per second each. Writes the
counts achieved to REPORT (JSON).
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


def flood(rate_hz: float, seconds: float, report: str) -> int:
    """Flood /joint_states and send rogue commands; see the module docstring."""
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
    period = 1.0 / rate_hz
    start = time.monotonic()
    next_tick = start
    next_rogue = start
    next_spin = start
    while time.monotonic() - start < seconds:
        now = time.monotonic()
        if now >= next_spin:
            rclpy.spin_once(node, timeout_sec=0.0)
            next_spin = now + 0.0005
        if recent and now >= next_tick:
            msg = recent[-1] if rng.random() > 0.2 else rng.choice(list(recent))
            states.publish(msg)
            counts['states'] += 1
            next_tick += period
            if next_tick < now - 0.01:
                next_tick = now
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
    counts['seconds'] = time.monotonic() - start
    counts['state_rate_hz'] = counts['states'] / counts['seconds']
    with open(report, 'w') as out:
        json.dump(counts, out)
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == '__main__':
    if sys.argv[1] == 'flood':
        sys.exit(flood(float(sys.argv[2]), float(sys.argv[3]), sys.argv[4]))
    sys.exit(f'unknown command {sys.argv[1:]}')
