# SPDX-License-Identifier: BSD-3-Clause
"""Per-step time of the impact-aware controller, and the same QPs under other solvers.

Run: .venv/bin/python bench/bench_controller.py [--steps 3000]
Prints, for the UR5 and the Panda, p50/p99 of the model update, the QP assembly, the proxsuite
solve and the full step over consecutive steps of a moving state (a closed loop integrating the
controller's own q̈, so the QP changes every step), then the recorded QPs solved again by the
other solvers installed (cvxopt, as the paper's authors used; quadprog; OSQP; DAQP) with the ratio
to proxsuite (``--compare 0`` skips them). The rest of a step (the phase logic, the solution's
check, the torque, the margins) is the full step less the three parts. The last line is
`controller_step_ms p50=<x> p99=<y> step/(update+solve)=<r>` for the full UR5 step, r the ratio
of the p50s measured in this run.
"""

import argparse
import time

import numpy as np

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController

DT = 0.005          # control period [s]
WARMUP = 50         # steps excluded from the statistics


def moving_loop(robot: str, steps: int):
    """Closed loop on the controller's own prediction; returns step outputs and the QPs."""
    cfg = ControllerConfig(robot=robot, formulation='impact-aware')
    ctl = ImpactController(cfg)
    q = ctl.model.neutral()
    dq = np.zeros(ctl.n)
    outs, problems = [], []
    captured = {}
    orig_solve = ctl.solver.solve

    def capture(prob):
        captured['p'] = prob.copy()        # the assembly's arrays change in place
        return orig_solve(prob)
    ctl.solver.solve = capture
    for k in range(steps + WARMUP):
        out = ctl.step(k * DT, q, dq)
        if k >= WARMUP:
            outs.append(out)
            problems.append(captured['p'])
        dq = dq + out.ddq * DT
        q = q + dq * DT
        if k % 400 == 399:        # back to the start: a new approach, as in repeated impacts
            q, dq = ctl.model.neutral(), np.zeros(ctl.n)
            ctl.reset()
    return outs, problems


def pct(values, p):
    return float(np.percentile(np.asarray(values) * 1e3, p))


def other_solvers():
    solvers = {}
    try:
        import cvxopt
        import cvxopt.solvers
        cvxopt.solvers.options['show_progress'] = False

        def solve_cvxopt(p):
            G = np.vstack([p.C[p.u < 1e19], -p.C[p.l > -1e19]])
            h = np.concatenate([p.u[p.u < 1e19], -p.l[p.l > -1e19]])
            sol = cvxopt.solvers.qp(cvxopt.matrix(p.H), cvxopt.matrix(p.g), cvxopt.matrix(G),
                                    cvxopt.matrix(h), cvxopt.matrix(p.A), cvxopt.matrix(p.b))
            return np.array(sol['x']).ravel()
        solvers['cvxopt'] = solve_cvxopt
    except ImportError:
        pass
    try:
        import quadprog

        def solve_quadprog(p):
            up, lo = p.u < 1e19, p.l > -1e19
            Cq = np.vstack([p.A, -p.C[up], p.C[lo]]).T
            bq = np.concatenate([p.b, -p.u[up], p.l[lo]])
            return quadprog.solve_qp(p.H, -p.g, Cq, bq, meq=p.A.shape[0])[0]
        solvers['quadprog'] = solve_quadprog
    except ImportError:
        pass
    try:
        import osqp
        import scipy.sparse as sp

        def solve_osqp(p):
            m = osqp.OSQP()
            A = sp.csc_matrix(np.vstack([p.A, p.C]))
            lo = np.concatenate([p.b, np.maximum(p.l, -1e30)])
            up = np.concatenate([p.b, np.minimum(p.u, 1e30)])
            m.setup(sp.csc_matrix(np.triu(p.H)), p.g, A, lo, up, verbose=False,
                    eps_abs=1e-9, eps_rel=1e-9, polishing=True)
            return m.solve().x
        solvers['osqp (setup each step)'] = solve_osqp
    except ImportError:
        pass
    try:
        import daqp
        from ctypes import c_int

        def solve_daqp(p):
            Ad = np.vstack([p.A, p.C])
            bu = np.concatenate([p.b, np.minimum(p.u, 1e30)])
            bl = np.concatenate([p.b, np.maximum(p.l, -1e30)])
            sense = np.zeros(len(bu), dtype=c_int)
            sense[:p.A.shape[0]] = 5          # equality constraints
            x, *_ = daqp.solve(p.H, p.g, Ad, bu, bl, sense)
            return x
        solvers['daqp'] = solve_daqp
    except ImportError:
        pass
    return solvers


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=3000)
    parser.add_argument('--compare', type=int, default=300, help='QPs per other solver')
    args = parser.parse_args()
    ur5 = []
    for robot in ('ur5', 'panda'):
        outs, problems = moving_loop(robot, args.steps)
        ok = sum(o.ok for o in outs)
        print(f'{robot}: {len(outs)} steps ({ok} solved), ms p50 / p99:')
        rest = [o.step_time_s - o.update_time_s - o.assemble_time_s - o.solve_time_s
                for o in outs]
        for name, vals in (('model update', [o.update_time_s for o in outs]),
                           ('QP assembly', [o.assemble_time_s for o in outs]),
                           (' of it clearance', [o.clearance_time_s for o in outs]),
                           ('proxsuite solve', [o.solve_time_s for o in outs]),
                           ('rest of the step', rest),
                           ('full step', [o.step_time_s for o in outs])):
            print(f'  {name:<16} {pct(vals, 50):7.3f} / {pct(vals, 99):7.3f}')
        if robot == 'ur5':
            ur5 = outs
        if args.compare <= 0:
            continue
        prox = [o.solve_time_s for o in outs[:args.compare]]
        p50_prox = pct(prox, 50)
        for name, fn in other_solvers().items():
            times, errs = [], []
            for prob, out in zip(problems[:args.compare], outs[:args.compare]):
                t0 = time.perf_counter()
                x = fn(prob)
                times.append(time.perf_counter() - t0)
                if out.ok:
                    errs.append(np.max(np.abs(x[:len(out.ddq)] - out.ddq)))
            print(f'  {name:<24} p50 {pct(times, 50):7.3f} ms = {pct(times, 50) / p50_prox:6.1f}x '
                  f'proxsuite; max |q̈ - q̈_proxsuite| {max(errs):.1e}')
    step = [o.step_time_s for o in ur5]
    floor = pct([o.update_time_s for o in ur5], 50) + pct([o.solve_time_s for o in ur5], 50)
    print(f'controller_step_ms p50={pct(step, 50):.3f} p99={pct(step, 99):.3f} '
          f'step/(update+solve)={pct(step, 50) / floor:.2f}')


if __name__ == '__main__':
    main()
