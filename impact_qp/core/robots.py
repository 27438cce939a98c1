# SPDX-License-Identifier: BSD-3-Clause
"""Robot descriptions: example-robot-data names or URDF paths, prepared for Pinocchio and pybullet.

The same prepared URDF text feeds the controller's Pinocchio model and the simulator, so the two
differ only where they should (contact). Preparation resolves ``package://`` mesh paths to absolute
paths (pybullet cannot resolve them) and turns the joints a spec locks (the Panda's fingers) into
fixed joints.
"""

from __future__ import annotations

import dataclasses
import os
import re
import sys
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple

from impact_qp.core.errors import UnknownRobotError


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """What the package needs to know about one arm beyond its URDF.

    Attributes:
        name: registry name, or the URDF file stem for a path.
        urdf_path: absolute path of the original URDF.
        contact_frame: frame carrying the contact point.
        contact_offset: contact point in ``contact_frame`` [m].
        locked_joints: joints turned into fixed joints (at their zero position).
        q0: default initial configuration of the actuated joints [rad].

    """

    name: str
    urdf_path: Path
    contact_frame: str
    contact_offset: Tuple[float, float, float]
    locked_joints: Tuple[str, ...] = ()
    q0: Optional[Tuple[float, ...]] = None


# Registry of example-robot-data arms. q0 puts the tool axis horizontal, pointing along world +x
# (UR and Panda), so the default wall (outward normal -x) stands in front of the tool.
_REGISTRY: Dict[str, Tuple[str, str, Tuple[float, float, float], Tuple[str, ...],
                           Optional[Tuple[float, ...]]]] = {
    'ur5': ('ur_description/urdf/ur5_robot.urdf', 'tool0', (0.0, 0.0, 0.02), (),
            (0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0)),
    'ur3': ('ur_description/urdf/ur3_robot.urdf', 'tool0', (0.0, 0.0, 0.02), (),
            (0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0)),
    'ur10': ('ur_description/urdf/ur10_robot.urdf', 'tool0', (0.0, 0.0, 0.02), (),
             (0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0)),
    # The Panda's fingers reach about 1 cm past panda_hand_tcp: the contact point sits beyond
    # them so the tip, not a finger, touches first.
    'panda': ('panda_description/urdf/panda.urdf', 'panda_hand_tcp', (0.0, 0.0, 0.015),
              ('panda_finger_joint1', 'panda_finger_joint2'),
              (0.0, 0.3, 0.0, -1.9, 0.0, 3.7, 0.785)),
}


def known_robots() -> Sequence[str]:
    """Names accepted by :func:`resolve_robot`."""
    return sorted(_REGISTRY)


def example_robot_data_root() -> Path:
    """Directory holding ``robots/`` of the installed example-robot-data (cmeel prefix)."""
    candidates = []
    for entry in sys.path:
        candidates.append(Path(entry) / 'cmeel.prefix' / 'share' / 'example-robot-data')
    env_prefix = os.environ.get('CMEEL_PREFIX')
    if env_prefix:
        candidates.insert(0, Path(env_prefix) / 'share' / 'example-robot-data')
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            candidates.append(Path(prefix) / 'share' / 'example-robot-data')
    for cand in candidates:
        if (cand / 'robots').is_dir():
            return cand
    raise UnknownRobotError(
        'example-robot-data is not installed: no cmeel.prefix/share/example-robot-data/robots '
        'on sys.path (pip install example-robot-data)')


