# SPDX-License-Identifier: BSD-3-Clause
"""Are a run's QP failures real? Every solve that failed in a direct run, checked by HiGHS.

Runs one experiment on the direct path (impact_qp.direct, the same controller and world as
the ROS experiment, as the study does), keeps every QP that proxsuite did not solve, and asks
HiGHS (scipy.optimize.linprog) whether its constraints, A x = b and l <= C x <= u, have a
point at all. A QP the solver failed on while HiGHS finds it feasible is a solver failure,
not the controller's (see docs/departures.md, proxsuite's infeasibility test).

    .venv/bin/python bench/qp_failures_highs.py --scenario feasibility --mode generic --seed 3
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# Bounds at or beyond this are proxsuite's infinity (core/qp.py uses 1e20).
INFINITE = 1e19


def feasible(prob) -> bool:
    """HiGHS's answer: do A x = b, l <= C x <= u have a solution?"""
    from scipy.optimize import linprog
    n = prob.H.shape[0]
    rows, rhs = [], []
    for c, lo, hi in zip(prob.C, prob.l, prob.u):
        if hi < INFINITE:
            rows.append(c)
            rhs.append(hi)
        if lo > -INFINITE:
            rows.append(-c)
            rhs.append(-lo)
    eq = prob.A.shape[0] > 0
    res = linprog(np.zeros(n), A_ub=np.array(rows) if rows else None,
                  b_ub=np.array(rhs) if rows else None, A_eq=prob.A if eq else None,
                  b_eq=prob.b if eq else None, bounds=[(None, None)] * n, method='highs')
    return res.status == 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--scenario', default='feasibility',
                    choices=['feasibility', 'stabilization', 'max-impulse'])
    ap.add_argument('--mode', default='generic', choices=['generic', 'impact-aware'])
    ap.add_argument('--seed', type=int, default=3)
    ap.add_argument('--robot', default='ur5')
    ap.add_argument('--duration', type=float, default=1.6)
    ap.add_argument('--engine', default='pybullet', choices=['pybullet', 'dart', 'mujoco'])
    args = ap.parse_args(argv)

    from impact_qp.core import qp as qp_module
    from impact_qp.direct import run_direct
    from impact_qp.experiment import build_parameters
    from impact_qp.names import BRIDGE, CONTROLLER
    from impact_qp.study.samples import bridge_values, hold_torque
    from impact_qp.summary import controller_config
    from sim_bridge.params import world_config

    params = build_parameters(args.scenario, args.mode, seed=args.seed,
                              duration=args.duration, robot=args.robot,
                              bridge={'engine': args.engine})
    failed = []
    solve = qp_module.ProxQPSolver.solve

    def keeping_failures(self, prob):
        res = solve(self, prob)
        if not res.ok:
            failed.append((prob.copy(), res.status))
        return res
    qp_module.ProxQPSolver.solve = keeping_failures
    try:
        run = run_direct(controller_config(params[CONTROLLER]), args.duration,
                         world_config=world_config(bridge_values(params[BRIDGE])),
                         bumpless_from=hold_torque)
    finally:
        qp_module.ProxQPSolver.solve = solve
    answers = [feasible(prob) for prob, _ in failed]
    statuses = sorted({status for _, status in failed})
    print(f'{args.robot} {args.engine} {args.scenario} {args.mode} seed {args.seed}, '
          f'{args.duration:g} s: '
          f'{run.controller.counters["qp_failures"]} QP failures (steps), {len(failed)} failed '
          f'solves (retries and fallbacks included): HiGHS finds {sum(answers)} feasible, '
          f'{len(answers) - sum(answers)} infeasible; solver statuses {statuses}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
