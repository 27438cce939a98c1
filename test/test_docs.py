# SPDX-License-Identifier: BSD-3-Clause
"""The docs say what the code does: the parameter tables are the generated ones, every command
the README shows at the start of a line exists, and the README's commands run as typed."""

from pathlib import Path
import re
import subprocess
import sys

ROOT = Path(__file__).resolve().parents[1]


def test_parameter_tables_are_the_generated_ones():
    out = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'params-table'],
                         capture_output=True, text=True, timeout=120, cwd=str(ROOT))
    assert out.returncode == 0, out.stderr
    generated = [line for line in out.stdout.splitlines() if line.startswith('|')]
    documented = set((ROOT / 'docs' / 'parameters.md').read_text().splitlines())
    missing = [line for line in generated if line not in documented]
    assert len(generated) > 100 and not missing, \
        f'{len(missing)} rows differ; regenerate with impact_qp params-table: {missing[:3]}'


def test_readme_commands_run_as_written():
    """Every `.venv/bin/impact_qp SUB` line of the README names a subcommand whose --help
    works (the cheap check of "every command written in the README runs")."""
    text = (ROOT / 'README.md').read_text()
    subs = sorted(set(re.findall(r'\.venv/bin/impact_qp ([a-z][a-z_-]+)', text)))
    assert subs, 'the README shows no .venv/bin/impact_qp command'
    for sub in subs:
        out = subprocess.run([sys.executable, '-m', 'impact_qp.cli', sub, '--help'],
                             capture_output=True, text=True, timeout=120, cwd=str(ROOT))
        assert out.returncode == 0 and 'usage' in (out.stdout + out.stderr).lower(), \
            (sub, out.stdout[-500:], out.stderr[-500:])


def _cells(line: str) -> int:
    """Cells of a Markdown table row (an escaped bar or one inside backticks does not split)."""
    text = re.sub(r'`[^`]*`', '``', line.replace('\\|', ''))
    return text.strip().strip('|').count('|') + 1


def test_every_table_row_has_its_header_cells():
    """A `|` inside a cell (|τ| in a description, say) ends the cell and shifts the row."""
    bad = []
    for path in sorted((ROOT / 'docs').glob('*.md')) + [ROOT / 'README.md']:
        header, fenced = None, False
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if line.startswith('```'):
                fenced = not fenced
            if fenced or not line.startswith('|'):
                header = None
                continue
            if header is None:
                header = _cells(line)
            elif _cells(line) != header:
                bad.append(f'{path.name}:{number}: {_cells(line)} cells, header {header}')
    assert not bad, bad


def _readme_commands():
    """The README's ```bash lines, continuation lines joined."""
    text = (ROOT / 'README.md').read_text()
    lines = []
    for block in re.findall(r'```bash\n(.*?)```', text, re.S):
        joined = block.replace('\\\n', ' ')
        lines += [' '.join(line.split()) for line in joined.splitlines() if line.strip()]
    return lines


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def _as_typed(words):
    """A README command's argv: ``bash scripts/run.sh SUB`` and ``.venv/bin/impact_qp SUB`` as
    written when this interpreter is the checkout's .venv (CI, a user's clone), else the same
    entry point of this interpreter (a worktree run with another checkout's venv); likewise
    ``.venv/bin/dask``."""
    venv_python = ROOT / '.venv' / 'bin' / 'python'
    ours = venv_python.exists() and Path(sys.prefix).resolve() == (ROOT / '.venv').resolve()
    if words[:2] == ['bash', 'scripts/run.sh']:
        return words if ours else [sys.executable, '-m', 'impact_qp.cli'] + words[2:]
    if words[0] == '.venv/bin/impact_qp':
        return [str(ROOT / words[0])] + words[1:] if ours else \
            [sys.executable, '-m', 'impact_qp.cli'] + words[1:]
    if words[0] == '.venv/bin/dask':
        return [str(Path(sys.executable).parent / 'dask')] + words[1:]
    return words


def _shorter(words, out_dir):
    """Shorter runs, outputs in ``out_dir``: a study with 2 samples of 1 s simulated and no
    plots; an experiment as written (its 3 s are what reaching the wall and pressing take: the
    outcome judges the task) without the video."""
    words = list(words)
    if '--samples' in words:
        words[words.index('--samples') + 1] = '2'
    if '--out' in words:
        i = words.index('--out')
        words[i + 1] = str(out_dir / words[i + 1].replace('/', '_'))
    if 'experiment' in words:
        return words + ['--no-video']
    return words + ['--duration', '1.0', '--no-plots']