def resolve_robot(robot: str, contact_frame: Optional[str] = None,
                  contact_offset: Optional[Sequence[float]] = None) -> RobotSpec:
    """Turn a registry name or a URDF path into a :class:`RobotSpec`.

    Raises:
        UnknownRobotError: the name is not registered and no such URDF file exists; the message
            lists the registered names.

    """
    if robot in _REGISTRY:
        rel, frame, offset, locked, q0 = _REGISTRY[robot]
        path = example_robot_data_root() / 'robots' / rel
        if not path.is_file():
            raise UnknownRobotError(f'robot {robot!r}: URDF {path} is missing from the '
                                    'installed example-robot-data')
        name = robot
    else:
        path = Path(robot).expanduser()
        if path.suffix.lower() != '.urdf' and not path.is_file():
            raise UnknownRobotError(
                f'unknown robot {robot!r}: not one of {", ".join(known_robots())} and not an '
                'existing URDF file')
        if not path.is_file():
            raise UnknownRobotError(f'URDF file not found: {path}')
        frame, offset, locked, q0 = None, (0.0, 0.0, 0.0), (), None
        name = path.stem
        path = path.resolve()
    frame = contact_frame or frame
    if frame is None:
        raise UnknownRobotError(f'robot {robot!r}: a contact frame must be given for a URDF path')
    if contact_offset is not None:
        offset = tuple(float(v) for v in contact_offset)
        if len(offset) != 3:
            raise UnknownRobotError(f'contact_offset must have 3 values, got {len(offset)}')
    return RobotSpec(name=name, urdf_path=path, contact_frame=frame,
                     contact_offset=tuple(offset), locked_joints=tuple(locked),
                     q0=None if q0 is None else tuple(q0))


_PACKAGE_RE = re.compile(r'package://([^/"\']+)/([^"\']*)')


def _resolve_package_uri(match: re.Match, urdf_dir: Path) -> str:
    pkg, rest = match.group(1), match.group(2)
    if pkg == 'example-robot-data':
        try:
            return str(example_robot_data_root() / rest)
        except UnknownRobotError:
            pass
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        cand = Path(prefix) / 'share' / pkg / rest
        if prefix and cand.exists():
            return str(cand)
    # Fall back to a path relative to the URDF's package directory (two levels up is the usual
    # <pkg>/urdf/<file>.urdf layout).
    for base in (urdf_dir.parent, urdf_dir.parent.parent):
        cand = base / rest
        if cand.exists():
            return str(cand)
    return match.group(0)


_FILENAME_RE = re.compile(r'(<mesh\b[^>]*?\bfilename\s*=\s*)(["\'])([^"\']+)(["\'])')


def _absolute_mesh_path(match: re.Match, spec: RobotSpec) -> str:
    """A mesh ``filename`` as an absolute path: ``file://`` stripped, a relative path taken
    from the URDF's own folder (wherever the command runs); a mesh that is not there is an
    error naming it."""
    name = match.group(3)
    if name.startswith('package://'):
        raise UnknownRobotError(f'{spec.urdf_path}: mesh {name!r} not found: no package '
                                f'{name.split("/")[2]!r} on AMENT_PREFIX_PATH and no such file '
                                "beside the URDF's package folder")
    path = Path(name[len('file://'):] if name.startswith('file://') else name)
    if not path.is_absolute():
        path = spec.urdf_path.parent / path
    if not path.is_file():
        raise UnknownRobotError(f'{spec.urdf_path}: mesh {name!r} not found (looked for {path})')
    return f'{match.group(1)}{match.group(2)}{path.resolve()}{match.group(4)}'


def prepared_urdf_text(spec: RobotSpec) -> str:
    """URDF text with ``package://``, ``file://`` and relative mesh paths made absolute and
    the spec's locked joints made fixed."""
    text = spec.urdf_path.read_text()
    urdf_dir = spec.urdf_path.parent
    text = _PACKAGE_RE.sub(lambda m: _resolve_package_uri(m, urdf_dir), text)
    text = _FILENAME_RE.sub(lambda m: _absolute_mesh_path(m, spec), text)
    for joint in spec.locked_joints:
        pattern = re.compile(r'(<joint\s+name="%s"\s+type=")(\w+)(")' % re.escape(joint))
        text, count = pattern.subn(r'\1fixed\3', text)
        if count != 1:
            raise UnknownRobotError(f'locked joint {joint!r} not found in {spec.urdf_path}')
    return text
