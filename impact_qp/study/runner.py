# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp study``: a Monte-Carlo study of a scenario under simulator-side model error.

Sample ``i`` draws every parameter of the distributions file (:mod:`.distributions`); each
(mode, sample) is one closed-loop run, a Dask task (:mod:`.engine`) on the direct or the ROS
path (:mod:`.samples`). Each finished run is appended at once to ``samples.jsonl`` in the
output directory: a study started again with the same inputs runs only what is missing. At the
end: ``study.csv`` (one row per run: drawn parameters and summary figures), ``study.json``
(inputs and statistics, :mod:`.stats`) and the plots (:mod:`.plots`).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from impact_qp.core.errors import ConfigurationError
from impact_qp.study import distributions as dist_mod
from impact_qp.study.engine import run_tasks
from impact_qp.study.samples import SUMMARY_FIELDS, run_sample
from impact_qp.study.stats import mode_statistics

PATHS = ('direct', 'ros')
RESULTS = 'samples.jsonl'
CONFIG = 'study_config.json'
ROW_TAIL = ('safety_ratio',) + SUMMARY_FIELDS + ('first_impact_average_force_N', 'path',
                                                 'wall_time_s', 'task_wall_time_s', 'host',
                                                 'worker')


def nominal_bound(scenario: str, mode: str, params_file: Optional[str] = None) -> List[float]:
    """The scenario's impulsive-torque bounds per joint (before controller overrides) [Nm]."""
    from impact_qp.core.robot_model import RobotModel
    from impact_qp.experiment import build_parameters
    from impact_qp.names import CONTROLLER
    from impact_qp.summary import controller_config
    cfg = controller_config(build_parameters(scenario, mode, params_file=params_file)
                            [CONTROLLER])
    n = RobotModel.from_name(cfg.robot, cfg.contact_frame or None,
                             cfg.contact_offset or None).n
    values = [float(v) for v in cfg.impulsive_torque_max]
    return values * n if len(values) == 1 else values


def _git_commit() -> Optional[str]:
    try:
        out = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], capture_output=True,
                             text=True, timeout=10, cwd=str(Path(__file__).resolve().parent))
        return out.stdout.strip() or None if out.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        return None


def _inputs(scenario: str, modes: Sequence[str], dists, seed: int, path: str,
            duration: float, controller: Dict[str, Any],
            known: Sequence[str] = (), engine: Optional[str] = None) -> Dict[str, Any]:
    """What defines the runs of a study (a resumed study must have the same)."""
    out = {'scenario': scenario, 'modes': list(modes), 'seed': int(seed), 'path': path,
           'duration_s': float(duration), 'controller_overrides': dict(controller),
           'distributions': {name: d.as_dict() for name, d in dists.items()}}
    if known:
        out['controller_knows'] = sorted(known)
    if engine is not None:
        out['engine'] = engine
    return out


def _check_known(known: Sequence[str], dists) -> None:
    """Each name of ``--controller-knows`` is drawn and is a controller parameter too."""
    from impact_qp.core.config import CONTROLLER_PARAMS
    controller_names = {spec.name for spec in CONTROLLER_PARAMS}
    for name in known:
        if name not in dists:
            raise ConfigurationError(f'--controller-knows {name}: the distributions file does '
                                     f'not draw {name}')
        if name not in controller_names:
            raise ConfigurationError(f'--controller-knows {name}: the controller has no '
                                     f'parameter {name}')


def _load_done(out: Path, inputs: Dict[str, Any]) -> Dict[tuple, Dict[str, Any]]:
    """The finished runs of a study in ``out`` with the same inputs ({(mode, sample): row})."""
    cfg_path = out / CONFIG
    if cfg_path.is_file():
        stored = json.loads(cfg_path.read_text())
        if stored.get('inputs') != inputs:
            diff = sorted(k for k in set(stored.get('inputs', {})) | set(inputs)
                          if stored.get('inputs', {}).get(k) != inputs.get(k))
            raise ConfigurationError(f'{out} holds a study with other inputs (differing: '
                                     f'{", ".join(diff)}); give another --out or remove it')
    done: Dict[tuple, Dict[str, Any]] = {}
    results = out / RESULTS
    if results.is_file():
        for line in results.read_text().splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue    # a line cut by an interruption
            if row.get('status') == 'ok':
                done[(row['mode'], int(row['sample']))] = row
    return done


