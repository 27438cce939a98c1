# SPDX-License-Identifier: BSD-3-Clause
"""The bridge's physics engines measured the same way: rebound, impulses, jump prediction.

``python bench/bench_engines.py [--engines pybullet,dart,mujoco] [--robots ur5,panda]
[--impacts 25]`` prints, per engine and robot: M(q) and g(q) against Pinocchio, the rebound
ratio of a frontal launch at several speeds (gravity off, zero torque) and the steps the
contact lasts, then over random impacts near q0 (v_n 0.1-0.7 m/s, tangential speed up to
0.4 v_n, gravity on with gravity compensation) the rebound ratio, the generalised impulse from
the engine's contact forces against M δq̇, and the error of the jump prediction (22), and the
free-flight physics speed. The numbers of docs/sim_bridge.md, "Engines".
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from impact_qp.core.impact_model import joint_velocity_jump_eq22  # noqa: E402
from impact_qp.core.robot_model import RobotModel  # noqa: E402
from sim_bridge.world import SimWorld, WorldConfig  # noqa: E402

SPEEDS = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 0.7)


def launch(world: SimWorld, q, v_contact, max_steps: int = 400):
    """Teleport to q with q̇ = J⁺ v_contact and step (gravity compensation, if any) until the
    first impact closes."""
    world.set_state(q, np.linalg.pinv(world.contact_jacobian(q)) @ v_contact)
    tau = (lambda q_, dq_: world.gravity_torques(q_)) if any(world.spec.gravity) else \
        np.zeros(world.dof)
    for _ in range(max_steps):
        world.step(tau, 1)
        if world.impacts:
            return world.impacts[0]
    return None


def measure(engine: str, robot: str, impacts: int) -> None:
    model = RobotModel.from_name(robot)
    with SimWorld(WorldConfig(engine=engine, robot=robot, gravity=False)) as world:
        rng = np.random.default_rng(0)
        err_m = err_g = 0.0
        with SimWorld(WorldConfig(engine=engine, robot=robot)) as grav:
            for _ in range(10):
                q = grav.q0 + rng.uniform(-0.3, 0.3, grav.dof)
                state = model.update(q, np.zeros(grav.dof))
                err_m = max(err_m, np.linalg.norm(grav.mass_matrix(q) - state.M)
                            / np.linalg.norm(state.M))
                err_g = max(err_g, np.linalg.norm(grav.gravity_torques(q) - state.g)
                            / np.linalg.norm(state.g))
        print(f'{engine} {robot}: M vs Pinocchio {err_m:.1e}, g {err_g:.1e} (the 1 g tip)')
        cells = []
        for v in SPEEDS:
            world.reset(wall_distance=0.004)
            ev = launch(world, world.q0, -world.n * v)
            cells.append('-' if ev is None else f'{ev.restitution_ratio:.4f} ({ev.window_steps})')
        print(f'  frontal rebound (contact steps) at {", ".join(f"{v:g}" for v in SPEEDS)} '
              f'm/s: {", ".join(cells)}')
    with SimWorld(WorldConfig(engine=engine, robot=robot)) as world:
        rng = np.random.default_rng(3)
        n = world.n
        ratios, gen_err, jump_err = [], [], []
        q_home = world.q0.copy()    # reset(q0=...) moves world.q0
        for _ in range(20 * impacts):
            if len(ratios) == impacts:
                break
            q = q_home + rng.uniform(-0.15, 0.15, world.dof)
            world.reset(q0=q, wall_distance=0.005)
            if world.other_links_clearance() <= 0.02:
                continue
            v_n = rng.uniform(0.1, 0.7)
            tangent = rng.normal(size=3)
            tangent -= n * (n @ tangent)
            tangent /= np.linalg.norm(tangent)
            ev = launch(world, q, -n * v_n + tangent * rng.uniform(0.0, 0.4) * v_n)
            if ev is None or ev.other_links_in_contact:
                continue
            ratios.append(ev.restitution_ratio)
            jump = np.asarray(ev.impulsive_torque_from_jump_Nm)
            gen_err.append(np.max(np.abs(np.asarray(ev.whole_arm_impulsive_torque_Nm) - jump))
                           / np.max(np.abs(jump)))
            state = model.update(ev.q, ev.dq_pre)
            predicted = joint_velocity_jump_eq22(state.J, state.M_inv, n, 0.8, ev.dq_pre,
                                                 'paper')
            measured = ev.measured_joint_velocity_jump
            jump_err.append(np.linalg.norm(measured - predicted) / np.linalg.norm(measured))
        print(f'  {impacts} random impacts: rebound median {np.median(ratios):.4f} '
              f'[{min(ratios):.4f}, {max(ratios):.4f}]; |sum J^T Pi - M dq| / |M dq| max '
              f'{max(gen_err):.1e}; jump prediction (22) median {np.median(jump_err):.1%}, '
              f'90th percentile {np.percentile(jump_err, 90):.1%}')
        world.reset(wall_distance=1.0)
        tau = np.zeros(world.dof)
        t0 = time.perf_counter()
        world.step(tau, 2000)
        print(f'  free flight: {2000 / (time.perf_counter() - t0):.0f} physics steps/s')


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--engines', default='pybullet,dart,mujoco')
    parser.add_argument('--robots', default='ur5,panda')
    parser.add_argument('--impacts', type=int, default=25)
    args = parser.parse_args(argv)
    for engine in args.engines.split(','):
        for robot in args.robots.split(','):
            measure(engine, robot, args.impacts)
    return 0


if __name__ == '__main__':
    sys.exit(main())
