# SPDX-License-Identifier: BSD-3-Clause
"""Reading a bag for the figures: the decoded messages and the series drawn from them.

:func:`read_bag` reads one rosbag2 MCAP bag directory with the ``mcap`` reader and the
``mcap_ros2`` decoder (the message definitions stored in the file; no ROS import) into a
:class:`BagData`; the helpers below extract time series from it (sim time in s, SI units).
"""

import dataclasses
import math
import os
import pathlib
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
import numpy as np
import yaml

from impact_qp.core.errors import ConfigurationError
from impact_qp.status import json_object, StatusRecords

JOINT_STATES_TOPIC = '/joint_states'
WRENCH_TOPIC = '/force_torque_sensor_broadcaster/wrench'
STATUS_TOPIC = '/impact_qp_controller/status'
STEP_STATUS_TOPIC = '/impact_qp_controller/step_status'
IMPACTS_TOPIC = '/sim_bridge/impacts'
TOPICS = (JOINT_STATES_TOPIC, WRENCH_TOPIC, STATUS_TOPIC, STEP_STATUS_TOPIC, IMPACTS_TOPIC)

#: Outward wall normal used when neither the caller nor the status gives one.
DEFAULT_NORMAL = (-1.0, 0.0, 0.0)


@dataclasses.dataclass
class BagData:
    """The series of one bag that the figures need (sim time in s, SI units).

    Attributes:
        joints: joint names, in the controller status order (``/joint_states`` order when no
            full status message exists).
        js_t: stamps of the ``/joint_states`` messages, shape (N,).
        js_effort: applied torque [Nm] per message and joint, shape (N, len(joints)); NaN where
            a message lacks the joint.
        wrench_t: stamps of the wrench messages, shape (M,).
        wrench_force: force on the robot in world axes [N], shape (M, 3).
        status: one record per controller step, shaped like the full JSON status (both status
            topics merged by :class:`impact_qp.status.StatusRecords`).
        status_reduced: status messages skipped (reduced fallback form or unreadable JSON).
        impacts: decoded impact records with a numeric ``t_s``.
        skipped: messages left out per topic: malformed ones, and impact records without
            a numeric ``t_s`` (reduced status messages are counted in ``status_reduced``).
        wall_normal: ``wall_normal`` of the first status message carrying one, or ``None``.
        counts: messages read per topic.
        fallbacks: of the reduced status messages, the controller node's fallback commands
            per reason (``{"status": "fallback:REASON"}``: stale_state from its watchdog,
            bad_state, exception), which are not control steps and so not in the status
            counters' ``fallback_steps`` (the summary's).

    """

    joints: List[str]
    js_t: np.ndarray
    js_effort: np.ndarray
    wrench_t: np.ndarray
    wrench_force: np.ndarray
    status: List[Dict[str, Any]]
    status_reduced: int
    impacts: List[Dict[str, Any]]
    skipped: Dict[str, int]
    wall_normal: Optional[np.ndarray]
    counts: Dict[str, int]
    fallbacks: Dict[str, int] = dataclasses.field(default_factory=dict)


def _mcap_paths(bag_dir: pathlib.Path) -> List[pathlib.Path]:
    """Return the MCAP files of a bag: those named by ``metadata.yaml``, else every ``*.mcap``."""
    if not bag_dir.is_dir():
        raise ConfigurationError(
            f'bag directory {bag_dir} does not exist (expected a rosbag2 directory holding '
            'metadata.yaml and <name>_0.mcap)')
    listed: List[pathlib.Path] = []
    metadata = bag_dir / 'metadata.yaml'
    if metadata.is_file():
        try:
            info = yaml.safe_load(metadata.read_text()) or {}
            names = info['rosbag2_bagfile_information']['relative_file_paths']
            listed = [bag_dir / str(name) for name in names]
        except (OSError, yaml.YAMLError, KeyError, TypeError):
            listed = []
    listed = [path for path in listed if path.is_file() and path.suffix == '.mcap']
    if not listed:
        listed = sorted(path for path in bag_dir.glob('*.mcap') if path.is_file())
    if not listed:
        raise ConfigurationError(f'no .mcap file in bag directory {bag_dir}')
    return listed


