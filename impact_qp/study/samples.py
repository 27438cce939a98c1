# SPDX-License-Identifier: BSD-3-Clause
"""One sample of a study: a closed-loop run with drawn bridge parameters, and its row.

Two paths, the same parameters and the same summary (:func:`impact_qp.summary.summarize`):

- ``direct``: the controller core and the pybullet world in one process
  (:func:`impact_qp.direct.run_direct`), no ROS and no DDS. The controller starts bumpless
  from the torque the bridge holds the arm with, as the controller node does, so both paths
  step through the same states.
- ``ros``: ``impact_qp experiment`` in a process of its own (bridge, controller, recorder over
  DDS), on a ROS domain leased for the run (:func:`impact_qp.study.engine.ros_domain`).

Each function here runs inside a Dask worker: it needs only the package installed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np

from impact_qp.names import BRIDGE, CONTROLLER

# The figures of a summary a study keeps per sample (besides its drawn parameters).
SUMMARY_FIELDS = ('outcome', 'failures', 'wall_distance_m', 'first_contact_velocity_mps',
                  'closed_form_max_normal_velocity_mps',
                  'closed_form_max_normal_velocity_controller_mps', 'max_impulsive_torque_ratio',
                  'max_impulsive_torque_ratio_tip', 'impact_count', 'other_link_impacts',
                  'qp_failures', 'fallback_steps', 'max_torque_ratio',
                  'impacts_detected_by_controller', 'post_impact_force_mean_N',
                  'post_impact_force_error_ratio', 'contact_maintained', 'delay_identified')


def bridge_values(bridge: Dict[str, Any]) -> Dict[str, Any]:
    """Every bridge parameter's value: the defaults, then ``bridge``; validated like the node
    validates them (ConfigurationError naming the parameter)."""
    from impact_qp.core.params import defaults, validate_all
    from sim_bridge.params import BRIDGE_PARAMS, BRIDGE_PARAMS_BY_NAME, check_consistency
    known = {k: v for k, v in bridge.items() if k in BRIDGE_PARAMS_BY_NAME}
    values = defaults(BRIDGE_PARAMS)
    values.update(validate_all(BRIDGE_PARAMS_BY_NAME, known, 'bridge parameter'))
    check_consistency(values)
    return values


def hold_torque(world) -> np.ndarray:
    """What the bridge's drive holds the arm with before the first command, and reports as
    the effort of the first state: its default safe torque (gravity and damping, T = 0.2 s)
    at the measured state."""
    from sim_bridge.params import BRIDGE_PARAMS_BY_NAME
    q, dq = world.state()
    damping = BRIDGE_PARAMS_BY_NAME['safe_damping_time_s'].default
    return world.safe_torque(q, dq, damping)


def direct_summary(scenario: str, mode: str, params: Dict[str, Dict[str, Any]],
                   duration: float) -> Dict[str, Any]:
    """Run one sample on the direct path; the summary dict of :func:`summarize`, built from
    the same reports and impact records the ROS path writes."""
    from impact_qp.direct import run_direct
    from impact_qp.summary import controller_config, force_metrics, judge, summarize
    from sim_bridge.params import world_config
    cfg = controller_config(params[CONTROLLER])
    values = bridge_values(params[BRIDGE])
    t0 = time.monotonic()
    run = run_direct(cfg, duration, world_config=world_config(values), bumpless_from=hold_torque)
    wall = time.monotonic() - t0
    joint_names = list(run.controller.model.joint_names)
    impacts = [dict(ev, joint_names=joint_names) for ev in run.impacts]
    lim = run.controller.model.limits.tau_max
    bridge_report = {
        'impacts': impacts, 'sim_time_s': float(len(run.t)) / cfg.control_rate_hz,
        'wall_distance_m': run.wall_distance,
        'other_link_contact_steps': int(run.world_stats.get('other_contact_steps', 0)),
        'real_time_factor': duration / wall if wall > 0 else None,
        'missed_commands': 0, 'rejected_commands': 0,
    }
    ctl_report = {'counters': dict(run.controller.counters),
                  'desired_force': run.controller.config.desired_force,
                  'impacts_detected': run.controller.impacts_detected,
                  'max_torque_ratio': float(np.max(np.abs(run.tau) / lim)) if len(run.tau)
                  else 0.0}
    with tempfile.TemporaryDirectory(prefix='impact_qp_study_') as tmp:
        for name, report in (('bridge_report.json', bridge_report),
                             ('controller_report.json', ctl_report)):
            (Path(tmp) / name).write_text(json.dumps(report, default=float))
        summary = summarize(Path(tmp), params, scenario, mode, wall, None)
    if scenario == 'stabilization':
        # The measurement a state carries is the wrench of the step before it: stamped, as on
        # the ROS path, with the time of that state.
        force_metrics(summary, np.asarray(run.t), np.asarray(run.normal_force), cfg)
        judge(summary, scenario)
    summary['path'] = 'direct'
    return summary


def ros_summary(scenario: str, mode: str, bridge: Dict[str, Any],
                controller: Dict[str, Any], duration: float, out: Path,
                timeout_s: Optional[float] = None) -> Dict[str, Any]:
    """Run one sample as ``impact_qp experiment`` (its own processes and ROS domain); its
    summary. The bag is recorded only where the summary needs it (stabilization's force)."""
    from impact_qp.study.engine import ros_domain
    from impact_qp.summary import OUTCOME_EXIT_CODES
    out.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario', scenario,
            '--mode', mode, '--out', str(out), '--duration', repr(float(duration)), '--quiet']
    argv += ['--no-plots'] if scenario == 'stabilization' else ['--no-record']
    if timeout_s:
        argv += ['--timeout', repr(float(timeout_s))]
    for key, value in controller.items():
        argv += ['-p', f'{key}:={json.dumps(value)}']
    for key, value in bridge.items():
        argv += ['-b', f'{key}:={json.dumps(value)}']
    t0 = time.monotonic()
    with ros_domain() as domain, open(out / 'experiment.log', 'w') as log:
        code = subprocess.call(argv + ['--domain-id', str(domain)], stdout=log,
                               stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    path = out / 'summary.json'
    if code not in OUTCOME_EXIT_CODES.values() or not path.is_file():
        tail = (out / 'experiment.log').read_text(errors='replace').splitlines()[-3:]
        raise RuntimeError(f'impact_qp experiment exited with code {code}: ' + ' | '.join(tail))
    summary = json.loads(path.read_text())
    summary['path'] = 'ros'
    summary['wall_time_s'] = time.monotonic() - t0
    return summary


def safety_ratio(summary: Dict[str, Any], nominal_bound: Sequence[float]) -> float:
    """The whole-arm impulsive-torque ratio against the nominal bound (the scenario's, before
    any controller override such as a bound margin): max over impacts and joints of
    |Σ_l J_lᵀ Π_l / δt|_i / bound_i. It is ``max_impulsive_torque_ratio`` when the controller
    keeps the scenario's bound."""
    bound = np.asarray(nominal_bound, dtype=float)
    worst = 0.0
    for rec in summary.get('impacts') or ():
        whole = np.abs(np.asarray(rec['whole_arm_impulsive_torque_Nm'], dtype=float))
        worst = max(worst, float(np.max(whole / np.broadcast_to(bound, whole.shape))))
    return worst


def row_of(summary: Dict[str, Any], nominal_bound: Sequence[float]) -> Dict[str, Any]:
    """The figures of a summary that go into a study's row."""
    row = {key: summary.get(key) for key in SUMMARY_FIELDS}
    row['safety_ratio'] = safety_ratio(summary, nominal_bound)
    first = next((r for r in summary.get('impacts') or () if r.get('tip_impact')), None)
    row['first_impact_average_force_N'] = first['average_force_N'] if first else None
    row['wall_time_s'] = summary.get('wall_time_s')
    row['path'] = summary.get('path')
    return row


def run_sample(task: Dict[str, Any]) -> Dict[str, Any]:
    """A Dask task: one (mode, sample) of a study. Never raises: a failure is a row whose
    ``status`` says what went wrong."""
    from impact_qp.experiment import build_parameters
    key = {'mode': task['mode'], 'sample': task['sample']}
    t0 = time.monotonic()
    try:
        bridge = dict(task['bridge'])
        if task['path'] == 'direct':
            params = build_parameters(task['scenario'], task['mode'], duration=task['duration'],
                                      controller=dict(task['controller']), bridge=bridge)
            summary = direct_summary(task['scenario'], task['mode'], params, task['duration'])
        else:
            out = Path(task['out']) / 'runs' / f'{task["mode"]}_{task["sample"]:05d}'
            summary = ros_summary(task['scenario'], task['mode'], bridge,
                                  dict(task['controller']), task['duration'], out,
                                  task.get('timeout_s'))
        row = dict(key, status='ok', **row_of(summary, task['nominal_bound']))
    except Exception as exc:   # a row that says so; the study goes on
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f' at {os.path.basename(last[0].filename)}:{last[0].lineno}' if last else ''
        row = dict(key, status=f'error: {type(exc).__name__}: {exc}{where}')
    row['host'] = os.uname().nodename
    row['worker'] = _worker_name()
    row['task_wall_time_s'] = time.monotonic() - t0
    return row


def _worker_name() -> Optional[str]:
    """The name of the Dask worker running this task (None outside one)."""
    try:
        from distributed import get_worker
        return str(get_worker().name)
    except (ImportError, ValueError):
        return None