def _background_parts(line):
    """(command, in the background?) of each part of a shell line split at ``&``."""
    parts = [p.strip() for p in re.split(r'&(?!&)', line)]
    trailing = line.rstrip().endswith('&')
    parts = [p for p in parts if p]
    return [(p, trailing or i < len(parts) - 1) for i, p in enumerate(parts)]


def _wait_until(predicate, timeout_s, what):
    import time
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return
        time.sleep(0.2)
    raise AssertionError(f'{what} not within {timeout_s} s')


def _workers(port):
    """Worker threads the scheduler on ``port`` has (0 if it does not answer)."""
    from dask.distributed import Client
    try:
        with Client(f'tcp://127.0.0.1:{port}', timeout=5) as client:
            return sum(w['nthreads'] for w in client.scheduler_info()['workers'].values())
    except (OSError, TimeoutError):
        return 0


def _sample_figures(out):
    """(mode, sample) -> the run's whole-arm ratio and first-contact velocity."""
    import json
    rows = [json.loads(line) for line in (out / 'samples.jsonl').read_text().splitlines()]
    return {(r['mode'], r['sample']): (r.get('max_impulsive_torque_ratio'),
                                       r.get('first_contact_velocity_mps')) for r in rows}


def test_readme_commands_run(tmp_path):
    """The README's commands as a new user types them (studies shorter: 2 samples, 1 s
    simulated, no plots; outputs in a temporary folder, the Dask port a free one): the
    experiment (as written, without its video), the study
    on a LocalCluster, a Dask scheduler and worker on localhost, and the study on that
    scheduler. Each exits 0 with its figures; the two studies (same seed, same draws) agree
    sample by sample; the scheduler and worker are stopped, even on failure.

    Not run: `scripts/run.sh test` (this suite), the ros2/colcon lines (the ROS 2 command line
    is not on PyPI; test_packaging builds with colcon and runs the launch file's nodes), and
    the custom-arm line, which names a placeholder URDF (test_foreign_robot runs one)."""
    import json
    import signal
    from ros_helpers import domain_env, stop
    port = _free_port()
    env = domain_env()
    ran, skipped, background, studies = [], [], [], []
    try:
        for number, line in enumerate(_readme_commands()):
            if line.startswith(('ros2 ', 'colcon ')) or line == 'bash scripts/run.sh test' \
                    or '/path/to/' in line:
                skipped.append(line)
                continue
            line = line.replace('HOST', '127.0.0.1').replace('8786', str(port))
            for part, in_background in _background_parts(line):
                words = part.split()
                if in_background:
                    log = open(tmp_path / f'background{len(background)}.log', 'w')
                    background.append(subprocess.Popen(
                        _as_typed(words), cwd=str(ROOT), env=env, stdout=log,
                        stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                        start_new_session=True))
                    log.close()
                    ran.append(part)
                    continue
                out_dir = tmp_path / f'command{number}'
                out_dir.mkdir()
                argv = _shorter(_as_typed(words), out_dir)
                if '--scheduler' in argv:    # the worker's 2 processes have joined
                    _wait_until(lambda: _workers(port) >= 2, 120, 'the Dask workers')
                proc = subprocess.run(argv, cwd=str(ROOT), env=env, capture_output=True,
                                      text=True, timeout=900)
                assert proc.returncode == 0, (part, proc.stdout[-1500:], proc.stderr[-1500:])
                ran.append(part)
                out, = list(out_dir.iterdir())
                if words[1] == 'experiment':
                    summary = json.loads((out / 'summary.json').read_text())
                    assert summary['outcome'] == 'ok', summary['failures']
                    assert summary['qp_failures'] == 0, summary
                    assert summary['controller_steps'] >= 590, summary   # 3 s at 200 Hz
                    assert summary['max_torque_ratio'] <= 1.0, summary
                elif words[1] == 'study':
                    figures = _sample_figures(out)
                    assert sorted(figures) == [(m, i) for m in ('generic', 'impact-aware')
                                               for i in range(2)], figures
                    studies.append(figures)
    finally:
        for proc in reversed(background):
            stop(proc, signal.SIGTERM)
    print('ran:', ran, '; not run:', skipped)
    assert len(studies) == 2 and len(background) == 2, (ran, skipped)
    # The cluster computed the same runs: the same figures to 1e-6 (they differed by 7e-10
    # relative, the last digits of a solve in another process).
    assert sorted(studies[0]) == sorted(studies[1])
    for key, figures in studies[0].items():
        for a, b in zip(figures, studies[1][key]):
            assert (a is None and b is None) or abs(a - b) <= 1e-6 * max(abs(a), 1.0), \
                (key, figures, studies[1][key])
    assert all(p.returncode is not None for p in background)     # stopped
