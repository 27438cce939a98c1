# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp soak``: long lockstep run of repeated impacts at random wall positions.

The bridge and the controller run as separate processes for ``--sim-minutes`` of simulated time.
Every ``--episode-s`` the driver gives the bridge a new seed (parameter service), resets the world
(``/sim_bridge/reset``) and the controller (``/impact_qp_controller/reset``): a new approach and
a new impact. It checks every command and status for NaN, every impact against the impulsive
torque bound, the processes for crashes, and samples their resident memory once per simulated
minute. It prints the figures and writes them to ``OUT/soak.json``; the exit code is non-zero
when any check fails.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from impact_qp.experiment import (BRIDGE, CONTROLLER, ExperimentError, Processes,
                                  build_parameters, params_file_text)


def rss_kib(pid: int) -> int:
    """Resident set size of a process [KiB] (Linux /proc)."""
    with open(f'/proc/{pid}/status') as fh:
        for line in fh:
            if line.startswith('VmRSS:'):
                return int(line.split()[1])
    return 0


def run_soak(out: str, sim_minutes: float = 30.0, episode_s: float = 3.0,
             scenario: str = 'stabilization', mode: str = 'impact-aware', seed0: int = 1000,
             domain_id: Optional[int] = None, **param_options) -> Dict[str, Any]:
    """Run the soak; return (and write) its figures. Raises ExperimentError on a crash.

    The ROS domain: ``domain_id``, else $IMPACT_QP_SOAK_DOMAIN, else one leased for the run
    (:func:`impact_qp.study.engine.ros_domain`: no other run on this host holds it)."""
    if domain_id is None:
        if os.environ.get('IMPACT_QP_SOAK_DOMAIN'):
            domain_id = int(os.environ['IMPACT_QP_SOAK_DOMAIN'])
        else:
            from impact_qp.study.engine import ros_domain
            with ros_domain() as leased:
                return run_soak(out, sim_minutes, episode_s, scenario, mode, seed0,
                                domain_id=leased, **param_options)
    import rclpy
    from rcl_interfaces.srv import SetParameters
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64MultiArray, String
    from std_srvs.srv import Trigger

    out_dir = Path(out).resolve()
    (out_dir / 'logs').mkdir(parents=True, exist_ok=True)
    params = build_parameters(scenario, mode, duration=0.0, seed=seed0, **param_options)
    params[BRIDGE]['duration_s'] = 0.0
    params[BRIDGE]['report_path'] = str(out_dir / 'bridge_report.json')
    params[CONTROLLER]['report_path'] = str(out_dir / 'controller_report.json')
    params_yaml = out_dir / 'params.yaml'
    params_yaml.write_text(params_file_text(params))
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    bound = float(np.min(params[CONTROLLER].get('impulsive_torque_max', [200.0])))

    procs = Processes(out_dir / 'logs', env)
    rclpy.init(args=[])
    node = Node('impact_qp_soak_driver')
    state: Dict[str, Any] = {'t': 0.0, 'nan_commands': 0, 'nan_status': 0, 'commands': 0,
                             'impacts': [], 'qp_failures_seen': 0}

    def on_clock(msg):
        state['t'] = msg.clock.sec + 1e-9 * msg.clock.nanosec

    def on_cmd(msg):
        state['commands'] += 1
        if not all(math.isfinite(v) for v in msg.data):
            state['nan_commands'] += 1

    def on_status(msg):
        try:
            data = json.loads(msg.data)
        except ValueError:
            state['nan_status'] += 1
            return
        if any(not math.isfinite(v) for v in data.get('tau', [])):
            state['nan_status'] += 1

    def on_step_status(msg):
        # The per-step part of the status (every step; the JSON comes only when due).
        if not all(math.isfinite(v) for v in msg.data):
            state['nan_status'] += 1

    def on_impact(msg):
        ev = json.loads(msg.data)
        # Whole arm: every contacting link's impulse (the tip's alone from an older bridge).
        torque = ev.get('whole_arm_impulsive_torque_Nm') or ev['measured_impulsive_torque_Nm']
        state['impacts'].append(max(abs(v) for v in torque) / bound)

    node.create_subscription(Clock, '/clock', on_clock, QoSProfile(
        depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    node.create_subscription(Float64MultiArray, '/effort_controller/commands', on_cmd, 100)
    node.create_subscription(String, '/impact_qp_controller/status', on_status, 100)
    node.create_subscription(Float64MultiArray, '/impact_qp_controller/step_status',
                             on_step_status, 100)
    node.create_subscription(String, '/sim_bridge/impacts', on_impact, QoSProfile(
        depth=100, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL))
    set_bridge = node.create_client(SetParameters, '/sim_bridge/set_parameters')
    reset_bridge = node.create_client(Trigger, '/sim_bridge/reset')
    reset_ctl = node.create_client(Trigger, '/impact_qp_controller/reset')

    def call(client, request, what):
        if not client.wait_for_service(10.0):
            raise ExperimentError(f'{what}: service not available')
        fut = client.call_async(request)
        rclpy.spin_until_future_complete(node, fut, timeout_sec=10.0)
        if fut.result() is None:
            raise ExperimentError(f'{what}: no answer within 10 s')
        return fut.result()

    memory: List[Dict[str, float]] = []
    t_wall0 = time.monotonic()
    episodes = 0
    try:
        py = sys.executable
        args = ['--ros-args', '--params-file', str(params_yaml)]
        procs.start('sim_bridge', [py, '-m', 'sim_bridge.node'] + args)
        procs.start('controller', [py, '-m', 'impact_qp.nodes.controller'] + args)
        end_t = 60.0 * sim_minutes
        next_episode = episode_s
        next_sample = 0.0
        while state['t'] < end_t:
            rclpy.spin_once(node, timeout_sec=0.05)
            for name, proc in procs.procs.items():
                if proc.poll() is not None:
                    raise ExperimentError(f'{name} crashed (exit {proc.returncode}) at sim '
                                          f't = {state["t"]:.1f} s:\n' + procs.tail(name))
            if state['t'] >= next_sample:
                memory.append({'t_s': state['t'],
                               'sim_bridge_kib': rss_kib(procs.procs['sim_bridge'].pid),
                               'controller_kib': rss_kib(procs.procs['controller'].pid)})
                next_sample += min(60.0, end_t / 10)
                print(f'[soak] sim t = {state["t"]:7.1f} s / {end_t:.0f} s, episodes '
                      f'{episodes}, impacts {len(state["impacts"])}, wall '
                      f'{time.monotonic() - t_wall0:.0f} s', flush=True)
            if state['t'] >= next_episode:
                episodes += 1
                req = SetParameters.Request(parameters=[
                    Parameter('seed', value=seed0 + episodes).to_parameter_msg()])
                res = call(set_bridge, req, 'set sim_bridge seed')
                if not res.results[0].successful:
                    raise ExperimentError(f'seed rejected: {res.results[0].reason}')
                if not call(reset_bridge, Trigger.Request(), 'reset sim_bridge').success:
                    raise ExperimentError('sim_bridge reset failed')
                call(reset_ctl, Trigger.Request(), 'reset controller')
                next_episode += episode_s
        memory.append({'t_s': state['t'],
                       'sim_bridge_kib': rss_kib(procs.procs['sim_bridge'].pid),
                       'controller_kib': rss_kib(procs.procs['controller'].pid)})
        codes = {name: procs.stop(name) for name in ('controller', 'sim_bridge')}
    finally:
        procs.kill_all()
        node.destroy_node()
        rclpy.shutdown()
    wall = time.monotonic() - t_wall0
    ctl_report = json.loads((out_dir / 'controller_report.json').read_text())
    # Growth from the end of the first simulated minute (imports and caches settled) to the end.
    first = next((m for m in memory if m['t_s'] >= min(60.0, state['t'] / 2)), memory[0])
    last = memory[-1]
    growth = {k: (last[k] - first[k]) / first[k] for k in ('sim_bridge_kib', 'controller_kib')}
    result = {
        'sim_time_s': state['t'], 'wall_time_s': wall, 'episodes': episodes,
        'impacts': len(state['impacts']),
        'max_impulsive_torque_ratio': max(state['impacts'], default=0.0),
        'impacts_over_1_05': sum(r > 1.05 for r in state['impacts']),
        'commands': state['commands'], 'nan_commands': state['nan_commands'],
        'nan_status': state['nan_status'], 'exit_codes': codes,
        'crashes': sum(1 for c in codes.values() if c not in (0, -2)),
        'qp_failures': ctl_report['counters'].get('qp_failures'),
        'controller_step_ms': ctl_report.get('controller_step_ms'),
        'memory_kib': memory, 'memory_growth_first_to_last_minute': growth,
    }
    (out_dir / 'soak.json').write_text(json.dumps(result, indent=1))
    return result


def passed(result: Dict[str, Any]) -> bool:
    """The soak's acceptance: no crash, no NaN, memory growth < 10 %, every impact in bounds."""
    return (result['crashes'] == 0 and result['nan_commands'] == 0 and
            result['nan_status'] == 0 and result['impacts_over_1_05'] == 0 and
            result['impacts'] > 0 and
            all(g < 0.10 for g in result['memory_growth_first_to_last_minute'].values()))
