# SPDX-License-Identifier: BSD-3-Clause
"""Per-step time of the impact-aware controller against TSID's step, and the same QPs under other
solvers.

Run: .venv/bin/python bench/bench_controller.py [--steps 3000] [--rounds 6]
(bench/make_tsid_env.sh first creates the TSID peer's environment, .venv-tsid).

On the UR5, three loops run alternately in one window, ``--rounds`` blocks each: our
impact-aware step with link clearance, TSID's step (bench/tsid_peer.py in its own process and
environment: an SE3 task on tool0, posture, joint position/velocity/acceleration and actuation
bounds, eiquadprog) and our generic QP (10) without link clearance. Each is a closed loop on its
own q̈ that starts again every 400 steps, so the QP changes every step. For ours the bench
prints p50/p99 of the model update, the QP assembly, the proxsuite solve (with its iteration
count) and the full step; the rest of a step (the phase logic, the solution's check, the
torque, the margins) is the full step less the three parts. Then the Panda (``--robots``), and
the recorded QPs solved again by the other solvers installed (cvxopt, as the paper's authors
used; quadprog; OSQP; DAQP) with the ratio to proxsuite (``--compare 0`` skips them).
Without the peer's environment the bench says so and prints ours alone. While the loops run,
one line per round gives the three loops' p50 of that round, in the order they ran.

First, the kernels' compile time (core/jit.py): a fresh interpreter builds a controller with
numba's cache in an empty folder (the first run on a machine), then a second one with that
cache (every later run); ``--no-compile-time`` skips them.

The last two lines: ``controller_step_ms p50=<x> p99=<y> step/(update+solve)=<r>`` for the UR5
impact-aware step (r the ratio of the p50s), then ``ratios: impact-aware/tsid p50=.. p99=..
generic/tsid p50=.. p99=.. step/(update+solve)=.. (goals 5, 3, 1.3)`` (the goals of issue 26:
≤ 5, ≤ 3, ≤ 1.3).
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController
from impact_qp.core.robots import prepared_urdf_text

DT = 0.005          # control period [s]
WARMUP = 50         # steps excluded from the statistics
EPISODE = 400       # steps between restarts (a new approach, as in repeated impacts)
ROOT = Path(__file__).resolve().parent.parent


class MovingLoop:
    """Closed loop on the controller's own prediction, run in blocks of steps."""

    def __init__(self, robot: str, formulation: str = 'impact-aware',
                 link_clearance: bool = True, capture: bool = False) -> None:
        cfg = ControllerConfig(robot=robot, formulation=formulation,
                               link_clearance=link_clearance)
        self.ctl = ImpactController(cfg)
        self.q = self.ctl.model.neutral()
        self.dq = np.zeros(self.ctl.n)
        self.k = 0
        self.outs, self.problems = [], []
        self._captured = {}
        if capture:
            orig_solve = self.ctl.solver.solve

            def solve(prob):
                self._captured['p'] = prob.copy()    # the assembly's arrays change in place
                return orig_solve(prob)
            self.ctl.solver.solve = solve
        self.run(WARMUP, keep=False)

    def run(self, steps: int, keep: bool = True) -> None:
        ctl = self.ctl
        for _ in range(steps):
            out = ctl.step(self.k * DT, self.q, self.dq)
            if keep:
                self.outs.append(out)
                if 'p' in self._captured:
                    self.problems.append(self._captured['p'])
            self.dq = self.dq + out.ddq * DT
            self.q = self.q + self.dq * DT
            self.k += 1
            if self.k % EPISODE == 0:
                self.q, self.dq = ctl.model.neutral(), np.zeros(ctl.n)
                ctl.reset()


