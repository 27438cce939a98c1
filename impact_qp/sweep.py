# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp sweep``: one scenario over N wall positions (seeds), several runs at once.

Each run is a full ``impact_qp experiment`` in its own process and ROS domain (leased for the
run, :func:`impact_qp.study.engine.ros_domain`), one Dask task
(:func:`impact_qp.study.engine.run_tasks`: a LocalCluster sized to the cores, or an existing
cluster with ``scheduler``). The table (CSV
and JSON) lists first-contact velocity and worst impulsive-torque ratio per seed and mode; the
figure plots both per seed, for each formulation asked for.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

COLUMNS = ('mode', 'seed', 'status', 'outcome', 'wall_distance_m', 'first_contact_velocity_mps',
           'closed_form_max_normal_velocity_mps', 'max_impulsive_torque_ratio', 'impact_count',
           'qp_failures', 'fallback_steps', 'max_torque_ratio', 'jump_prediction_error_median',
           'real_time_factor', 'wall_time_s')


def _run_task(task: Dict[str, Any]) -> Dict[str, Any]:
    """A Dask task: one (mode, seed) of a sweep, on a ROS domain leased for the run."""
    from impact_qp.study.engine import ros_domain
    with ros_domain() as domain_id:
        return _run_one(task['scenario'], task['mode'], task['seed'], Path(task['out']),
                        domain_id, task['record'], task['opts'])


def _run_one(scenario: str, mode: str, seed: int, out: Path, domain_id: int, record: bool,
             opts: Dict[str, Any]) -> Dict[str, Any]:
    argv = [sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario', scenario,
            '--mode', mode, '--out', str(out), '--seed', str(seed), '--domain-id',
            str(domain_id), '--quiet', '--duration', str(opts.get('duration', 3.0))]
    if not record:
        argv.append('--no-record')
    else:
        argv += ['--no-plots', '--no-video']
    for flag, key in (('--robot', 'robot'), ('--control-rate', 'control_rate'),
                      ('--physics-rate', 'physics_rate'), ('--params-file', 'params_file')):
        if opts.get(key):
            argv += [flag, str(opts[key])]
    # The robot's description reaches both nodes from either one (experiment's shared rule).
    controller = dict(opts.get('controller') or {}, **(opts.get('robot_description') or {}))
    for key, value in controller.items():
        argv += ['-p', f'{key}:={json.dumps(value)}']
    if opts.get('q0') is not None:
        argv += ['-b', f'q0:={json.dumps(list(opts["q0"]))}']
    for key, value in (opts.get('bridge') or {}).items():
        argv += ['-b', f'{key}:={json.dumps(value)}']
    out.mkdir(parents=True, exist_ok=True)
    with open(out / 'experiment.log', 'w') as log:
        code = subprocess.call(argv, stdout=log, stderr=subprocess.STDOUT)
    # A non-zero outcome code: the run ended and judged its task not done safely (summary.py).
    from impact_qp.summary import OUTCOME_EXIT_CODES
    done = code in OUTCOME_EXIT_CODES.values()
    row: Dict[str, Any] = {'mode': mode, 'seed': seed, 'status': 'ok' if done else
                           f'failed (exit {code}, see {out / "experiment.log"})'}
    summary_path = out / 'summary.json'
    if done and summary_path.is_file():
        summary = json.loads(summary_path.read_text())
        for key in COLUMNS[3:]:
            row[key] = summary.get(key)
    return row