def run_study(scenario: str, modes: Sequence[str], samples: int, uncertainty: str, out: str,
              *, seed: int = 0, path: str = 'direct', duration: float = 3.0,
              controller: Optional[Dict[str, Any]] = None, scheduler: Optional[str] = None,
              workers: Optional[int] = None, interval: str = 'clopper-pearson',
              timeout_s: Optional[float] = None, plots: bool = True,
              known: Sequence[str] = (), certify: Optional[float] = None,
              engine: Optional[str] = None) -> Dict[str, Any]:
    """Run (or resume) the study; write its outputs into ``out``; return study.json's dict.

    ``engine``: the bridge's physics engine in every sample (None: the bridge default).

    ``known``: parameters of both nodes whose drawn value the controller is given too in
    each sample (``--controller-knows``), e.g. a control delay measured on the robot.
    ``certify``: a target P(success); at least the samples a certificate needs
    (:func:`~impact_qp.study.stats.samples_to_certify`) are run, and study.json gets each
    mode's :func:`~impact_qp.study.stats.certificate` (``result['certificates']``).
    """
    from impact_qp.study.stats import certificate, samples_to_certify
    from impact_qp.experiment import MODES, SCENARIOS, build_parameters
    if scenario not in SCENARIOS:
        raise ConfigurationError(f'unknown scenario {scenario!r}; choose one of '
                                 f'{", ".join(SCENARIOS)}')
    for mode in modes:
        if mode not in MODES:
            raise ConfigurationError(f'unknown mode {mode!r}; choose one of {", ".join(MODES)}')
    if path not in PATHS:
        raise ConfigurationError(f'unknown path {path!r}; choose one of {", ".join(PATHS)}')
    if certify is not None:
        if not 0.0 < certify < 1.0:
            raise ConfigurationError(f'--certify takes a probability in (0, 1), got {certify}')
        samples = max(samples or 0, samples_to_certify(certify))
    if samples < 1:
        raise ConfigurationError(f'--samples must be >= 1, got {samples}')
    controller = dict(controller or {})
    dists = dist_mod.load(uncertainty)
    _check_known(known, dists)
    # Names and values the experiment would refuse are refused here, before any run.
    with_engine = {} if engine is None else {'engine': engine}
    first = dict(dist_mod.draw(dists, seed, 0), **with_engine)
    params = build_parameters(scenario, modes[0], controller=controller, bridge=first,
                              duration=duration)
    from impact_qp.study.samples import bridge_values
    bridge_values(params['sim_bridge'])
    bound = nominal_bound(scenario, modes[0])
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    inputs = _inputs(scenario, modes, dists, seed, path, duration, controller, known, engine)
    done = _load_done(out_dir, inputs)
    (out_dir / CONFIG).write_text(json.dumps({'inputs': inputs}, indent=1))
    tasks = []
    for mode in modes:
        for i in range(samples):
            if (mode, i) in done:
                continue
            drawn = dict(dist_mod.draw(dists, seed, i), **with_engine)
            told = dict(controller, **{name: drawn[name] for name in known})
            tasks.append({'scenario': scenario, 'mode': mode, 'sample': i, 'path': path,
                          'duration': float(duration), 'controller': told,
                          'bridge': drawn, 'nominal_bound': bound,
                          'out': str(out_dir.resolve()), 'timeout_s': timeout_s})
    total = samples * len(modes)
    if done:
        print(f'study: resuming in {out_dir}: {len(done)} of the runs asked for are done, '
              f'{len(tasks)} to go')
    worst: Dict[str, float] = {}
    results = out_dir / RESULTS
    if results.is_file() and results.stat().st_size:
        with open(results, 'rb') as fh:
            fh.seek(-1, os.SEEK_END)
            cut = fh.read(1) != b'\n'
        if cut:     # the last record was cut by an interruption: it starts a line of its own
            with open(results, 'a') as fh:
                fh.write('\n')
    with open(results, 'a') as store:
        def on_result(row: Dict[str, Any]) -> str:
            row = dict(row, **_parameters_of(dists, seed, row['sample']))
            store.write(json.dumps(row, default=float) + '\n')
            store.flush()
            os.fsync(store.fileno())
            if row['status'] == 'ok':
                done[(row['mode'], row['sample'])] = row
                worst[row['mode']] = max(worst.get(row['mode'], 0.0), row['safety_ratio'])
            return 'worst ratio ' + ', '.join(f'{m} {v:.3f}' for m, v in sorted(worst.items()))

        def on_error(task: Dict[str, Any], exc: BaseException) -> Dict[str, Any]:
            return {'mode': task['mode'], 'sample': task['sample'],
                    'status': f'error: {type(exc).__name__}: {exc}'}

        run_tasks(run_sample, tasks, on_result, scheduler=scheduler, workers=workers,
                  label=f'study {scenario}', done=sum(1 for k in done if k[1] < samples),
                  total=total, on_error=on_error)
    rows = _final_rows(out_dir, modes, samples)
    result = write_outputs(out_dir, rows, inputs, dists, interval, plots, bound)
    if certify is not None:
        result['certificates'] = {mode: certificate(s, certify)
                                  for mode, s in result['statistics'].items()}
        (out_dir / 'study.json').write_text(json.dumps(result, indent=1, default=float))
        for mode, cert in result['certificates'].items():
            print(format_certificate(inputs['scenario'], mode, cert))
    return result


