# SPDX-License-Identifier: BSD-3-Clause
"""proxsuite's iterations on the controller's QPs, with and without the inactive rows.

Run: .venv/bin/python bench/bench_iterations.py [--steps 1200]

Records the QPs of the closed loops of bench/bench_controller.py (UR5; generic (10) and
impact-aware, each with and without link clearance), then solves each sequence again,
warm-started as the controller does, under variants of what could make rows that never bind
cost iterations: proxsuite's dense backends (the controller names the primal-dual one; its
automatic choice; the primal one), the inactive bounds at ±inf instead of ±1e20, and the
clearance rows removed. Prints the iterations (mean, p50, p99), the solve time (update + solve,
p50) and the largest difference of the solutions from the controller's form.
"""

import argparse
import time

import numpy as np
import proxsuite
from bench_controller import MovingLoop

from impact_qp.core.layout import INF

DENSE = proxsuite.proxqp.dense
GUESS = proxsuite.proxqp.InitialGuess


def record(formulation: str, clearance: bool, steps: int):
    loop = MovingLoop('ur5', formulation, clearance, capture=True)
    loop.run(steps)
    return loop.problems, loop.ctl.solver.dims, loop.ctl.solver


def solve_sequence(problems, dims, solver, backend, unbounded=INF, drop=0):
    """Each QP warm-started from the previous solution; (iterations, µs, solutions)."""
    n_x, n_eq, n_in = dims
    rows = slice(0, n_in - drop)
    qp = DENSE.QP(n_x, n_eq, n_in - drop, False, DENSE.HessianType.Dense, backend)
    qp.settings.eps_abs, qp.settings.eps_rel = solver.eps_abs, 0.0
    qp.settings.max_iter, qp.settings.max_iter_in = solver.max_iter, solver.max_iter_in
    qp.settings.verbose = False
    iterations, times, solutions = [], [], []
    for k, prob in enumerate(problems):
        C, lower, upper = prob.C[rows], prob.l[rows].copy(), prob.u[rows].copy()
        lower[lower <= -0.5 * INF] = -unbounded
        upper[upper >= 0.5 * INF] = unbounded
        t0 = time.perf_counter()
        if k == 0:
            qp.init(prob.H, prob.g, prob.A, prob.b, C, lower, upper)
            qp.settings.initial_guess = GUESS.EQUALITY_CONSTRAINED_INITIAL_GUESS
            qp.solve()
            qp.settings.initial_guess = GUESS.WARM_START_WITH_PREVIOUS_RESULT
        else:
            qp.update(prob.H, prob.g, prob.A, prob.b, C, lower, upper)
            qp.solve()
        times.append((time.perf_counter() - t0) * 1e6)
        iterations.append(qp.results.info.iter)
        solutions.append(np.array(qp.results.x))
    return np.array(iterations), np.array(times), np.array(solutions)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=1200, help='QPs per loop')
    args = parser.parse_args()
    backends = DENSE.DenseBackend
    for formulation in ('generic', 'impact-aware'):
        for clearance in (False, True):
            problems, dims, solver = record(formulation, clearance, args.steps)
            variants = [('primal-dual (the controller)', {}),
                        ('automatic backend', dict(backend=backends.Automatic)),
                        ('primal backend', dict(backend=backends.PrimalLDLT)),
                        ('bounds at ±inf', dict(unbounded=np.inf))]
            if clearance:
                n_rows = len(solver_rows(problems[0]))
                variants.append(('clearance rows removed', dict(drop=n_rows)))
            reference = None
            for name, options in variants:
                options = {'backend': backends.PrimalDualLDLT, **options}
                its, times, x = solve_sequence(problems, dims, solver, **options)
                reference = x if reference is None else reference
                print(f'{formulation:<12} clearance {"on " if clearance else "off"} '
                      f'{dims[2]} rows  {name:<28} iterations mean {its.mean():4.2f} p50 '
                      f'{np.median(its):.0f} p99 {np.percentile(its, 99):.0f}  solve p50 '
                      f'{np.median(times):5.1f} µs  max |Δx| {np.abs(x - reference).max():.1e}')


def solver_rows(prob):
    """The clearance rows of a recorded QP (its last inequality group)."""
    return prob.C[prob.group_starts[-1]:]


if __name__ == '__main__':
    main()