def _stamp(msg: Any) -> float:
    stamp = msg.header.stamp
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def _num(value: Any) -> float:
    """Return ``value`` as a float; NaN for ``None``, booleans and anything not a number."""
    if isinstance(value, bool) or value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _vector3(value: Any) -> Optional[np.ndarray]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        return None
    vec = np.array([_num(v) for v in value])
    return vec if np.all(np.isfinite(vec)) else None


def _unit(normal: Sequence[float]) -> np.ndarray:
    try:
        vec = np.asarray(normal, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        vec = np.full(0, math.nan)
    if vec.shape != (3,) or not np.all(np.isfinite(vec)) or np.linalg.norm(vec) < 1e-12:
        raise ConfigurationError(f'normal must be a finite nonzero 3-vector, got {normal!r}')
    return vec / np.linalg.norm(vec)


class _Collector:
    """Accumulate the decoded messages of the four topics the figures use."""

    def __init__(self) -> None:
        self.js_t: List[float] = []
        self.js_rows: List[Dict[str, float]] = []
        self.js_names: List[str] = []
        self.wrench_t: List[float] = []
        self.wrench_force: List[Tuple[float, float, float]] = []
        self.status = StatusRecords()       # both status topics, merged per step
        self.impacts: List[Dict[str, Any]] = []
        self.counts = dict.fromkeys(TOPICS, 0)
        self.skipped = dict.fromkeys(TOPICS, 0)
        self.fallbacks: Dict[str, int] = {}

    def add(self, topic: str, msg: Any) -> None:
        """Take one decoded message; a malformed one is counted in ``skipped``."""
        self.counts[topic] += 1
        try:
            if topic == JOINT_STATES_TOPIC:
                t = _stamp(msg)
                row = {str(name): float(value) for name, value in zip(msg.name, msg.effort)}
                self.js_t.append(t)
                self.js_rows.append(row)
                self.js_names.extend(name for name in row if name not in self.js_names)
            elif topic == WRENCH_TOPIC:
                t = _stamp(msg)
                force = msg.wrench.force
                self.wrench_force.append((float(force.x), float(force.y), float(force.z)))
                self.wrench_t.append(t)
            elif topic == STATUS_TOPIC:
                self.status.add_full(msg.data)   # the reduced fallback form is counted there
                reason = _fallback_reason(msg.data)
                if reason:
                    self.fallbacks[reason] = self.fallbacks.get(reason, 0) + 1
            elif topic == STEP_STATUS_TOPIC:
                before = self.status.malformed_steps
                self.status.add_step(msg)
                self.skipped[topic] += self.status.malformed_steps - before
            else:
                record = json_object(msg.data)
                if record is None or not math.isfinite(_num(record.get('t_s'))):
                    self.skipped[topic] += 1
                else:
                    self.impacts.append(record)
        except (AttributeError, TypeError, ValueError):
            self.skipped[topic] += 1


def _fallback_reason(text: str) -> Optional[str]:
    """REASON of a reduced status ``{"status": "fallback:REASON", ...}`` without a time, else
    None."""
    record = json_object(text)
    if record is None or 't' in record:
        return None
    status = record.get('status')
    if isinstance(status, str) and status.startswith('fallback:'):
        return status[len('fallback:'):] or 'unknown'
    return None


def read_bag(bag_dir: Union[str, os.PathLike]) -> BagData:
    """Read the figure series of a bag directory (no ROS import; definitions from the file).

    :raises ConfigurationError: when the directory or its MCAP file is missing, or the file
        cannot be read (a truncated file: run ``impact_qp bag-recover BAG`` first).
    """
    bag_dir = pathlib.Path(bag_dir)
    acc = _Collector()
    for path in _mcap_paths(bag_dir):
        try:
            with open(path, 'rb') as stream:
                reader = make_reader(stream, decoder_factories=[DecoderFactory()])
                for _, channel, _, msg in reader.iter_decoded_messages(topics=list(TOPICS)):
                    acc.add(channel.topic, msg)
        except Exception as err:  # noqa: B902 - mcap raises many types on damaged files
            raise ConfigurationError(
                f'cannot read {path} ({type(err).__name__}: {err}); if the recorder was '
                f'killed, run "impact_qp bag-recover {bag_dir}" first') from err
    status, js_names, js_rows = acc.status.records(), acc.js_names, acc.js_rows
    joints: List[str] = []
    for record in status:
        if isinstance(record.get('joints'), list) and record['joints']:
            joints = [str(name) for name in record['joints']]
            break
    if not joints:
        joints = js_names
    effort = np.full((len(js_rows), len(joints)), math.nan)
    for row, values in enumerate(js_rows):
        for col, name in enumerate(joints):
            effort[row, col] = values.get(name, math.nan)
    normal = None
    for record in status:
        normal = _vector3(record.get('wall_normal'))
        if normal is not None and np.linalg.norm(normal) > 1e-12:
            normal = normal / np.linalg.norm(normal)
            break
        normal = None
    return BagData(
        joints=joints, js_t=np.array(acc.js_t, dtype=float), js_effort=effort,
        wrench_t=np.array(acc.wrench_t, dtype=float),
        wrench_force=np.array(acc.wrench_force, dtype=float).reshape(-1, 3), status=status,
        status_reduced=acc.status.reduced, impacts=acc.impacts, skipped=acc.skipped,
        wall_normal=normal, counts=acc.counts, fallbacks=acc.fallbacks)


def _status_scalar(data: BagData, key: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return (t, value) over the full status messages that carry ``key``."""
    rows = [(float(rec['t']), _num(rec[key])) for rec in data.status if key in rec]
    arr = np.array(rows, dtype=float).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def _reorder(values: Any, names: Any, joints: Sequence[str]) -> np.ndarray:
    """Return a per-joint list in ``joints`` order (by name when ``names`` is given)."""
    out = np.full(len(joints), math.nan)
    if not isinstance(values, (list, tuple)):
        return out
    if isinstance(names, (list, tuple)) and len(names) == len(values):
        index = {str(name): i for i, name in enumerate(names)}
        for col, name in enumerate(joints):
            if name in index:
                out[col] = _num(values[index[name]])
    elif len(values) == len(joints):
        out[:] = [_num(v) for v in values]
    return out


def _status_vector(data: BagData, key: str) -> Tuple[np.ndarray, np.ndarray]:
    """Return (t, values (N, n)) of a per-joint status list, mapped to ``data.joints``."""
    t, rows = [], []
    for rec in data.status:
        if key in rec:
            t.append(float(rec['t']))
            rows.append(_reorder(rec[key], rec.get('joints'), data.joints))
    values = np.array(rows, dtype=float).reshape(len(rows), len(data.joints))
    return np.array(t, dtype=float), values


def _impact_times(data: BagData) -> np.ndarray:
    return np.array([float(rec['t_s']) for rec in data.impacts], dtype=float)


def _impact_scalar(data: BagData, key: str) -> np.ndarray:
    return np.array([_num(rec.get(key)) for rec in data.impacts], dtype=float)


def resolve_normal(data: BagData, normal: Optional[Sequence[float]] = None) -> np.ndarray:
    """Return the unit wall normal to use: ``normal``, else the status one, else the default.

    :raises ConfigurationError: when ``normal`` is not a finite nonzero 3-vector.
    """
    if normal is not None:
        return _unit(normal)
    if data.wall_normal is not None:
        return data.wall_normal
    return _unit(DEFAULT_NORMAL)
