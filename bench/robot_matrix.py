# SPDX-License-Identifier: BSD-3-Clause
"""Every arm, every scenario, first try: `check-robot`, then `experiment` with its values.

For ur3, ur5, ur10, panda (the registry) and a foreign URDF built like another lab's (y-up root,
relative meshes, ``effort="0"``, a tool facing +x: ``test/foreign_urdf.py``), this runs
``impact_qp check-robot --scenario S`` and then scenario S through ROS with exactly the values
the check printed (``--contact-offset auto`` and any ``-p`` it asks for), and prints one row
per run. A run passes when its
outcome is ``ok`` (exit 0), the tip struck first, no other link touched the wall, the whole
arm stayed within ``BOUND_TOLERANCE`` × the bound and, for stabilization, the force over the
last 0.5 s is f* within 2 %. Exits 1 if any run fails.

    .venv/bin/python bench/robot_matrix.py --out out/robot_matrix [--robots ur5 panda]
"""

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / 'test'))

from impact_qp.summary import BOUND_TOLERANCE  # noqa: E402

SCENARIOS = ('feasibility', 'stabilization', 'max-impulse')
REGISTERED = ('ur3', 'ur5', 'ur10', 'panda')
FORCE_TOLERANCE = 0.02
DURATION_S = 4.0        # the ur10's robust approach touches a 0.25 m wall after about 2 s


def foreign_arguments(folder: Path):
    """The foreign URDF's options: what ``check-robot`` asks a user to set for it."""
    import foreign_urdf as F
    urdf = F.write_foreign_ur5(folder)
    return ['--robot', str(urdf), '--contact-frame', F.TOOL_FRAME, '--contact-offset', 'auto',
            '--tool-axis', *map(str, F.TOOL_AXIS), '--gravity', *map(str, F.Y_UP_GRAVITY),
            '--torque-limit', *map(str, F.UR5_TORQUE), '--q0', *map(str, F.UR5_Q0)]


def cli(*args, timeout=900):
    return subprocess.run([sys.executable, '-m', 'impact_qp.cli', *args], capture_output=True,
                          text=True, timeout=timeout, cwd=str(ROOT))


def judge(summary, scenario):
    """(passed, what failed) of one run's summary."""
    failed = []
    if summary.get('outcome') != 'ok':
        failed.append(f'outcome {summary.get("outcome")}')
    impacts = summary.get('impacts') or []
    if not impacts or not impacts[0].get('tip_impact'):
        failed.append('tip not first')
    if summary.get('other_link_impacts', 1) or summary.get('other_link_contact_steps', 1):
        failed.append('another link touched')
    if not summary.get('max_impulsive_torque_ratio', 9) <= BOUND_TOLERANCE:
        failed.append('bound')
    if scenario == 'stabilization':
        f, f_star = summary.get('post_impact_force_mean_N'), summary.get('desired_force_N')
        if f is None or abs(f - f_star) > FORCE_TOLERANCE * f_star:
            failed.append(f'force {f}')
    return not failed, failed


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--out', default='out/robot_matrix')
    parser.add_argument('--robots', nargs='*', default=list(REGISTERED) + ['foreign'])
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix='robot_matrix_'))
    rows, failures = [], 0
    print('| robot | check | scenario | outcome | first contact (closed form) m/s | '
          'whole arm / bound | force N | QP failures | passed |')
    print('|---|---|---|---|---|---|---|---|---|')
    for robot in args.robots:
        robot_args = (foreign_arguments(tmp / 'lab_arm') if robot == 'foreign' else
                      ['--robot', robot, '--contact-offset', 'auto'])
        for scenario in SCENARIOS:
            check = cli('check-robot', '--scenario', scenario, *robot_args, '--duration',
                        str(DURATION_S))
            (out / f'{robot}_{scenario}_check.txt').write_text(check.stdout + check.stderr)
            # The values the check printed: the options above, and a -p it asks for.
            asked = re.findall(r'-p (\S+:=\S+)', ' '.join(check.stdout.split()))
            extra = [a for p in dict.fromkeys(asked) for a in ('-p', p)]
            run_dir = out / f'{robot}_{scenario}'
            run = cli('experiment', '--scenario', scenario, *robot_args, *extra, '--seed',
                      str(args.seed), '--duration', str(DURATION_S), '--out', str(run_dir),
                      '--no-plots', '--no-video', '--quiet')
            path = run_dir / 'summary.json'
            s = json.loads(path.read_text()) if path.exists() else {}
            passed, failed = judge(s, scenario) if s else (False, ['no summary'])
            passed = passed and run.returncode == 0
            failures += not passed
            force = (f'{s["post_impact_force_mean_N"]:.3f}'
                     if scenario == 'stabilization' and s.get('post_impact_force_mean_N')
                     is not None else '-')
            v, v_max = (s.get('first_contact_velocity_mps'),
                        s.get('closed_form_max_normal_velocity_controller_mps'))
            contact = f'{v:.4f} ({v_max:.4f})' if v is not None and v_max is not None else '-'
            ratio = s.get('max_impulsive_torque_ratio')
            said = f'exit {check.returncode}' + (f', {" ".join(extra)}' if extra else '')
            row = (f'| {robot} | {said} | {scenario} | {s.get("outcome")} '
                   f'(exit {run.returncode}) | {contact} | '
                   f'{ratio:.4f} | {force} | {s.get("qp_failures")} | '
                   f'{"yes" if passed else "no: " + ", ".join(failed)} |'
                   if ratio is not None else
                   f'| {robot} | {said} | {scenario} | exit {run.returncode} '
                   f'| - | - | - | - | no: {", ".join(failed)} |')
            print(row, flush=True)
            rows.append(row)
    print(f'{len(rows) - failures} of {len(rows)} runs passed on the first try')
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
