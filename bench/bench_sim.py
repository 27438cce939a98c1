# SPDX-License-Identifier: BSD-3-Clause
"""Benchmarks of the simulation bridge (figures only, no thresholds).

1. Physics steps per second of :class:`sim_bridge.world.SimWorld` (UR5, free motion and while
   pressed on the wall).
2. Closed-loop real-time factor of the lockstep ``sim_bridge`` node at 200 Hz and 1 kHz control,
   with a trivial controller process (Pinocchio gravity compensation, no QP) on the other side
   of DDS. These are floors: the same loop with the impact-aware QP can only be slower. Three
   interfaces, each row in the same run (``--interfaces``):
   - ``minimal``: the controller reads /joint_states and writes the effort command, nothing
     else, and no recorder runs;
   - ``node``: the controller node's own DDS interface without its QP: it runs on sim time
     (subscribes to /clock), takes the wrench with each state, and writes the effort, the
     acceleration and the per-step status array every step, and a status string as
     long as the real full one (~1.9 kB) every 0.1 s of sim time, each with the real node's
     QoS;
   - ``node+bag``: ``node`` with the recorder writing every experiment topic to a bag, as
     ``impact_qp experiment`` runs it (the bridge waits for the recorder before stepping).
   ``--with-experiment`` adds the real thing for comparison (``impact_qp experiment --scenario
   stabilization --mode impact-aware``, same duration and rate).
3. ``--calibrate``: the restitution-velocity-threshold calibration of docs/sim_bridge.md (rebound
   ratio at 0.1/0.3/0.7 m/s and force steadiness of a steady push for a set of thresholds).

Run from the repository root: ``python bench/bench_sim.py [--sim-seconds 10] [--calibrate]``.
``--floor`` runs only the closed-loop rows (all three interfaces and the experiment).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def bench_physics(seconds: float = 3.0) -> Dict[str, float]:
    """Physics steps per second of the world in free motion and in sustained contact."""
    from sim_bridge.world import SimWorld, WorldConfig

    out = {}
    with SimWorld(WorldConfig(robot='ur5', wall_distance=0.0)) as world:
        world.reset_stats()
        n = world.dof
        start = time.perf_counter()
        steps = 0
        while time.perf_counter() - start < seconds / 2:
            world.step(world.gravity_torques(), 5)
            steps += 5
        out['free_steps_per_s'] = steps / (time.perf_counter() - start)
        world.reset_stats()
        start = time.perf_counter()
        steps = 0
        while time.perf_counter() - start < seconds / 2:
            q, dq = world.state()
            tau = (world.gravity_torques(q) + world.contact_jacobian(q).T @ (-world.n * 30.0)
                   - world.mass_matrix(q) @ dq * 10.0)
            world.step(tau, 5)
            steps += 5
        out['pressed_steps_per_s'] = steps / (time.perf_counter() - start)
        out['pressed_force_N'] = float(world.n @ world.contact_wrench()[0])
        out['pressed_contact_fraction'] = world.stats['contact_steps'] / max(
            world.stats['physics_steps'], 1)
        out['dof'] = n
    return out


# ---------------------------------------------------------------------- trivial controller
STATUS_PAD = 1900    # bytes of a typical full /impact_qp_controller/status message
STATUS_PERIOD_S = 0.1   # the controller's default status_period_s


def run_controller(robot: str, interface: str = 'minimal', idle_exit_s: float = 3.0) -> None:
    """Gravity compensation from every /joint_states message (the bench's other side).

    ``interface`` is ``minimal`` (state in, effort out) or ``node`` (the controller node's
    topics, QoS and sim time, without its QP); see the module docstring.
    """
    import rclpy
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String
    from geometry_msgs.msg import WrenchStamped

    from impact_qp.nodes.controller import (ACCEL_TOPIC, EFFORT_TOPIC, NODE_NAME, STATUS_TOPIC,
                                            STEP_STATUS_TOPIC, WRENCH_TOPIC)
    from impact_qp.status import step_fields
    from impact_qp.nodes.fastwait import take_latest
    from impact_qp.core.robot_model import RobotModel

    import pinocchio as pin

    full = interface == 'node'
    rclpy.init()
    if full:
        node = Node(NODE_NAME, parameter_overrides=[Parameter('use_sim_time', value=True)])
        out_qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    else:
        node = Node('bench_controller', start_parameter_services=False, enable_rosout=False)
        out_qos = QoSProfile(depth=10)
    model = RobotModel.from_name(robot)
    pub = node.create_publisher(Float64MultiArray, EFFORT_TOPIC, out_qos)
    accel_pub = node.create_publisher(Float64MultiArray, ACCEL_TOPIC, out_qos) if full else None
    status_pub = node.create_publisher(String, STATUS_TOPIC, out_qos) if full else None
    step_pub = (node.create_publisher(Float64MultiArray, STEP_STATUS_TOPIC, out_qos)
                if full else None)
    step_size = sum(size for _, size in step_fields(model.n))
    wrench_sub = (node.create_subscription(WrenchStamped, WRENCH_TOPIC, lambda m: None, 10)
                  if full else None)
    state = {'last': time.monotonic() + 30.0, 'order': None, 'force': 0.0,
             'status_t': -1.0}
    pad = 'x' * STATUS_PAD

    def on_state(msg: JointState) -> None:
        if wrench_sub is not None:
            wrench = take_latest(wrench_sub)
            if wrench is not None:
                state['force'] = wrench.wrench.force.z
        if state['order'] is None:
            state['order'] = [list(msg.name).index(j) for j in model.joint_names]
        order = state['order']
        q = np.asarray(msg.position)[order]
        g = pin.computeGeneralizedGravity(model.model, model.data, q)
        tau = np.empty(len(order))
        tau[order] = g
        pub.publish(Float64MultiArray(data=tau.tolist()))
        if full:
            accel_pub.publish(Float64MultiArray(data=[0.0] * len(order)))
            stamp = msg.header.stamp
            t = stamp.sec + 1e-9 * stamp.nanosec
            if not 0.0 <= t - state['status_t'] < STATUS_PERIOD_S:
                state['status_t'] = t
                status_pub.publish(String(data=f'{{"t": {stamp.sec}.{stamp.nanosec:09d}, '
                                          f'"f": {state["force"]:.9g}, "pad": "{pad}"}}'))
            step_pub.publish(Float64MultiArray(data=[t, state['force']] + [0.0] *
                                               (step_size - 2)))
        state['last'] = time.monotonic()

    sub = node.create_subscription(JointState, '/joint_states', on_state, 10)
    # Lean loop: a wait set with the state subscription only (executor.spin_once costs ~0.2 ms
    # per call); see impact_qp.nodes.fastwait. /clock, the wrench and the parameter services
    # are left to queue, as the real node serves them every 20 ms.
    from rclpy.impl.implementation_singleton import rclpy_implementation as impl
    wait_set = impl.WaitSet(1, 0, 0, 0, 0, 0, node.context.handle)
    try:
        while rclpy.ok() and time.monotonic() - state['last'] < idle_exit_s:
            with sub.handle:
                wait_set.clear_entities()
                wait_set.add_subscription(sub.handle)
                wait_set.wait(100_000_000)
                taken = (sub.handle.take_message(sub.msg_type, sub.raw)
                         if wait_set.get_ready_entities('subscription') else None)
            if taken is not None:
                on_state(taken[0])
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


# ---------------------------------------------------------------------- closed loop
def _env(domain: int) -> Dict[str, str]:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONPATH'] = os.pathsep.join(
        [str(ROOT)] + [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    return env


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()


def bench_lockstep(control_rate_hz: float, sim_seconds: float, robot: str = 'ur5',
                   interface: str = 'minimal') -> Optional[dict]:
    """Run bridge + trivial controller (+ recorder for ``node+bag``) for ``sim_seconds`` of sim
    time; return the bridge report."""
    from impact_qp.study.engine import ros_domain
    record = interface == 'node+bag'
    # a domain no other run on this host holds (a random one can fall on a running one's)
    with ros_domain() as domain, tempfile.TemporaryDirectory() as tmp:
        env = _env(domain)
        report = Path(tmp) / 'report.json'
        procs = []
        bridge_args = []
        if record:
            from impact_qp.experiment import RECORDER, recorder_command
            procs.append(subprocess.Popen(
                recorder_command(sys.executable, Path(tmp) / 'bag') + ['--log-level', 'warn'],
                env=env, start_new_session=True, cwd=str(ROOT)))
            bridge_args = ['-p', 'min_subscribers:=1', '-p', f'wait_for_subscriber:={RECORDER}']
        procs.append(subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), '--controller', '--robot', robot,
             '--interface', 'minimal' if interface == 'minimal' else 'node'],
            env=env, start_new_session=True, cwd=str(ROOT)))
        bridge = subprocess.Popen(
            [sys.executable, '-m', 'sim_bridge.node', '--ros-args', '-p', f'robot:={robot}',
             '-p', f'control_rate_hz:={control_rate_hz}', '-p', f'duration_s:={sim_seconds}',
             '-p', f'report_path:={report}', '-p', 'wall_distance:=0.3', *bridge_args,
             '--log-level', 'warn'], env=env, start_new_session=True, cwd=str(ROOT))
        try:
            bridge.wait(timeout=120 + 10 * sim_seconds)
        finally:
            _stop(bridge)
            for proc in procs:
                _stop(proc)
        if not report.exists():
            return None
        return json.loads(report.read_text())


def bench_experiment(control_rate_hz: float, sim_seconds: float, robot: str = 'ur5'
                     ) -> Optional[dict]:
    """The real thing: ``impact_qp experiment`` (stabilization, impact-aware, with its bag)."""
    from impact_qp.experiment import ExperimentError, run_experiment
    with tempfile.TemporaryDirectory() as tmp:
        try:
            run_experiment('stabilization', 'impact-aware', tmp, quiet=True, robot=robot,
                           duration=sim_seconds, control_rate=control_rate_hz)
        except ExperimentError as exc:
            print(f'experiment failed: {exc}', file=sys.stderr)
            return None
        rep = json.loads((Path(tmp) / 'bridge_report.json').read_text())
        ctl = Path(tmp) / 'controller_report.json'
        if ctl.exists():
            rep['controller_answer_ms'] = json.loads(ctl.read_text()).get('answer_ms')
        return rep


def print_lockstep(label: str, rate: float, rep: Optional[dict]) -> None:
    """One line per closed-loop run: real-time factor and where a period goes."""
    if rep is None:
        print(f'lockstep {rate:6g} Hz {label:>10}: no report (a process failed)', flush=True)
        return
    split = rep.get('lockstep_ms_per_step') or {}
    parts = ', '.join(f'{k[:-3]} {v:.3f}' for k, v in split.items())
    print(f'lockstep {rate:6g} Hz {label:>10}: real-time factor '
          f'{rep["real_time_factor"]:.2f} ({rep["control_steps"]} control steps, '
          f'{rep["sim_time_s"]:.1f} s sim in {rep["wall_time_s"]:.2f} s wall, '
          f'{1e3 * rep["wall_time_s"] / max(rep["control_steps"], 1):.3f} ms per '
          f'period: {parts} ms; missed {rep["missed_commands"]}, rejected '
          f'{rep["commands_rejected"]})', flush=True)
    ctl = rep.get('controller_answer_ms')
    if ctl and 'wait_command_ms' in split:
        # The bridge waits from its state's publish to the stamped command: the controller's
        # parse, step and that publish, and the rest of the wait is the DDS round trip (both
        # deliveries and the wake-ups). The bare arrays and the status are published after
        # it, while the bridge steps.
        inside = ctl['parse'] + ctl['step'] + ctl['publish_command']
        print(f'lockstep {rate:6g} Hz {label:>10} per period [ms]: bridge physics '
              f'{split.get("physics_ms", float("nan")):.3f}, bridge publish '
              f'{split.get("publish_ms", float("nan")):.3f}, DDS round trip '
              f'{split["wait_command_ms"] - inside:.3f}, controller parse {ctl["parse"]:.3f}, '
              f'step {ctl["step"]:.3f}, publish command {ctl["publish_command"]:.3f} '
              f'(then effort and q̈ {ctl["publish_arrays"]:.3f}, status '
              f'{ctl["publish_status"]:.3f})', flush=True)


# ---------------------------------------------------------------------- calibration
def calibrate(thresholds: List[float], forces: List[float], robot: str = 'ur5') -> None:
    """Rebound ratios and steady-push force quality per restitution velocity threshold."""
    from sim_bridge.world import SimWorld, WorldConfig

    offset = (0.0, 0.0, 0.015) if robot == 'panda' else None
    for thr in thresholds:
        cfg = WorldConfig(robot=robot, contact_offset=offset, gravity=False, wall_distance=0.004,
                          restitution_velocity_threshold=thr)
        ratios = []
        with SimWorld(cfg) as world:
            n = world.n
            for v in (0.1, 0.3, 0.7):
                world.reset()
                q = world.state()[0]
                world.set_state(q, np.linalg.pinv(world.contact_jacobian(q)) @ (-n * v))
                for _ in range(100):
                    world.step(np.zeros(world.dof), 1)
                    if world.impacts:
                        break
                ratios.append(world.impacts[0].restitution_ratio if world.impacts else np.nan)
        line = [f'threshold {thr:5.3f} m/s  rebound ratio at 0.1/0.3/0.7 m/s: '
                + ' / '.join(f'{r:.3f}' for r in ratios)]
        for fstar in forces:
            line.append(_press(robot, offset, thr, fstar))
        print('\n    '.join(line), flush=True)


def _press(robot: str, offset, thr: float, fstar: float, rate: int = 200) -> str:
    """Approach at 0.1 m/s, then push with f* for 2 s (200 Hz torque, held 5 physics steps)."""
    from sim_bridge.world import SimWorld, WorldConfig

    cfg = WorldConfig(robot=robot, contact_offset=offset, wall_distance=0.03,
                      restitution_velocity_threshold=thr)
    with SimWorld(cfg) as world:
        n = world.n
        q0, _ = world.state()
        p0 = world.contact_point()
        J = world.contact_jacobian()
        m_eff = 1.0 / float(n @ J @ np.linalg.solve(world.mass_matrix(), J.T) @ n)
        per_step: List[float] = []
        for k in range(2 * rate):
            q, dq = world.state()
            J = world.contact_jacobian(q)
            p = world.contact_point()
            v = J @ dq
            et = (p0 - p) - n * (n @ (p0 - p))
            F = 400.0 * et - 40.0 * (v - n * (n @ v))
            if world.impacts or world.in_contact:
                F += -n * fstar
            else:
                F += -n * 50.0 * (0.1 - float(-n @ v))
            Jp = np.linalg.pinv(J)
            N = np.eye(world.dof) - Jp @ J
            tau = (world.gravity_torques(q) + J.T @ F
                   + world.mass_matrix(q) @ (N @ (-20.0 * (q - q0) - 10.0 * dq)))
            world.step(tau, 1000 // rate)
            per_step.append(float(n @ world.contact_wrench(last_physics_step=True)[0]))
        f = np.array(per_step[rate:])
        last = world.impacts[-1].t_s if world.impacts else float('nan')
        return (f'f* {fstar:5.1f} N (m_eff {m_eff:.2f} kg, 5.5 f* dt/m_eff = '
                f'{5.5 * fstar * 1e-3 / m_eff:.3f} m/s): mean {f.mean():7.2f} N, '
                f'std {f.std() / max(abs(f.mean()), 1e-9) * 100:6.1f} %, zero-force steps '
                f'{np.mean(f < 1e-6) * 100:5.1f} %, impacts {len(world.impacts)}, last at '
                f'{last:.3f} s')


def print_period_ratios(rate: float, reports: Dict[str, Optional[dict]]) -> None:
    """Wall time per period of each row relative to the first, from this run only."""
    periods = {k: r['wall_time_s'] / max(r['control_steps'], 1) for k, r in reports.items()
               if r is not None}
    if len(periods) < 2:
        return
    base, base_period = next(iter(periods.items()))
    line = f'lockstep {rate:6g} Hz period relative to {base}: ' + ', '.join(
        f'{k} {p / base_period:.2f}x' for k, p in periods.items() if k != base)
    if 'experiment' in periods and 'node+bag' in periods:
        line += (f'; experiment / node+bag '
                 f'{periods["experiment"] / periods["node+bag"]:.2f}x')
    print(line, flush=True)


def main(argv: Optional[List[str]] = None) -> int:
    """Parse the options and print the figures."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--controller', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--interface', default='minimal', help=argparse.SUPPRESS)
    parser.add_argument('--robot', default='ur5')
    parser.add_argument('--sim-seconds', type=float, default=10.0,
                        help='sim time per closed-loop run [s]')
    parser.add_argument('--rates', default='200,1000', help='control rates [Hz]')
    parser.add_argument('--interfaces', default='minimal',
                        help='comma-separated trivial-controller interfaces: minimal, node, '
                             'node+bag (see the module docstring)')
    parser.add_argument('--with-experiment', action='store_true',
                        help='also run impact_qp experiment at each rate')
    parser.add_argument('--floor', action='store_true',
                        help='closed loop only, every interface and the experiment')
    parser.add_argument('--calibrate', action='store_true',
                        help='also run the restitution threshold calibration')
    parser.add_argument('--skip-closed-loop', action='store_true')
    args = parser.parse_args(argv)
    if args.controller:
        run_controller(args.robot, args.interface)
        return 0
    interfaces = [i.strip() for i in args.interfaces.split(',') if i.strip()]
    if args.floor:
        interfaces, args.with_experiment = ['minimal', 'node', 'node+bag'], True
    unknown = sorted(set(interfaces) - {'minimal', 'node', 'node+bag'})
    if unknown:
        parser.error(f'unknown interface(s) {unknown}: use minimal, node or node+bag')
    if not args.floor:
        phys = bench_physics()
        print(f'SimWorld (ur5, {phys["dof"]} joints, 1 kHz physics): '
              f'{phys["free_steps_per_s"]:.0f} physics steps/s free, '
              f'{phys["pressed_steps_per_s"]:.0f} steps/s pressed on the wall '
              f'(contact in {phys["pressed_contact_fraction"] * 100:.0f} % of the steps, '
              f'{phys["pressed_force_N"]:.2f} N)', flush=True)
    if not args.skip_closed_loop:
        for rate in (float(r) for r in args.rates.split(',')):
            reports = {}
            for interface in interfaces:
                reports[interface] = bench_lockstep(rate, args.sim_seconds, args.robot,
                                                    interface)
                print_lockstep(interface, rate, reports[interface])
            if args.with_experiment:
                reports['experiment'] = bench_experiment(rate, args.sim_seconds, args.robot)
                print_lockstep('experiment', rate, reports['experiment'])
            print_period_ratios(rate, reports)
    if args.calibrate:
        calibrate([0.0, 0.02, 0.04, 0.06, 0.08, 0.1, 0.15], [20.0, 57.0, 100.0, 150.0],
                  args.robot)
    return 0


if __name__ == '__main__':
    sys.exit(main())
