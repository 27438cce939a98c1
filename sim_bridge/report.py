# SPDX-License-Identifier: BSD-3-Clause
"""The bridge's records: the impact log, the status and the exit report, and the report file.

ROS-free; the layouts are documented in ``docs/sim_bridge.md``.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import os
import time
from typing import Any, Callable, Deque, Dict, Mapping, Optional, Sequence

import numpy as np

from sim_bridge.impacts import ImpactEvent


class ImpactLog:
    """Impact records as published, numbered across episodes; the last ``keep`` of them are
    kept for the report (a bridge left running for days must not grow without bound),
    :attr:`total` counts them all."""

    def __init__(self, keep: int) -> None:
        self.records: Deque[dict] = collections.deque(maxlen=keep)
        self.total = 0

    def add(self, event: ImpactEvent, episode: int, joint_names: Sequence[str]) -> dict:
        """The JSON record of ``event`` (kept); returns it."""
        record = event.to_dict()
        record['episode'] = episode
        record['index'] = self.total
        self.total += 1
        record['joint_names'] = list(joint_names)
        self.records.append(record)
        return record

    def report(self) -> Dict[str, Any]:
        """The report's ``impacts`` and ``impacts_left_out_of_report``."""
        return {'impacts': list(self.records),
                'impacts_left_out_of_report': self.total - len(self.records)}


def joint_report(names: Sequence[str], stats: Mapping[str, Any],
                 clipped_per_joint: np.ndarray) -> Dict[str, Any]:
    """The report's per-joint entries (clipping, velocity and position limits) and contacts,
    from the world's statistics."""
    return {
        'clipped_per_joint': {n: int(c) for n, c in zip(names, clipped_per_joint)},
        'max_abs_velocity_over_limit': {n: float(v) for n, v in zip(
            names, stats['max_dq_ratio'])},
        'position_limit_violations': {
            n: {'samples': int(s), 'max_rad': float(m)} for n, s, m in zip(
                names, stats['q_limit_violation_samples'], stats['max_q_limit_violation'])},
        'contact_steps': int(stats['contact_steps']),
        'other_link_contact_steps': int(stats['other_contact_steps']),
    }


def plain_parameters(values: Mapping[str, Any]) -> Dict[str, Any]:
    """Parameter values with arrays as lists (for JSON)."""
    return {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in values.items()}


def write_report(path: str, report: Mapping[str, Any], log: Callable[[str, str], None]) -> None:
    """Write ``report`` as JSON to ``path`` atomically (a temporary file, then a rename);
    ``log(level, message)`` says whether it worked."""
    try:
        tmp = f'{path}.tmp'
        with open(tmp, 'w') as stream:
            json.dump(report, stream, indent=1, allow_nan=False, default=float)
        os.replace(tmp, path)
        log('info', f'report written to {path}')
    except (OSError, ValueError, TypeError) as exc:
        log('error', f'cannot write the report to {path}: {exc}')


@dataclasses.dataclass(eq=False)
class BridgeRecords:
    """The status and the exit report of a bridge, read from its parts when asked.

    The parts: the world, the command ledger and matcher (:mod:`sim_bridge.lockstep`), the
    drive, the outputs (publish counts) and the parameter values; the last ``keep_impacts``
    impact records are kept (:attr:`impacts`). :meth:`start_clock` marks the start of the run
    (wall and sim time) that the real-time factor is measured from, :meth:`stop_clock` its end
    (the loop's last step: the exit's flush and report are not part of the run's wall time).
    """

    world: Any
    ledger: Any
    matcher: Any
    drive: Any
    outputs: Any
    params: Mapping[str, Any]
    keep_impacts: int

    def __post_init__(self) -> None:
        self.impacts = ImpactLog(self.keep_impacts)
        self.start_clock()

    def start_clock(self) -> None:
        self.wall_start = time.monotonic()
        self.wall_end = None
        self.sim_start = self.world.time

    def stop_clock(self) -> None:
        """The run ended now (wall time and real-time factor stop here)."""
        if self.wall_end is None:
            self.wall_end = time.monotonic()

    def sim_elapsed(self) -> float:
        """Sim time since :meth:`start_clock` [s]."""
        return self.world.time - self.sim_start

    def status(self, mode: str, paused: bool, episode: int) -> Dict[str, Any]:
        """Counters and state as a JSON-safe dict (also the body of the report)."""
        world, ledger = self.world, self.ledger
        wall = (time.monotonic() if self.wall_end is None else self.wall_end) - self.wall_start
        sim = self.sim_elapsed()
        return {
            'time_s': world.time, 'mode': mode, 'paused': paused,
            'episode': episode, 'physics_steps': world.steps,
            **{k: int(v) for k, v in ledger.counters.items()},
            'reject_reasons': dict(ledger.reject_reasons),
            'ignore_reasons': dict(ledger.ignore_reasons),
            'command_source': self.matcher.source,
            'last_reject_reason': ledger.last_reject_reason,
            'impact_count': self.impacts.total, 'wall_distance_m': world.wall_distance,
            'wall_time_s': wall, 'real_time_factor': sim / wall if wall > 0 else None,
            'in_contact': world.in_contact,
        }

    def report(self, status: Dict[str, Any], exit_reason: str,
               lockstep_ms: Optional[dict]) -> Dict[str, Any]:
        """The exit report: ``status`` and the run's totals (JSON-safe)."""
        world, outputs = self.world, self.outputs
        report = dict(status)
        report.update({
            'exit_reason': exit_reason,
            'rejected_commands': self.ledger.counters['commands_rejected'],
            'sim_time_s': self.sim_elapsed(),
            'robot': world.spec.name, 'joints': self.drive.joints,
            **joint_report(world.joint_names, world.stats, self.drive.clipped_per_joint),
            'parameters': plain_parameters(self.params),
            **self.impacts.report(),
            'published_after_subscribers_ready': dict(outputs.published),
            'published_before_first_step': dict(outputs.published_phase['before_first_step']),
            'published_after_first_step': dict(outputs.published_phase['after_first_step']),
            'first_step_time_ns': self.drive.start_time_ns,
            'start_state_for': outputs.controller_start,
            'lockstep_ms_per_step': lockstep_ms or {},
        })
        return report
