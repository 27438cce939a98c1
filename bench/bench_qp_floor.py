# SPDX-License-Identifier: BSD-3-Clause
"""What proxsuite's update and solve cost on the controller's own QPs, and what cuts it.

Records every QP a direct run solves (the stabilization scenario with the shipped robust
default: approach, impact, contact), then replays that sequence into proxsuite set up as
``impact_qp.core.qp.ProxQPSolver`` sets it up, and into variants of it, in interleaved
rounds (a load change hits every variant alike). For each: the median µs of ``update`` and of
``solve``, the mean iterations, and the largest difference of x from the baseline's. The
``same QP again`` row replays one contact-phase QP over and over: zero iterations, so it is
the floor of an update and a solve whose matrices changed. The ``(22) substituted`` row solves
the same QPs with δq̇ eliminated through the equality (22): fewer variables, no equalities.
Run it from the checkout:

    .venv/bin/python bench/bench_qp_floor.py --rounds 10 --duration 2.0
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]

import proxsuite  # noqa: E402

from impact_qp.core import qp as Q  # noqa: E402
from impact_qp.core.layout import INF  # noqa: E402

DENSE = proxsuite.proxqp.dense


def record(duration: float, seed: int) -> list:
    """The (H, g, A, b, C, l, u) of every QP the controller solved in a direct run."""
    from test_closed_loop import scenario_config

    from impact_qp.direct import run_direct
    seen = []
    solve_once = Q.ProxQPSolver._solve_once

    def spy(self, prob):
        seen.append(tuple(np.array(a, dtype=float, order='C', copy=True)
                          for a in (prob.H, prob.g, prob.A, prob.b, prob.C, prob.l, prob.u)))
        return solve_once(self, prob)
    Q.ProxQPSolver._solve_once = spy
    try:
        run_direct(scenario_config('stabilization.yaml', robust=True), duration,
                   world_options=dict(seed=seed))
    finally:
        Q.ProxQPSolver._solve_once = solve_once
    return seen


def free_rows(seq) -> np.ndarray:
    """The rows unbounded on both sides in every QP of ``seq`` (no step ever binds them)."""
    return np.logical_and.reduce([(p[5] <= -0.5 * INF) & (p[6] >= 0.5 * INF) for p in seq])


def without_rows(prob, drop):
    H, g, A, b, C, l, u = prob
    keep = ~drop
    return H, g, A, b, np.ascontiguousarray(C[keep]), l[keep].copy(), u[keep].copy()


def substituted(prob, n: int):
    """The QP with (22) substituted: δq̇ = A_δ⁻¹ (b − A_r x_r), A_δ the equality rows' δq̇
    columns and x_r = (q̈, λ) the variables left (n fewer, and no equalities). Returns that
    problem and (Z, x0), with x = Z x_r + x0."""
    H, g, A, b, C, l, u = prob
    size = H.shape[0]
    jump = np.arange(n, 2 * n)
    rest = np.r_[0:n, 2 * n:size]
    solve = np.linalg.solve(A[:, jump], np.c_[A[:, rest], b])
    Z = np.zeros((size, rest.size))
    Z[rest, np.arange(rest.size)] = 1.0
    Z[jump] = -solve[:, :-1]
    x0 = np.zeros(size)
    x0[jump] = solve[:, -1]
    cx0 = C @ x0
    reduced = (np.ascontiguousarray(Z.T @ H @ Z), Z.T @ (H @ x0 + g), None, None,
               np.ascontiguousarray(C @ Z), l - cx0, u - cx0)
    return reduced, (Z, x0)


class Variant:
    def __init__(self, name, problems, backend=Q._PRIMAL_DUAL, trim_z=False, lift=None):
        self.name, self.problems, self.trim_z, self.lift = name, problems, trim_z, lift
        n, n_in = problems[0][0].shape[0], problems[0][4].shape[0]
        n_eq = 0 if problems[0][2] is None else problems[0][2].shape[0]
        solver = Q.ProxQPSolver(n, n_eq, n_in)
        qp = solver._new_qp(backend)
        qp.init(*problems[0])
        qp.settings.initial_guess = Q._COLD_START
        qp.solve()
        qp.settings.initial_guess = Q._WARM_START
        self.qp, self.k = qp, 0
        self.t_update, self.t_solve, self.iters, self.xs = [], [], [], []

    def run(self, count):
        qp, problems, clock = self.qp, self.problems, time.perf_counter
        for _ in range(count):
            prob = problems[self.k % len(problems)]
            self.k += 1
            t0 = clock()
            qp.update(*prob)
            if self.trim_z:          # multipliers left at ~1e-50 re-enter the active set
                z = qp.results.z
                z[np.abs(z) < 1e-30] = 0.0
            t1 = clock()
            qp.solve()
            t2 = clock()
            self.t_update.append(t1 - t0)
            self.t_solve.append(t2 - t1)
            self.iters.append(qp.results.info.iter)
            x = np.array(qp.results.x)
            if self.lift is not None:          # back to the full x: Z x_r + x0
                Z, x0 = self.lift[(self.k - 1) % len(problems)]
                x = Z @ x + x0
            self.xs.append(x)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rounds', type=int, default=10, help='passes over the recorded sequence')
    ap.add_argument('--duration', type=float, default=2.0, help='sim seconds recorded')
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args(argv)
    if args.rounds < 1 or args.duration <= 0:
        ap.error('--rounds and --duration must be positive')
    seq = record(args.duration, args.seed)
    dims = (seq[0][0].shape[0], seq[0][2].shape[0], seq[0][4].shape[0])
    print(f'{len(seq)} QPs recorded (variables, equalities, rows: {dims}); proxsuite '
          f'{proxsuite.__version__}', flush=True)
    drop = free_rows(seq)
    dropped = [without_rows(p, drop) for p in seq]
    n_joints = dims[1]                       # (22) as an equality: one row per joint
    subs = [substituted(p, n_joints) for p in seq]
    variants = [Variant('as the controller sets it up', seq),
                Variant('the same, again (noise check)', seq),
                Variant('multipliers below 1e-30 zeroed before solve', seq, trim_z=True),
                Variant(f'rows free on both sides dropped ({dropped[0][4].shape[0]} rows)',
                        dropped),
                Variant('primal LDLT backend', seq, backend=DENSE.DenseBackend.PrimalLDLT),
                Variant(f'(22) substituted ({subs[0][0][0].shape[0]} variables, no '
                        'equalities)', [r for r, _ in subs], lift=[z for _, z in subs]),
                Variant('same QP again (contact phase, 0 iterations)', [seq[-1]])]
    block = 50
    for _ in range(args.rounds):
        for start in range(0, len(seq), block):
            for v in variants:
                v.run(min(block, len(seq) - start))
    base = variants[0]
    print(f'{"":48s} {"update":>8s} {"solve":>8s} {"sum":>8s} {"iters":>6s} {"max|dx|":>9s}')
    for v in variants:
        tu, ts = 1e6 * np.array(v.t_update), 1e6 * np.array(v.t_solve)
        if v.problems is seq or v.problems is dropped or v.lift is not None:
            dx = max(float(np.max(np.abs(a - b))) for a, b in zip(v.xs, base.xs))
            dx_text = f'{dx:9.1e}'
        else:
            dx_text = f'{"-":>9s}'
        print(f'{v.name:48s} {np.median(tu):8.1f} {np.median(ts):8.1f} '
              f'{np.median(tu + ts):8.1f} {np.mean(v.iters):6.2f} {dx_text}')
    print('µs, medians over every call')
    return 0


if __name__ == '__main__':
    sys.exit(main())
