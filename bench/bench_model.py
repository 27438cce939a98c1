# SPDX-License-Identifier: BSD-3-Clause
"""Time of the Pinocchio side of a step: RobotModel.update, and it with link clearance's support
points.

Run: .venv/bin/python bench/bench_model.py [--calls 20000] [--robot ur5]
Prints p50 / p99 per call in µs of ``RobotModel.update(q, q̇)`` and of the update followed by
``LinkGeometry.support`` (which reads the joint Jacobians the update leaves in Pinocchio's data),
over 200 random states, the two alternated in blocks. The same script runs on older commits
(public calls only), to compare them in one window.
"""

import argparse
import time

import numpy as np

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--calls', type=int, default=20000)
    parser.add_argument('--robot', default='ur5')
    args = parser.parse_args()
    ctl = ImpactController(ControllerConfig(robot=args.robot))
    model, geo = ctl.model, ctl.link_geometry
    n = np.asarray(ctl.config.wall_normal, dtype=float)
    n = n / np.linalg.norm(n)
    rng = np.random.default_rng(0)
    states = [(rng.uniform(-2.5, 2.5, ctl.n), rng.uniform(-2.0, 2.0, ctl.n))
              for _ in range(200)]

    def update(q, dq):
        model.update(q, dq, checked=True)

    def with_support(q, dq):
        model.update(q, dq, checked=True)
        geo.support(model.model, model.data, n, q, dq)

    times = {'update': [], 'update + support': []}
    fns = {'update': update, 'update + support': with_support}
    clock = time.perf_counter
    for _ in range(max(1, args.calls // len(states))):
        for name, fn in fns.items():
            for q, dq in states:
                t0 = clock()
                fn(q, dq)
                times[name].append(clock() - t0)
    for name, vals in times.items():
        us = np.asarray(vals) * 1e6
        print(f'{args.robot} {name:<18} p50 {np.percentile(us, 50):7.2f} / '
              f'p99 {np.percentile(us, 99):7.2f} µs')


if __name__ == '__main__':
    main()