def write_engine_table(out: str, per_engine: Dict[str, Dict[str, Any]]) -> Dict[str, Any]:
    """``OUT/engines.json``: per engine and mode, P(success) and the worst whole-arm ratio of
    studies over the same draws (``per_engine``: {engine: study.json's statistics}); printed
    as one line each."""
    table: Dict[str, Any] = {}
    for engine, stats in per_engine.items():
        table[engine] = {}
        for mode, s in stats.items():
            table[engine][mode] = {
                'samples': s['samples'], 'samples_ok': s['samples_ok'],
                'p_success': s['p_success'], 'p_qp_failure': s['p_qp_failure'],
                'worst_safety_ratio': s.get('worst', {}).get('safety_ratio')}
            print(f'engine {engine} {mode}: P(success) = {_fmt(s["p_success"])}, worst ratio '
                  f'{table[engine][mode]["worst_safety_ratio"]}')
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / 'engines.json').write_text(json.dumps(table, indent=1, default=float))
    return table


def format_certificate(scenario: str, mode: str, cert: Dict[str, Any]) -> str:
    """The lines ``--certify`` prints for one mode."""
    verdict = 'CERTIFIED' if cert['certified'] else 'NOT CERTIFIED'
    lines = [f'certificate {scenario} {mode}: {verdict}: P(success) >= {cert["target"]} with '
             f'{cert["confidence"]:.0%} confidence? {cert["successes"]}/{cert["samples"]} '
             f'samples succeeded, Clopper-Pearson lower bound {cert["lower_bound"]:.4f} '
             f'({cert["samples_needed_without_failure"]} samples without failure are the '
             f'fewest that can certify it)']
    for row in cert['failed_samples'][:5]:
        params = ', '.join(f'{k}={_short(v)}' for k, v in row['parameters'].items())
        lines.append(f'  sample {row["sample"]}: {row["outcome"]} '
                     f'({", ".join(row.get("failures") or [])}), ratio '
                     f'{row["safety_ratio"]:.4f}; {params}')
    return '\n'.join(lines)


def _short(value) -> str:
    return f'{value:.4g}' if isinstance(value, float) else str(value)


