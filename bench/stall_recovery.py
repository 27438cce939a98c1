# SPDX-License-Identifier: BSD-3-Clause
"""How fast the loop is back after the controller is frozen: SIGSTOP, SIGCONT, N times.

Runs the bridge and the controller as processes (the stabilization scenario, as
``test/test_lockstep_faults.py`` does), waits until the arm presses on the wall, then stops
the controller ``--stops`` times for ``--stop-s`` seconds each. For each stop it prints the sim
time from the SIGCONT to the first state the controller answered at lag 0 (the bridge applied
the answer to that very state) and to its first answer at all, then the distribution, and the
intake rebuilds and stalls the controller counted (its log). Run it from the checkout whose
code it measures:

    .venv/bin/python bench/stall_recovery.py --stops 30 --stop-s 2.0 --out out/stall_recovery
"""

import argparse
import json
import os
import signal
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]
os.chdir(ROOT)     # the node processes (python -m ...) import this checkout's code

import numpy as np  # noqa: E402
import test_lockstep_faults as faults  # noqa: E402


def recovery_after(w, t_cont_ns):
    """(s to the first state answered at lag 0, s to the first answer) after the SIGCONT at
    sim time ``t_cont_ns``; None where there is none."""
    first = next((s for s in sorted(x for x in w.states if x >= t_cont_ns)
                  if faults.lag(w, s) == 0), None)
    answered = min((x for x in w.commands if x >= t_cont_ns), default=None)
    return tuple(None if t is None else (t - t_cont_ns) * 1e-9 for t in (first, answered))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--stops', type=int, default=30)
    ap.add_argument('--stop-s', type=float, default=2.0, help='how long each stop lasts [s]')
    ap.add_argument('--out', type=Path, default=Path('out/stall_recovery'))
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with faults.loop_on_the_wall(args.out) as (w, bridge, ctl):
        for i in range(args.stops):
            ctl.send_signal(signal.SIGSTOP)
            w.until(lambda: False, args.stop_s, bridge)
            ctl.send_signal(signal.SIGCONT)
            t_cont = w.sim_ns
            # 4 s of sim time after it, and 1 s of wall time for the stragglers
            w.until(lambda: w.sim_ns >= t_cont + 4_000_000_000, 60, bridge)
            w.until(lambda: False, 1.0, bridge)
            lag0, answer = recovery_after(w, t_cont)
            rows.append({'stop': i + 1, 'lag0_s': lag0, 'first_answer_s': answer})
            print(f'stop {i + 1}: at lag 0 after {lag0} s, first answer after {answer} s',
                  flush=True)
    log = (args.out / 'ctl.log').read_text()
    back = np.array([np.inf if r['lag0_s'] is None else r['lag0_s'] for r in rows])
    summary = {
        'stops': len(rows), 'stop_s': args.stop_s,
        'median_s': float(np.median(back)), 'max_s': float(np.max(back)),
        'over_0.5_s': int(np.sum(back > 0.5)), 'over_1_s': int(np.sum(back > 1.0)),
        'intake_rebuilds': log.count('subscriptions moved to a new DDS participant'),
        'stalls_logged': log.count('did not run for'),
    }
    (args.out / 'stall_recovery.json').write_text(json.dumps({'rows': rows,
                                                              'summary': summary}, indent=1))
    print('summary:', json.dumps(summary))
    return 0


if __name__ == '__main__':
    sys.exit(main())
