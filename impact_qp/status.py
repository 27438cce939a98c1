# SPDX-License-Identifier: BSD-3-Clause
"""The controller's status on two topics, and the one way to read it back (no ROS imports).

- ``/impact_qp_controller/step_status`` (``std_msgs/Float64MultiArray``), every step: what the
  figures and a user need each step (time, approach velocity, impact flag, f_QP, measured
  force, the predicted joint-velocity jump and impulsive torques). One dimension whose label
  names the fields in order, ``name:size`` separated by spaces (:func:`step_label`).
- ``/impact_qp_controller/status`` (``std_msgs/String``, JSON, the full form: every field of
  the step plus the torque, q̈, margins, timings, counters and the parameters the figures
  read), on the first step, whenever a field held between full messages changes (status, QP
  status, phase, a detected impact, a clipped torque, the parameters) and at least every
  ``status_period_s`` of sim time; the reduced form ``{"status": "fallback:...", ...}`` on
  fallbacks.

:class:`StatusRecords` merges both, in any order, into one record per step, shaped like the
full JSON status: a step with a full message gets it; any other step gets its step fields
and the held fields (:data:`HELD_FIELDS`) of the last full message before it, which are
exact since a change of any of them publishes a full message. A bag with the full status at
every step (older bags) reads as before.

A standard type carries the per-step part: its fields are numbers of a length fixed by the
arm, which a labelled Float64MultiArray holds with no loss; a custom message package would need
rosidl code generation at build time, which a pure-Python (ament_python) package cannot run.
"""

from __future__ import annotations

import json
import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

STEP_STATUS_TOPIC_NAME = 'step_status'

# Fields of a full status that stay valid until the next full one (a change publishes one).
HELD_FIELDS = ('formulation', 'task_set', 'joints', 'dtau_bound', 'tau_limit', 'f_desired',
               'wall_normal', 'status', 'qp_status', 'phase', 'impacts_detected',
               'tau_clipped')
# Fields whose change between two steps publishes a full status.
CHANGE_FIELDS = ('status', 'qp_status', 'phase', 'tau_clipped', 'impacts_detected')


def step_fields(n: int) -> List[Tuple[str, int]]:
    """(name, length) of the per-step array for an arm of n joints, in order."""
    return [('t', 1), ('normal_velocity', 1), ('impact_detected', 1), ('f_qp', 3),
            ('f_measured', 3), ('predicted_dq_jump', n), ('predicted_dtau', n)]


def step_label(n: int) -> str:
    """The label of the per-step array's dimension, e.g. ``t:1 normal_velocity:1 ...``."""
    return ' '.join(f'{name}:{size}' for name, size in step_fields(n))


def _parse_label(label: str) -> List[Tuple[str, int]]:
    fields = []
    for item in label.split():
        name, _, size = item.partition(':')
        fields.append((name, int(size)))
    return fields


def decode_step(label: str, data: Sequence[float]) -> Optional[Dict[str, Any]]:
    """The fields of one per-step array (scalars for length 1, lists otherwise), or None if
    the label and the data disagree."""
    try:
        fields = _parse_label(label)
    except ValueError:
        return None
    values = list(data)
    if sum(size for _, size in fields) != len(values) or not fields or fields[0][0] != 't':
        return None
    out: Dict[str, Any] = {}
    start = 0
    for name, size in fields:
        chunk = values[start:start + size]
        start += size
        out[name] = float(chunk[0]) if size == 1 else [float(v) for v in chunk]
    if 'impact_detected' in out:
        out['impact_detected'] = bool(out['impact_detected'])
    return out


def json_object(text: str) -> Optional[Dict[str, Any]]:
    """The JSON object in ``text``, or None (not JSON, or not an object)."""
    try:
        value = json.loads(text)
    except (TypeError, ValueError):
        return None
    return value if isinstance(value, dict) else None


def _time(value: Any) -> float:
    try:
        t = float(value)
    except (TypeError, ValueError):
        return math.nan
    return t


class StatusRecords:
    """Collect both status topics' messages and give one record per controller step."""

    def __init__(self) -> None:
        self._full: List[Dict[str, Any]] = []
        self._steps: List[Dict[str, Any]] = []
        self.reduced = 0          # reduced fallback form or unreadable JSON
        self.malformed_steps = 0

    def add_full(self, text: str) -> None:
        """One ``/impact_qp_controller/status`` message's text."""
        record = json_object(text)
        if record is None or not math.isfinite(_time(record.get('t'))):
            self.reduced += 1
        else:
            self._full.append(record)

    def add_step(self, msg: Any) -> None:
        """One ``step_status`` message (a Float64MultiArray or anything with its fields)."""
        try:
            label = msg.layout.dim[0].label
            record = decode_step(label, msg.data)
        except (AttributeError, IndexError, TypeError, ValueError):
            record = None
        if record is None or not math.isfinite(record['t']):
            self.malformed_steps += 1
        else:
            self._steps.append(record)

    def records(self) -> List[Dict[str, Any]]:
        """Every step's record in time order, shaped like the full JSON status."""
        full = sorted(self._full, key=lambda rec: _time(rec['t']))
        by_time = {_time(rec['t']): rec for rec in full}
        out = list(full)
        times = [_time(rec['t']) for rec in full]
        held_from = 0
        for step in sorted(self._steps, key=lambda rec: rec['t']):
            t = step['t']
            if t in by_time:
                continue                       # the full message of that step says it all
            while held_from + 1 < len(times) and times[held_from + 1] < t:
                held_from += 1
            record: Dict[str, Any] = {}
            if full:
                base = full[held_from]
                record.update((k, base[k]) for k in HELD_FIELDS if k in base)
            record.update(step)
            out.append(record)
        out.sort(key=lambda rec: _time(rec['t']))
        return out


def decode_status_bag(full_texts: Sequence[str], step_msgs: Sequence[Any]) -> List[Dict[str, Any]]:
    """Records of :class:`StatusRecords` from the two topics' messages."""
    acc = StatusRecords()
    for text in full_texts:
        acc.add_full(text)
    for msg in step_msgs:
        acc.add_step(msg)
    return acc.records()
