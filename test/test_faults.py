# SPDX-License-Identifier: BSD-3-Clause
"""Faults between processes: the bridge or the controller dies in the middle of a run."""

import json
import signal

import numpy as np
import yaml
from ros_helpers import isolate_domain, node_process, spin_until, stop

isolate_domain()

import rclpy  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from impact_qp.experiment import BRIDGE, build_parameters  # noqa: E402

TAU_MAX = np.array([150, 150, 150, 28, 28, 28], dtype=float)


def params_file(tmp_path, **bridge):
    params = build_parameters('stabilization', 'impact-aware', duration=0.0)
    params[BRIDGE].update(dict(duration_s=0.0, command_timeout_s=0.2, max_missed_commands=3,
                               seed=4), **bridge)
    path = tmp_path / 'params.yaml'
    path.write_text(yaml.safe_dump({k: {'ros__parameters': v} for k, v in params.items()}))
    return ['--ros-args', '--params-file', str(path)]


class Watcher:
    def __init__(self):
        rclpy.init()
        self.node = rclpy.create_node('fault_watcher')
        self.commands, self.status, self.bridge, self.states = [], [], [], 0
        self.efforts = []      # the torque the bridge applied, from each state's effort
        self.node.create_subscription(Float64MultiArray, '/effort_controller/commands',
                                      lambda m: self.commands.append(np.array(m.data)), 1000)
        self.node.create_subscription(String, '/impact_qp_controller/status',
                                      lambda m: self.status.append(json.loads(m.data)), 1000)
        self.node.create_subscription(String, '/sim_bridge/status',
                                      lambda m: self.bridge.append(json.loads(m.data)), 100)
        self.node.create_subscription(JointState, '/joint_states', self._on_state, 1000)

    def _on_state(self, msg):
        self.states += 1
        self.efforts.append(np.array(msg.effort))

    def until(self, predicate, timeout_s, proc=None):
        return spin_until(rclpy, self.node, predicate, timeout_s, proc)

    def close(self):
        self.node.destroy_node()
        rclpy.shutdown()


def assert_finite_and_within_limits(w):
    """Every command seen and every torque applied is finite and within the limits."""
    def bad(values):
        return [v.tolist() for v in values if v.shape != TAU_MAX.shape or
                not np.all(np.isfinite(v)) or np.any(np.abs(v) > TAU_MAX * (1 + 1e-9))]
    assert w.commands and w.efforts
    assert not bad(w.commands), bad(w.commands)[:3]
    assert not bad(w.efforts), bad(w.efforts)[:3]


def ok_steps(w):
    return sum(1 for s in w.status if s.get('status') == 'ok')


def test_bridge_killed_and_restarted(tmp_path):
    args = params_file(tmp_path)
    w = Watcher()
    try:
        with node_process('impact_qp.nodes.controller', args, tmp_path / 'ctl.log') as ctl:
            bridge = node_process('sim_bridge.node', args, tmp_path / 'bridge1.log')
            with bridge as b1:
                assert w.until(lambda: ok_steps(w) > 100, 60, b1), \
                    (tmp_path / 'bridge1.log').read_text()[-2000:]
                stop(b1, signal.SIGKILL)
            n_cmd = len(w.commands)
            # The controller notices the stale state and commands the bounded fallback.
            assert w.until(lambda: any(s.get('status') == 'fallback:stale_state'
                                       for s in w.status[-5:]), 5, ctl)
            assert ctl.poll() is None
            fallback = w.commands[n_cmd:]
            assert fallback and all(np.all(np.isfinite(c)) and np.all(np.abs(c) <= TAU_MAX)
                                    for c in fallback)
            ok_before = ok_steps(w)
            with node_process('sim_bridge.node', args, tmp_path / 'bridge2.log') as b2:
                assert w.until(lambda: ok_steps(w) > ok_before + 100, 60, b2), \
                    (tmp_path / 'ctl.log').read_text()[-2000:]
            assert ctl.poll() is None
            counters = [s for s in w.status if 'counters' in s][-1]['counters']
            assert counters['stale_commands'] >= 1
            assert_finite_and_within_limits(w)
    finally:
        w.close()


def test_controller_killed_bridge_goes_safe_and_keeps_publishing(tmp_path):
    args = params_file(tmp_path)
    w = Watcher()
    try:
        with node_process('sim_bridge.node', args, tmp_path / 'bridge.log') as bridge:
            with node_process('impact_qp.nodes.controller', args, tmp_path / 'ctl.log') as ctl:
                assert w.until(lambda: ok_steps(w) > 100, 60, bridge)
                stop(ctl, signal.SIGKILL)
            states = w.states
            assert w.until(lambda: any(b.get('safe_steps', 0) > 0 for b in w.bridge[-3:]), 10,
                           bridge), w.bridge[-1:]
            assert w.until(lambda: w.states > states + 20, 10, bridge)
            assert bridge.poll() is None
            last = w.bridge[-1]
            assert last['missed_commands'] >= 3
            assert last['mode'] == 'safe', last
            # The safe hold's torques too (gravity compensation and damping, by the bridge).
            assert_finite_and_within_limits(w)
    finally:
        w.close()
