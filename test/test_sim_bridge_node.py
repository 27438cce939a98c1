# SPDX-License-Identifier: BSD-3-Clause
"""Tests of the ``sim_bridge`` node, run as a separate OS process and driven over DDS."""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# Isolate the ROS graph of this test run before rclpy is initialised (also for the children):
# the run's leased domain.
sys.path.insert(0, str(Path(__file__).resolve().parent))
from ros_helpers import isolate_domain  # noqa: E402

isolate_domain()

import rclpy  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402
from std_srvs.srv import SetBool, Trigger  # noqa: E402

from impact_qp.core.robot_model import RobotModel  # noqa: E402

UR5_JOINTS = ['shoulder_pan_joint', 'shoulder_lift_joint', 'elbow_joint', 'wrist_1_joint',
              'wrist_2_joint', 'wrist_3_joint']


def _stamp_s(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class Bridge:
    """The node as a child process in its own process group, with a log file."""

    def __init__(self, params: dict, log_dir: Path) -> None:
        args = [sys.executable, '-m', 'sim_bridge.node', '--ros-args']
        for key, value in params.items():
            if isinstance(value, (list, tuple)):
                value = '[' + ','.join(repr(v) if not isinstance(v, str) else v
                                       for v in value) + ']'
            elif isinstance(value, bool):
                value = 'true' if value else 'false'
            args += ['-p', f'{key}:={value}']
        env = dict(os.environ)
        env['PYTHONPATH'] = os.pathsep.join(
            [str(ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
        self.log_path = log_dir / 'bridge.log'
        self._log = open(self.log_path, 'w')
        self.proc = subprocess.Popen(args, env=env, cwd=str(ROOT), stdout=self._log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> Optional[int]:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
                self.proc.wait(timeout=timeout)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


class Driver:
    """The test's side of the graph: receives state, sends commands, calls services."""

    def __init__(self, name: str) -> None:
        self.node = Node(name)
        self.executor = SingleThreadedExecutor()
        self.executor.add_node(self.node)
        self.states: List[JointState] = []
        self.clocks: List[float] = []
        self.status: List[dict] = []
        self.impacts: List[dict] = []
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(JointState, '/joint_states', self.states.append, reliable)
        self.node.create_subscription(Clock, '/clock',
                                      lambda m: self.clocks.append(_stamp_s(m.clock)), reliable)
        self.node.create_subscription(String, '/sim_bridge/status',
                                      lambda m: self.status.append(json.loads(m.data)), reliable)
        self.node.create_subscription(
            String, '/sim_bridge/impacts', lambda m: self.impacts.append(json.loads(m.data)),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                       durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.pub = self.node.create_publisher(Float64MultiArray, '/effort_controller/commands',
                                              reliable)

    def spin_until(self, cond: Callable[[], bool], timeout: float, what: str,
                   bridge: Optional[Bridge] = None) -> None:
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                extra = '' if bridge is None else '\nbridge log:\n' + bridge.log()[-3000:]
                raise AssertionError(f'timed out waiting for {what}{extra}')
            if bridge is not None and bridge.proc.poll() is not None and not cond():
                raise AssertionError(f'bridge exited ({bridge.proc.returncode}) while waiting '
                                     f'for {what}:\n{bridge.log()[-3000:]}')
            self.executor.spin_once(timeout_sec=0.01)

    def next_state(self, bridge: Bridge, timeout: float = 10.0,
                   after: Optional[JointState] = None) -> JointState:
        """The next joint state (with ``after``: the first one stamped later than it)."""
        count = len(self.states)
        if after is None:
            self.spin_until(lambda: len(self.states) > count, timeout, 'a joint state', bridge)
            return self.states[-1]
        t_after = _stamp_s(after.header.stamp)

        def later() -> Optional[JointState]:
            return next((m for m in reversed(self.states)
                         if _stamp_s(m.header.stamp) > t_after), None)

        self.spin_until(lambda: later() is not None, timeout,
                        f'a joint state after t = {t_after}', bridge)
        # the earliest one later than t_after
        return next(m for m in self.states if _stamp_s(m.header.stamp) > t_after)

    def send(self, values) -> None:
        self.pub.publish(Float64MultiArray(data=[float(v) for v in values]))

    def call(self, srv_type, name: str, request, bridge: Bridge, timeout: float = 10.0):
        client = self.node.create_client(srv_type, name)
        try:
            self.spin_until(lambda: client.service_is_ready(), timeout, f'service {name}',
                            bridge)
            future = client.call_async(request)
            self.spin_until(future.done, timeout, f'response of {name}', bridge)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def set_param(self, bridge: Bridge, name: str, value):
        pv = ParameterValue()
        if isinstance(value, int):
            pv.type, pv.integer_value = ParameterType.PARAMETER_INTEGER, value
        else:
            pv.type, pv.double_value = ParameterType.PARAMETER_DOUBLE, float(value)
        req = SetParameters.Request(parameters=[ParameterMsg(name=name, value=pv)])
        return self.call(SetParameters, '/sim_bridge/set_parameters', req, bridge).results[0]

    def close(self) -> None:
        self.executor.shutdown()
        self.node.destroy_node()


@pytest.fixture(scope='module')
def ros():
    rclpy.init()
    yield
    rclpy.shutdown()


@pytest.fixture
def tmp_dir():
    with tempfile.TemporaryDirectory(prefix='sim_bridge_test_') as tmp:
        yield Path(tmp)


@pytest.fixture(scope='module')
def ur5():
    return RobotModel.from_name('ur5')


def gravity_command(model: RobotModel, msg: JointState, names: List[str]) -> np.ndarray:
    """Pinocchio gravity torques for the state in ``msg``, in the order of ``names``."""
    by_name = dict(zip(msg.name, msg.position))
    q = np.array([by_name[j] for j in model.joint_names])
    g = model.update(q, np.zeros(model.n)).g
    g_by_name = dict(zip(model.joint_names, g))
    return np.array([g_by_name[j] for j in names])


def test_lockstep_applies_commands(ros, tmp_dir, ur5):
    """Commands are applied in lockstep: stamps advance one control period per command, the
    effort field echoes the command, and a torque on the elbow moves the elbow that way."""
    joints = list(reversed(UR5_JOINTS))  # a permuted command order, matched by name
    report = tmp_dir / 'report.json'
    steps = 60
    bridge = Bridge({'joints': joints, 'control_rate_hz': 200.0, 'wall_distance': 0.3,
                     'command_timeout_s': 5.0, 'duration_s': steps * 0.005,
                     'report_path': str(report)}, tmp_dir)
    driver = Driver('lockstep_driver')
    try:
        first = driver.next_state(bridge, timeout=40.0)
        assert list(first.name) == joints
        # Before the first command the state is republished (~every 50 ms) at t = 0.
        second = driver.next_state(bridge)
        assert _stamp_s(second.header.stamp) == _stamp_s(first.header.stamp) == 0.0
        extra = np.zeros(len(joints))
        extra[joints.index('elbow_joint')] = 8.0
        msg = second
        sent, stamps, elbow = [], [], []
        for _ in range(steps):
            cmd = gravity_command(ur5, msg, joints) + extra
            driver.send(cmd)
            sent.append(cmd)
            msg = driver.next_state(bridge, after=msg)
            stamps.append(_stamp_s(msg.header.stamp))
            np.testing.assert_allclose(msg.effort, cmd, atol=1e-9)
            elbow.append(dict(zip(msg.name, msg.position))['elbow_joint'])
        np.testing.assert_allclose(np.diff(stamps), 0.005, atol=1e-9)
        assert stamps[0] == pytest.approx(0.005, abs=1e-9)
        assert elbow[-1] - elbow[0] > 0.005  # positive torque: positive motion
        assert dict(zip(msg.name, msg.velocity))['elbow_joint'] > 0.05
        driver.spin_until(lambda: driver.clocks and driver.clocks[-1] >= stamps[-1], 5.0,
                          '/clock', bridge)
        assert stamps[-1] in driver.clocks
        # duration_s reached: the bridge exits by itself with 0 and writes its report.
        bridge.proc.wait(timeout=20)
        assert bridge.proc.returncode == 0, bridge.log()
        rep = json.loads(report.read_text())
        assert rep['control_steps'] == steps
        assert rep['missed_commands'] == 0 and rep['commands_rejected'] == 0
        assert rep['sim_time_s'] == pytest.approx(steps * 0.005)
        assert rep['wall_distance_m'] == pytest.approx(0.3)
        assert rep['impacts'] == []
        assert rep['real_time_factor'] > 0
        for key in ('max_abs_velocity_over_limit', 'position_limit_violations',
                    'clipped_per_joint', 'wall_time_s'):
            assert key in rep
    finally:
        driver.close()
        bridge.stop()


def test_bad_commands_timeouts_and_services(ros, tmp_dir, ur5):
    """Bad commands are rejected and counted while the sim runs on; without commands the
    bridge times out, applies the safe torque and keeps publishing; reset/pause/parameters."""
    report = tmp_dir / 'report.json'
    bridge = Bridge({'control_rate_hz': 200.0, 'command_timeout_s': 0.1,
                     'max_missed_commands': 3, 'wall_distance': 0.3, 'seed': 1,
                     'status_period_s': 0.02, 'report_path': str(report)}, tmp_dir)
    driver = Driver('fault_driver')
    joints = UR5_JOINTS
    try:
        msg = driver.next_state(bridge, timeout=40.0)
        for _ in range(10):
            good = gravity_command(ur5, msg, joints)
            driver.send(good)
            msg = driver.next_state(bridge, after=msg)
        t_before = _stamp_s(msg.header.stamp)
        # NaN and wrong length: rejected, the sim keeps stepping with the last good command.
        driver.send([0.0, float('nan'), 0.0, 0.0, 0.0, 0.0])
        msg = driver.next_state(bridge, after=msg)
        np.testing.assert_allclose(msg.effort, good, atol=1e-9)
        driver.send([1.0, 2.0, 3.0])
        msg = driver.next_state(bridge, after=msg)
        np.testing.assert_allclose(msg.effort, good, atol=1e-9)
        driver.send(np.full(6, 1e6))  # absurd magnitude
        msg = driver.next_state(bridge, after=msg)
        np.testing.assert_allclose(msg.effort, good, atol=1e-9)
        assert _stamp_s(msg.header.stamp) == pytest.approx(t_before + 0.015, abs=1e-9)
        driver.spin_until(lambda: driver.status and driver.status[-1]['commands_rejected'] == 3,
                          5.0, 'status with 3 rejected commands', bridge)
        status = driver.status[-1]
        assert status['reject_reasons'] == {'not_finite': 1, 'wrong_length': 1, 'absurd': 1}
        assert status['missed_commands'] <= 1  # the test stopped answering to read this
        # Stop sending: a step per timeout, then after 3 misses the safe torque in real time
        # (a step per control period of wall time, not one per timeout), still publishing.
        silent: List[JointState] = []
        for _ in range(6):
            silent.append(driver.next_state(bridge, timeout=5.0, after=silent[-1] if silent
                                            else msg))
        stamps = [_stamp_s(m.header.stamp) for m in silent]
        np.testing.assert_allclose(np.diff(stamps), 0.005, atol=1e-9)
        np.testing.assert_allclose(silent[1].effort, good, atol=1e-9)  # misses 1-2: last cmd
        last = silent[-1]
        q = np.array(last.position)
        dq = np.array(last.velocity)
        # Safe torque g(q) - M(q) dq / 0.2 s, evaluated at the state before the last step.
        prev = silent[-2]
        st = ur5.update(np.array(prev.position), np.array(prev.velocity))
        expected = st.g - st.M @ np.array(prev.velocity) / 0.2
        np.testing.assert_allclose(last.effort, expected, atol=0.05 + 0.02 * np.abs(
            expected).max())
        driver.spin_until(lambda: driver.status[-1]['mode'] == 'safe', 5.0, 'safe mode', bridge)
        n_states, steps = len(driver.states), driver.status[-1]['watchdog_steps']
        t0 = time.monotonic()
        driver.spin_until(lambda: len(driver.states) >= n_states + 40, 10.0, '40 safe states',
                          bridge)
        held = time.monotonic() - t0
        # 40 steps at one per timeout would take 4 s; real time takes 0.2 s (2 s: a slow day)
        assert held < 40 * 0.1 / 2, f'{held:.2f} s for 40 safe steps: crawling'
        driver.spin_until(lambda: driver.status[-1]['watchdog_steps'] >= steps + 40, 5.0,
                          'watchdog steps counted', bridge)
        assert driver.status[-1]['missed_commands'] >= 3
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(dq))
        # Commands return: normal operation again (answer the newest state each time).
        # The status goes out every status_period_s of wall time, so keep answering until one
        # taken while commands flow shows the recovery (10 quick steps may all fall between
        # two status messages).
        n_status = len(driver.status)
        msg = driver.states[-1]

        def recovered():
            return any(st['mode'] == 'running' and st['consecutive_missed'] == 0
                       for st in driver.status[n_status:])
        for _ in range(400):
            driver.send(gravity_command(ur5, msg, joints))
            msg = driver.next_state(bridge, after=msg)
            msg = driver.states[-1]
            if recovered():
                break
        assert recovered(), 'the bridge did not return to running mode'

        # Parameters: an invalid combination is refused with a reason; a new seed + reset
        # moves the wall.
        bad = driver.set_param(bridge, 'wall_distance_min', 0.5)
        assert not bad.successful and 'wall_distance_max' in bad.reason
        assert driver.set_param(bridge, 'wall_distance', -1.0).successful
        distances = []
        for seed in (1, 2):
            assert driver.set_param(bridge, 'seed', seed).successful
            res = driver.call(Trigger, '/sim_bridge/reset', Trigger.Request(), bridge)
            assert res.success, res.message
            distances.append(float(res.message.split('wall distance ')[1].split()[0]))
        assert distances[0] != distances[1]
        assert all(0.08 <= d <= 0.25 for d in distances)
        # After the reset the state is republished before any step.
        msg = driver.next_state(bridge)
        res = driver.call(SetBool, '/sim_bridge/pause', SetBool.Request(data=True), bridge)
        assert res.success
        paused = [driver.next_state(bridge) for _ in range(2)]
        assert _stamp_s(paused[0].header.stamp) == _stamp_s(paused[1].header.stamp)
        driver.call(SetBool, '/sim_bridge/pause', SetBool.Request(data=False), bridge)
        msg = driver.next_state(bridge)
        t_resume = _stamp_s(msg.header.stamp)
        driver.send(gravity_command(ur5, msg, joints))
        driver.spin_until(lambda: _stamp_s(driver.states[-1].header.stamp) > t_resume, 5.0,
                          'a step after pause', bridge)
    finally:
        code = bridge.stop(signal.SIGINT)
        driver.close()
    assert code == 0, bridge.log()[-3000:]
    rep = json.loads(report.read_text())
    assert rep['commands_rejected'] == 3
    # 3 timeouts, then the real-time hold (its steps are watchdog steps, not more misses)
    assert rep['missed_commands'] >= 3
    assert rep['watchdog_steps'] >= 40
    assert rep['safe_steps'] >= 43
    assert rep['resets'] == 2
    assert rep['wall_distance_m'] == pytest.approx(distances[-1])
    assert 'command rejected' in bridge.log()


def test_invalid_parameters_exit_with_reason(ros, tmp_dir):
    """A physics/control ratio that is not an integer is refused at start-up, with exit 2."""
    bridge = Bridge({'control_rate_hz': 300.0}, tmp_dir)
    try:
        code = bridge.proc.wait(timeout=40)
    finally:
        bridge.stop()
    assert code == 2
    assert 'must be an integer' in bridge.log()


def test_acceleration_interface_realtime(ros, tmp_dir, ur5):
    """command_interface=acceleration: q̈ = 0 is held by inverse dynamics (the arm stays at
    rest under gravity); timing=realtime: sim time follows the wall clock."""
    bridge = Bridge({'command_interface': 'acceleration', 'timing': 'realtime',
                     'control_rate_hz': 100.0, 'wall_distance': 0.3,
                     'command_timeout_s': 0.5}, tmp_dir)
    driver = Driver('accel_driver')
    accel = driver.node.create_publisher(Float64MultiArray, '/acceleration_controller/commands',
                                         10)
    try:
        first = driver.next_state(bridge, timeout=40.0)
        q0 = np.array(first.position)
        accel.publish(Float64MultiArray(data=[0.0] * 6))
        msg = driver.next_state(bridge, after=first)
        t_wall = time.monotonic()
        t_sim = _stamp_s(msg.header.stamp)
        while time.monotonic() - t_wall < 2.0:
            accel.publish(Float64MultiArray(data=[0.0] * 6))
            msg = driver.next_state(bridge, after=msg)
        rate = (_stamp_s(msg.header.stamp) - t_sim) / (time.monotonic() - t_wall)
        # Never ahead of the wall clock: one tick per control period, run back to back only to
        # catch up (up to 10 periods behind: lockstep.run_realtime), so over 2 s at most those
        # 10 periods and the two end states' latencies (2 periods) ahead, 6 %; measured
        # 0.9986-1.0049. Behind it only while the process does not run (a loaded machine: 10
        # periods behind, the bridge resynchronises and loses that time); 0.6 allows 0.8 s of
        # that in the 2 s.
        print(f'sim time / wall time over 2 s: {rate:.4f}')
        assert 0.6 < rate <= 1.06, rate
        assert np.abs(np.array(msg.velocity)).max() < 1e-3
        assert np.abs(np.array(msg.position) - q0).max() < 1e-3
        # The effort field is the inverse-dynamics torque: gravity holding the arm.
        g = ur5.update(np.array(msg.position), np.zeros(6)).g
        np.testing.assert_allclose(msg.effort, g, atol=0.01 * np.abs(g).max())
    finally:
        driver.close()
        bridge.stop()


def test_impact_records_are_bounded_in_memory(ros, monkeypatch):
    """A bridge left running keeps only the last MAX_REPORTED_IMPACTS records; counts stay
    exact."""
    import sim_bridge.node as bridge_node
    from sim_bridge.world import StepResult

    class Event:
        def __init__(self, k):
            self.k = k

        def to_dict(self):
            return {'t_s': 0.01 * self.k}

    monkeypatch.setattr(bridge_node, 'MAX_REPORTED_IMPACTS', 3)
    node = bridge_node.SimBridgeNode()
    try:
        result = StepResult(time=0.0, n_steps=1, tau_applied=np.zeros(node.dof),
                            clipped_joints=(), clipped_steps=0,
                            new_impacts=[Event(k) for k in range(5)], contact_steps=0,
                            other_contact_steps=0)
        node._publish_impacts(result)
        report = node.report()
        assert [r['index'] for r in report['impacts']] == [2, 3, 4]
        assert report['impacts_left_out_of_report'] == 2
        assert report['impact_count'] == 5
        assert node.published_phase['before_first_step']['/sim_bridge/impacts'] == 5
    finally:
        node.world.close()
        node.destroy_node()