def run_sweep(scenario: str, modes: Sequence[str], seeds: int, out: str, *,
              jobs: Optional[int] = None, first_seed: int = 0, record: bool = False,
              scheduler: Optional[str] = None, **opts) -> List[Dict[str, Any]]:
    """Run every (mode, seed) as Dask tasks (``jobs`` LocalCluster workers, default one per
    core, or the cluster of ``scheduler``); write sweep.csv, sweep.json and sweep.png."""
    from impact_qp.study.engine import run_tasks
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    tasks = [{'scenario': scenario, 'mode': m, 'seed': first_seed + i,
              'out': str((out_dir / f'{m}_seed{first_seed + i}').resolve()), 'record': record,
              'opts': opts} for m in modes for i in range(seeds)]
    tally = {'impacts': 0, 'worst': {}}

    def on_result(row: Dict[str, Any]) -> str:
        tally['impacts'] += int(row.get('impact_count') or 0)
        worst = tally['worst']
        worst[row['mode']] = max(worst.get(row['mode'], 0.0),
                                 float(row.get('max_impulsive_torque_ratio') or 0.0))
        return (f'impacts {tally["impacts"]}, worst ratio ' +
                ', '.join(f'{m} {v:.3f}' for m, v in sorted(worst.items())))

    def on_error(task: Dict[str, Any], exc: BaseException) -> Dict[str, Any]:
        return {'mode': task['mode'], 'seed': task['seed'],
                'status': f'failed ({type(exc).__name__}: {exc})'}

    rows = run_tasks(_run_task, tasks, on_result, scheduler=scheduler, workers=jobs,
                     label=f'sweep {scenario}', unit='run', on_error=on_error)
    rows.sort(key=lambda r: (r['mode'], r['seed']))
    with open(out_dir / 'sweep.csv', 'w', newline='') as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k) for k in COLUMNS})
    aggregate = _aggregate(rows)
    (out_dir / 'sweep.json').write_text(json.dumps({'scenario': scenario, 'runs': rows,
                                                    'aggregate': aggregate}, indent=1))
    _figure(rows, out_dir / 'sweep.png', scenario)
    for mode, agg in aggregate.items():
        print(f'{scenario} {mode}: {agg["runs_ok"]}/{agg["runs"]} runs ok, first contact '
              f'{agg["first_contact_velocity_min"]}-{agg["first_contact_velocity_max"]} m/s, '
              f'worst impulsive-torque ratio {agg["worst_impulsive_torque_ratio"]} '
              f'(seed {agg["worst_seed"]}), QP failures {agg["qp_failures_total"]}, outcomes '
              + ', '.join(f'{k} {v}' for k, v in agg['outcomes'].items()))
    return rows


def outcome_counts(rows) -> Dict[str, int]:
    """{outcome: runs} (ok, qp_failure, no_impact, other_link_first, bound_exceeded, ...;
    'failed' for a run that ended without a summary), in that order, zeros left out."""
    counts: Dict[str, int] = {}
    for row in rows:
        key = row.get('outcome') if row.get('status') == 'ok' else 'failed'
        counts[key or 'failed'] = counts.get(key or 'failed', 0) + 1
    order = ('ok', 'qp_failure', 'no_impact', 'other_link_first', 'bound_exceeded',
             'contact_lost', 'force_off_target', 'force_unmeasured', 'failed')
    return {k: counts[k] for k in sorted(counts, key=lambda k: (order.index(k)
                                                                if k in order else 9, k))}


def _aggregate(rows: List[Dict[str, Any]]) -> Dict[str, Dict[str, Any]]:
    out = {}
    for mode in sorted({r['mode'] for r in rows}):
        ok = [r for r in rows if r['mode'] == mode and r['status'] == 'ok']
        v = [r['first_contact_velocity_mps'] for r in ok
             if r.get('first_contact_velocity_mps') is not None]
        ratio = [(r['max_impulsive_torque_ratio'], r['seed']) for r in ok
                 if r.get('max_impulsive_torque_ratio') is not None]
        worst = max(ratio) if ratio else (None, None)
        out[mode] = {
            'runs': sum(1 for r in rows if r['mode'] == mode), 'runs_ok': len(ok),
            'first_contact_velocity_min': min(v) if v else None,
            'first_contact_velocity_max': max(v) if v else None,
            'worst_impulsive_torque_ratio': worst[0], 'worst_seed': worst[1],
            'qp_failures_total': sum(int(r.get('qp_failures') or 0) for r in ok),
            'outcomes': outcome_counts(r for r in rows if r['mode'] == mode),
        }
    return out


def _figure(rows: List[Dict[str, Any]], path: Path, scenario: str) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for mode, marker in (('generic', 'x'), ('impact-aware', 'o')):
        sel = [r for r in rows if r['mode'] == mode and r['status'] == 'ok']
        if not sel:
            continue
        seeds = [r['seed'] for r in sel]
        ax1.plot(seeds, [r.get('first_contact_velocity_mps') or float('nan') for r in sel],
                 marker, label=mode)
        ax2.plot(seeds, [r.get('max_impulsive_torque_ratio') or float('nan') for r in sel],
                 marker, label=mode)
    ax2.axhline(1.0, color='k', linestyle=':', label='bound')
    ax1.set_ylabel('first-contact velocity [m/s]')
    ax2.set_ylabel('max |δτ| / bound [-]')
    ax2.set_xlabel('seed (wall position)')
    ax1.set_title(f'{scenario}: Monte Carlo over wall positions')
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