def _parameters_of(dists, seed: int, sample: int) -> Dict[str, Any]:
    drawn = dist_mod.draw(dists, seed, sample)
    return {name: drawn[name] for name in list(dists) + ['seed', 'noise_seed']}


def _final_rows(out: Path, modes: Sequence[str], samples: int) -> List[Dict[str, Any]]:
    """One row per (mode, sample) asked for: the last record of each (an ok one if any)."""
    best: Dict[tuple, Dict[str, Any]] = {}
    for line in (out / RESULTS).read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        key = (row['mode'], int(row['sample']))
        if key[0] in modes and key[1] < samples and (
                key not in best or best[key].get('status') != 'ok'):
            best[key] = row
    return [best[k] for k in sorted(best, key=lambda k: (list(modes).index(k[0]), k[1]))]


def write_outputs(out: Path, rows: List[Dict[str, Any]], inputs: Dict[str, Any], dists,
                  interval: str, plots: bool, bound: Sequence[float]) -> Dict[str, Any]:
    """study.csv, study.json and the plots of the rows."""
    params = list(dists)
    columns = ['mode', 'sample', 'status'] + params + ['seed', 'noise_seed'] + list(ROW_TAIL)
    with open(out / 'study.csv', 'w', newline='') as fh:
        writer = csv.DictWriter(fh, fieldnames=columns, extrasaction='ignore')
        writer.writeheader()
        for row in rows:
            writer.writerow({k: row.get(k) for k in columns})
    stats = {mode: mode_statistics([r for r in rows if r['mode'] == mode], params,
                                   inputs['scenario'], interval)
             for mode in inputs['modes']}
    rates = {}
    for mode in inputs['modes']:
        times = [r['task_wall_time_s'] for r in rows if r['mode'] == mode
                 and r.get('task_wall_time_s')]
        rates[mode] = {'mean_task_wall_time_s': sum(times) / len(times) if times else None}
    result = {
        'inputs': inputs, 'commit': _git_commit(),
        'path_note': ('direct: controller core and pybullet world in one process, no ROS/DDS '
                      '(impact_qp/direct.py), the same summary as the ROS path'
                      if inputs['path'] == 'direct' else
                      'ros: one impact_qp experiment (three processes over DDS) per run'),
        'safety_figure': 'whole-arm impulsive-torque ratio max_i |sum_l J_l^T Pi_l / dt|_i / '
                         'bound_i against the scenario bound (max_impulsive_torque_ratio)',
        'nominal_bound_Nm': list(bound), 'statistics': stats, 'timing': rates,
        'files': {'csv': 'study.csv', 'runs': RESULTS},
    }
    if plots:
        from impact_qp.study.plots import plot_study
        result['plots'] = plot_study(out, rows, params, inputs)
    (out / 'study.json').write_text(json.dumps(result, indent=1, default=float))
    for mode, s in stats.items():
        p1, p105 = s['p_ratio_le_1'], s['p_ratio_le_1.05']
        worst = s.get('worst', {})
        print(f'{inputs["scenario"]} {mode}: {s["samples_ok"]}/{s["samples"]} runs ok; '
              f'P(ratio <= 1.0) = {_fmt(p1)}, P(ratio <= 1.05) = {_fmt(p105)}, worst ratio '
              f'{worst.get("safety_ratio", float("nan")):.4f} (sample {worst.get("sample")}), '
              f'P(QP failure) = {_fmt(s["p_qp_failure"])}, P(success) = '
              f'{_fmt(s["p_success"])}'
              + (f', P(|f - f*| <= 5 %) = {_fmt(s["p_force_within_5pct"])}'
                 if 'p_force_within_5pct' in s else ''))
    print(f'study: {out / "study.json"}, {out / "study.csv"}')
    return result


def _fmt(prop: Dict[str, Any]) -> str:
    if prop['p'] is None:
        return 'n/a'
    lo, hi = prop['ci95']
    return f'{prop["p"]:.3f} [{lo:.3f}, {hi:.3f}]'
