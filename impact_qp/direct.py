# SPDX-License-Identifier: BSD-3-Clause
"""Closed loop of the core controller and the pybullet world in one process, without ROS.

For tuning, tests and benchmarks: the same controller step and the same world as the ROS
experiment, with the same lockstep timing (one control step, then physics_rate/control_rate
physics steps), but no DDS in between.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Dict, List, Optional, Union

import numpy as np

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController, StepOutput


@dataclasses.dataclass
class DirectRun:
    """Time series of a direct closed-loop run (one row per control step)."""

    t: np.ndarray
    normal_velocity: np.ndarray
    normal_force: np.ndarray
    f_qp_normal: np.ndarray
    tau: np.ndarray
    predicted_dtau: np.ndarray
    status: List[str]
    phase: List[str]
    impacts: List[dict]
    wall_distance: float
    controller: ImpactController
    detected: List[float] = dataclasses.field(default_factory=list)   # impact detections [s]
    world_stats: Dict[str, object] = dataclasses.field(default_factory=dict)
    q: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 0)))  # per step


def run_direct(config: ControllerConfig, duration: float = 3.0, physics_rate: float = 1000.0,
               world_options: Optional[Dict] = None,
               bumpless_from: Union[None, np.ndarray, Callable[..., np.ndarray]] = None,
               world_config=None, reset_at: Optional[float] = None) -> DirectRun:
    """Run the controller against a :class:`sim_bridge.world.SimWorld` for ``duration`` s.

    ``bumpless_from``: start as the node does after a (re)start, continuous with this joint
    torque (:meth:`ImpactController.start_bumpless`), or with ``bumpless_from(world)`` (e.g.
    the torque the bridge holds the arm with before the first command, as the ROS path
    does); None: the paper's start. ``world_config``: a complete
    :class:`sim_bridge.world.WorldConfig` (then ``world_options`` and ``physics_rate`` are
    not used). ``reset_at``: at the first step from this sim time on, reset the controller
    as the node's ``~/reset`` does (back to the approach phase, a bumpless start from the
    torque the arm receives, here the last command)."""
    from sim_bridge.world import SimWorld, WorldConfig
    opts = dict(robot=config.robot, wall_normal=tuple(config.wall_normal),
                physics_rate_hz=physics_rate)
    opts.update(world_options or {})
    world = SimWorld(world_config or WorldConfig(**opts))
    physics_rate = float(world.config.physics_rate_hz)
    try:
        ctl = ImpactController(config)
        if callable(bumpless_from):
            bumpless_from = bumpless_from(world)
        if bumpless_from is not None:
            ctl.start_bumpless(bumpless_from)
        ratio = int(round(physics_rate / config.control_rate_hz))
        n = ctl.normal
        steps = int(round(duration * config.control_rate_hz))
        rows: Dict[str, list] = {k: [] for k in ('t', 'v', 'f', 'fqp', 'tau', 'pdtau', 'q')}
        status, phase, impacts, detected = [], [], [], []
        for _ in range(steps):
            q, dq = world.state()
            force, _torque = world.contact_wrench()
            if reset_at is not None and world.time >= reset_at - 1e-9:
                ctl.reset()
                ctl.start_bumpless(ctl.last_tau)
                reset_at = None
            out: StepOutput = ctl.step(world.time, q, dq, force)
            rows['t'].append(world.time)
            rows['q'].append(q)
            rows['v'].append(out.normal_velocity)
            rows['f'].append(float(n @ force))
            rows['fqp'].append(float(n @ out.f_qp))
            rows['tau'].append(out.tau)
            rows['pdtau'].append(out.predicted_dtau)
            status.append(out.status)
            phase.append(out.phase)
            if out.impact_detected:
                detected.append(out.t)
            res = world.step(out.tau, ratio)
            impacts.extend(ev.to_dict() for ev in res.new_impacts)
        return DirectRun(t=np.array(rows['t']), normal_velocity=np.array(rows['v']),
                         normal_force=np.array(rows['f']), f_qp_normal=np.array(rows['fqp']),
                         tau=np.array(rows['tau']), predicted_dtau=np.array(rows['pdtau']),
                         status=status, phase=phase, impacts=impacts,
                         wall_distance=world.wall_distance, controller=ctl, detected=detected,
                         world_stats=world.stats_dict(), q=np.array(rows['q']))
    finally:
        world.close()