class TsidPeer:
    """bench/tsid_peer.py in its own interpreter (the env of bench/make_tsid_env.sh)."""

    def __init__(self, python: str, robot: str) -> None:
        ctl = ImpactController(ControllerConfig(robot=robot, link_clearance=False))
        spec = ctl.model.spec
        self._urdf = tempfile.NamedTemporaryFile('w', suffix='.urdf', delete=False)
        self._urdf.write(prepared_urdf_text(spec))     # the very model of our controller
        self._urdf.close()
        q0 = ','.join(repr(float(v)) for v in ctl.model.neutral())
        self.proc = subprocess.Popen(
            [python, str(ROOT / 'bench' / 'tsid_peer.py'), '--urdf', self._urdf.name,
             '--frame', spec.contact_frame, '--q0', q0, '--dt', str(DT)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f'the TSID peer ({python}) exited with {self.proc.wait()}')
        self.info = json.loads(line)
        self.step, self.data, self.solve, self.failed = [], [], [], 0
        self._ask(WARMUP)

    def _ask(self, steps: int) -> dict:
        self.proc.stdin.write(f'run {steps}\n')
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def run(self, steps: int) -> None:
        res = self._ask(steps)
        self.step += res['step']
        self.data += res['data']
        self.solve += res['solve']
        self.failed += res['failed']

    def close(self) -> None:
        self.proc.stdin.write('quit\n')
        self.proc.stdin.flush()
        self.proc.wait(timeout=10)
        os.unlink(self._urdf.name)


def start_peer(python: str, robot: str):
    """The TSID peer, or None with the reason printed."""
    if not Path(python).exists():
        print(f'TSID peer: not available ({python} does not exist; create it with '
              f'bench/make_tsid_env.sh): ours alone')
        return None
    try:
        return TsidPeer(python, robot)
    except (OSError, RuntimeError, ValueError) as exc:
        print(f'TSID peer: not available ({exc}): ours alone')
        return None


COMPILE_PROBE = ('import json, time; t0 = time.perf_counter(); '
                 'from impact_qp.core.config import ControllerConfig; '
                 'from impact_qp.core.controller import ImpactController; '
                 't1 = time.perf_counter(); ctl = ImpactController(ControllerConfig(robot={!r})); '
                 'print(json.dumps([t1 - t0, time.perf_counter() - t1, ctl.compile_time_s]))')


def compile_times(robot: str) -> None:
    """Print the kernels' compile time with a cold cache, then their load from it."""
    with tempfile.TemporaryDirectory(prefix='numba_cache_') as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ('first run (empty cache): compile', 'next runs (cached): load'):
            out = subprocess.run([sys.executable, '-c', COMPILE_PROBE.format(robot)], env=env,
                                 capture_output=True, text=True, check=True).stdout
            imports, construct, kernels = json.loads(out.splitlines()[-1])
            print(f'kernels, {label} {kernels:.2f} s (a fresh process: imports {imports:.2f} s, '
                  f'the controller built in {construct:.2f} s)')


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


def p50_of(outs) -> float:
    return pct([o.step_time_s for o in outs], 50)


def print_ours(name: str, outs) -> None:
    ok = sum(o.ok for o in outs)
    iters = [o.iterations for o in outs]
    print(f'{name}: {len(outs)} steps ({ok} solved), proxsuite iterations p50 '
          f'{np.percentile(iters, 50):.0f} / p99 {np.percentile(iters, 99):.0f}, ms p50 / p99:')
    rest = [o.step_time_s - o.update_time_s - o.assemble_time_s - o.solve_time_s for o in outs]
    for label, vals in (('model update', [o.update_time_s for o in outs]),
                        ('QP assembly', [o.assemble_time_s for o in outs]),
                        (' of it clearance', [o.clearance_time_s for o in outs]),
                        ('proxsuite solve', [o.solve_time_s for o in outs]),
                        ('rest of the step', rest),
                        ('full step', [o.step_time_s for o in outs])):
        print(f'  {label:<16} {pct(vals, 50):7.3f} / {pct(vals, 99):7.3f}')


def compare_solvers(loop: MovingLoop, count: int) -> None:
    outs, problems = loop.outs[:count], loop.problems[:count]
    p50_prox = pct([o.solve_time_s for o in outs], 50)
    for name, fn in other_solvers().items():
        times, errs = [], []
        for prob, out in zip(problems, outs):
            t0 = time.perf_counter()
            x = fn(prob)
            times.append(time.perf_counter() - t0)
            if out.ok:
                errs.append(np.max(np.abs(x[:len(out.ddq)] - out.ddq)))
        print(f'  {name:<24} p50 {pct(times, 50):7.3f} ms = {pct(times, 50) / p50_prox:6.1f}x '
              f'proxsuite; max |q̈ - q̈_proxsuite| {max(errs):.1e}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=3000, help='steps per loop')
    parser.add_argument('--rounds', type=int, default=6, help='alternated blocks per loop')
    parser.add_argument('--compare', type=int, default=300, help='QPs per other solver')
    parser.add_argument('--robots', default='ur5,panda',
                        help='arms; the first runs against the peer')
    parser.add_argument('--tsid-python', default=str(ROOT / '.venv-tsid' / 'bin' / 'python'),
                        help='interpreter of the TSID peer (bench/make_tsid_env.sh)')
    parser.add_argument('--no-compile-time', action='store_true',
                        help="skip the kernels' compile-time probe")
    args = parser.parse_args()
    robots = args.robots.split(',')
    main_robot = robots[0]
    if not args.no_compile_time:
        compile_times(main_robot)
    capture = args.compare > 0
    ia = MovingLoop(main_robot, 'impact-aware', True, capture)
    generic = MovingLoop(main_robot, 'generic', False)
    peer = start_peer(args.tsid_python, main_robot)
    block = max(1, args.steps // args.rounds)
    for k in range(args.rounds):
        ia.run(block)
        line = f'round {k + 1}: ours impact-aware {p50_of(ia.outs[-block:]):.3f} ms'
        if peer is not None:
            peer.run(block)
            line += f', TSID {pct(peer.step[-block:], 50):.3f} ms'
        generic.run(block)
        print(f'{line}, ours generic {p50_of(generic.outs[-block:]):.3f} ms (p50 of the round)')
    print_ours(f'{main_robot} impact-aware, link clearance', ia.outs)
    if capture:
        compare_solvers(ia, args.compare)
    print_ours(f'{main_robot} generic (10), no link clearance', generic.outs)
    if peer is not None:
        peer.close()
        print(f'{main_robot} TSID {peer.info["tsid"]} (pin {peer.info["pin"]}) peer: '
              f'{len(peer.step)} steps '
              f'({peer.failed} failed), {peer.info["n_var"]} variables, {peer.info["n_eq"]} '
              f'equalities, {peer.info["n_in"]} inequalities, ms p50 / p99:')
        for label, vals in (('computeProblemData', peer.data), ('eiquadprog solve', peer.solve),
                            ('full step', peer.step)):
            print(f'  {label:<18} {pct(vals, 50):7.3f} / {pct(vals, 99):7.3f}')
    for robot in robots[1:]:
        loop = MovingLoop(robot, 'impact-aware', True, capture)
        loop.run(args.steps)
        print_ours(f'{robot} impact-aware, link clearance', loop.outs)
        if capture:
            compare_solvers(loop, args.compare)
    step = [o.step_time_s for o in ia.outs]
    floor = pct([o.update_time_s for o in ia.outs], 50) + pct([o.solve_time_s for o in ia.outs],
                                                              50)
    own = pct(step, 50) / floor
    print(f'controller_step_ms p50={pct(step, 50):.3f} p99={pct(step, 99):.3f} '
          f'step/(update+solve)={own:.2f}')
    if peer is None:
        print(f'ratios: no TSID peer step/(update+solve)={own:.2f}')
        return
    gen = [o.step_time_s for o in generic.outs]
    t50, t99 = pct(peer.step, 50), pct(peer.step, 99)
    print(f'ratios: impact-aware/tsid p50={pct(step, 50) / t50:.1f} '
          f'p99={pct(step, 99) / t99:.1f} generic/tsid p50={pct(gen, 50) / t50:.1f} '
          f'p99={pct(gen, 99) / t99:.1f} step/(update+solve)={own:.2f} (goals 5, 3, 1.3)')


if __name__ == '__main__':
    main()
