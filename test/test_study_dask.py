# SPDX-License-Identifier: BSD-3-Clause
"""impact_qp study on Dask: a LocalCluster of 2 workers (8 samples, resumed after an
interruption without redoing a finished sample), and a real ``dask scheduler`` with a
``dask worker`` as separate processes on localhost, used through ``--scheduler``.

Short runs (1.2 s of sim time) keep the tests within CI's budget; every process started here
is stopped here.
"""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from impact_qp.study import distributions as dists
from impact_qp.study.runner import RESULTS, run_study

ROOT = Path(__file__).resolve().parents[1]
DURATION = 1.2
UNCERTAINTY = """\
parameters:
  wall_distance: {dist: uniform, low: 0.02, high: 0.05}
  link_mass_error: {dist: uniform, low: -0.1, high: 0.1}
  restitution: {dist: uniform, low: 0.7, high: 0.9}
  wrench_noise_std: {dist: fixed, value: 0.1}
"""


@pytest.fixture
def uncertainty(tmp_path):
    path = tmp_path / 'uncertainty.yaml'
    path.write_text(UNCERTAINTY)
    return str(path)


def _rows(out):
    with open(Path(out) / 'study.csv') as fh:
        return list(csv.DictReader(fh))


def test_a_study_on_a_local_cluster_of_two_workers_and_its_resume(tmp_path, uncertainty):
    out = tmp_path / 'study'
    result = run_study('feasibility', ['generic', 'impact-aware'], 4, uncertainty, str(out),
                       seed=5, duration=DURATION, workers=2, plots=True)
    rows = _rows(out)
    assert len(rows) == 8 and all(r['status'] == 'ok' for r in rows), rows
    hosts = {json.loads(line)['host'] for line in (out / RESULTS).read_text().splitlines()}
    assert hosts == {os.uname().nodename}
    # the CSV holds each sample's drawn parameters, the same in both modes
    drawn = dists.load(uncertainty)
    for r in rows:
        expected = dists.draw(drawn, 5, int(r['sample']))
        assert float(r['link_mass_error']) == pytest.approx(expected['link_mass_error'])
        assert float(r['wall_distance_m']) == pytest.approx(expected['wall_distance'])
    stats = result['statistics']
    for mode in ('generic', 'impact-aware'):
        ratios = [float(r['safety_ratio']) for r in rows if r['mode'] == mode]
        s = stats[mode]
        assert s['samples_ok'] == 4
        assert s['p_ratio_le_1.05']['successes'] == sum(x <= 1.05 for x in ratios)
        assert s['worst']['safety_ratio'] == pytest.approx(max(ratios))
    # the generic QP breaks the bound, the impact-aware one keeps it (perfect model but mass
    # and restitution within 10 %): the study tells the two apart
    assert stats['generic']['p_ratio_le_1.05']['p'] == 0.0
    assert stats['impact-aware']['p_ratio_le_1.05']['p'] >= 0.75
    assert (out / 'ratio_distribution.png').stat().st_size > 10000
    assert (out / 'safety_vs_parameters.png').stat().st_size > 10000

    # An interruption: the last record was cut. Asking for 5 samples runs the cut one and
    # the 2 new ones, nothing else.
    lines = (out / RESULTS).read_text().splitlines()
    cut = json.loads(lines[-1])
    (out / RESULTS).write_text('\n'.join(lines[:-1]) + '\n' + lines[-1][:20])
    run_study('feasibility', ['generic', 'impact-aware'], 5, uncertainty, str(out), seed=5,
              duration=DURATION, workers=2, plots=False)
    new = [json.loads(x) for x in (out / RESULTS).read_text().splitlines()[len(lines):]]
    assert sorted((r['mode'], r['sample']) for r in new) == sorted(
        [(cut['mode'], cut['sample']), ('generic', 4), ('impact-aware', 4)])
    assert len(_rows(out)) == 10
    # other inputs in the same directory are refused, in one line
    from impact_qp.core.errors import ConfigurationError
    with pytest.raises(ConfigurationError, match='holds a study with other inputs .*seed'):
        run_study('feasibility', ['generic', 'impact-aware'], 5, uncertainty, str(out),
                  seed=6, duration=DURATION, workers=2)


def _start(argv, log):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    return subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL, start_new_session=True, cwd=str(ROOT))


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def test_a_study_through_a_dask_scheduler_and_worker_processes(tmp_path, uncertainty):
    sched_file = tmp_path / 'scheduler.json'
    log = open(tmp_path / 'dask.log', 'w')
    procs = []
    try:
        procs.append(_start([sys.executable, '-m', 'dask', 'scheduler', '--host', '127.0.0.1',
                             '--port', '0', '--no-dashboard', '--scheduler-file',
                             str(sched_file)], log))
        deadline = time.monotonic() + 60
        while not sched_file.is_file() and time.monotonic() < deadline:
            assert procs[0].poll() is None, (tmp_path / 'dask.log').read_text()
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())['address']
        procs.append(_start([sys.executable, '-m', 'dask', 'worker', address, '--nworkers',
                             '1', '--nthreads', '1', '--no-dashboard', '--name',
                             'impact-qp-test-worker'], log))
        out = tmp_path / 'study'
        cmd = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'study', '--scenario',
                              'feasibility', '--mode', 'impact-aware', '--samples', '2',
                              '--uncertainty', uncertainty, '--out', str(out), '--duration',
                              str(DURATION), '--scheduler', address, '--no-plots'],
                             capture_output=True, text=True, timeout=600, cwd=str(ROOT))
        assert cmd.returncode == 0, cmd.stderr[-2000:]
        assert f'Dask scheduler {address}' in cmd.stderr
        rows = _rows(out)
        assert [r['status'] for r in rows] == ['ok', 'ok']
        assert 'P(ratio <= 1.05)' in cmd.stdout
        # the runs were the worker's
        workers = {json.loads(x)['worker'] for x in (out / RESULTS).read_text().splitlines()}
        assert workers == {'impact-qp-test-worker'}
    finally:
        for proc in reversed(procs):
            _stop(proc)
        log.close()
    assert all(p.poll() is not None for p in procs)
