# SPDX-License-Identifier: BSD-3-Clause
"""Robot descriptions: example-robot-data names or URDF paths, prepared for Pinocchio and pybullet.

The same prepared URDF text feeds the controller's Pinocchio model and the simulator, so the two
differ only where they should (contact). Preparation resolves ``package://`` mesh paths to absolute
paths (pybullet cannot resolve them) and turns the joints a spec locks (the Panda's fingers) into
fixed joints.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import sys
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin

from impact_qp.core.errors import UnknownRobotError

STANDARD_GRAVITY = 9.81
DEFAULT_GRAVITY = (0.0, 0.0, -STANDARD_GRAVITY)
DEFAULT_TOOL_AXIS = (0.0, 0.0, 1.0)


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
        tool_axis: unit vector in ``contact_frame`` along which the tool faces (the direction
            it strikes in); the simulator's tip sits behind the contact point along it.
        gravity: gravity in the world frame [m/s²]. The world of both nodes is the URDF's
            root link.

    """

    name: str
    urdf_path: Path
    contact_frame: str
    contact_offset: Tuple[float, float, float]
    locked_joints: Tuple[str, ...] = ()
    q0: Optional[Tuple[float, ...]] = None
    tool_axis: Tuple[float, float, float] = DEFAULT_TOOL_AXIS
    gravity: Tuple[float, float, float] = DEFAULT_GRAVITY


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
    # The Panda's fingers reach about 1 cm past panda_hand_tcp: the contact point sits 2 cm
    # beyond them, so the tip leads every finger by more than the link clearance margin (5 mm)
    # even when the impact twists the hand. Its q0 points the tool along +x with every joint
    # at least 0.66 rad from its limits (tip at 0.5 m, 0.6 m high): the old planar pose had
    # the wrist 0.05 rad from its limit and the tip at 0.76 m, where a wall 0.25 m further
    # is out of reach, and an impact there drives the wrist into its limit.
    'panda': ('panda_description/urdf/panda.urdf', 'panda_hand_tcp', (0.0, 0.0, 0.03),
              ('panda_finger_joint1', 'panda_finger_joint2'),
              (-0.595, -0.822, 0.602, -2.41, 2.187, 2.935, 0.785)),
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


def vector3(name: str, value: Sequence[float], nonzero: bool = False,
            error: type = UnknownRobotError) -> Tuple[float, ...]:
    """Three finite floats (and not the zero vector if ``nonzero``), or ``error`` naming
    ``name`` (the robot description's vectors here, the simulator's world in
    :class:`sim_bridge.world_config.WorldConfig`)."""
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise error(f'{name} must be 3 numbers, got {value!r}') from exc
    if len(out) != 3 or not all(math.isfinite(v) for v in out):
        raise error(f'{name} must be 3 finite numbers, got {list(out)}')
    if nonzero and math.sqrt(sum(v * v for v in out)) < 1e-9:
        raise error(f'{name} must not be the zero vector')
    return out


def resolve_robot(robot: str, contact_frame: Optional[str] = None,
                  contact_offset: Optional[Sequence[float]] = None,
                  tool_axis: Optional[Sequence[float]] = None,
                  gravity: Optional[Sequence[float]] = None) -> RobotSpec:
    """Turn a registry name or a URDF path into a :class:`RobotSpec`.

    ``contact_frame``, ``contact_offset``, ``tool_axis`` (normalised here) and ``gravity``
    override the registry's values where given (None or empty: the default).

    Raises:
        UnknownRobotError: the name is not registered and no such URDF file exists (the message
            lists the registered names), or a vector is not 3 finite numbers.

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
    if contact_offset is not None and len(contact_offset):
        offset = vector3('contact_offset', contact_offset)
    axis = DEFAULT_TOOL_AXIS
    if tool_axis is not None and len(tool_axis):
        axis = vector3('tool_axis', tool_axis, nonzero=True)
        norm = math.sqrt(sum(v * v for v in axis))
        axis = tuple(v / norm for v in axis)
    g = DEFAULT_GRAVITY
    if gravity is not None and len(gravity):
        g = vector3('gravity', gravity)
    return RobotSpec(name=name, urdf_path=path, contact_frame=frame,
                     contact_offset=tuple(offset), locked_joints=tuple(locked),
                     q0=None if q0 is None else tuple(q0), tool_axis=axis, gravity=g)


@dataclasses.dataclass
class Mount:
    """How the arm's base sits in the world (the URDF's root link).

    Attributes:
        root: the root link (the world of both nodes).
        base: the parent link of the first moving joint.
        joints: the fixed joints from ``root`` to ``base``.
        rotation: orientation of ``base`` in ``root``.

    """

    root: str
    base: str
    joints: List[str]
    rotation: np.ndarray


def urdf_mount(urdf_text: str) -> Optional[Mount]:
    """The fixed chain from the URDF's root link to the first moving joint (None if the URDF
    has no moving joint or cannot be parsed)."""
    try:
        root_el = ET.fromstring(urdf_text)
    except ET.ParseError:
        return None
    parent_of: Dict[str, Tuple[str, str, str, np.ndarray]] = {}
    moving: List[str] = []
    for joint in root_el.findall('joint'):
        parent, child = joint.find('parent'), joint.find('child')
        if parent is None or child is None:
            continue
        origin = joint.find('origin')
        rpy = [0.0, 0.0, 0.0]
        if origin is not None and origin.get('rpy'):
            try:
                rpy = [float(v) for v in origin.get('rpy').split()]
            except ValueError:
                return None
        parent_of[child.get('link')] = (parent.get('link'), joint.get('name'),
                                        joint.get('type', ''),
                                        pin.rpy.rpyToMatrix(np.array(rpy, dtype=float)))
        if joint.get('type') not in ('fixed', None):
            moving.append(parent.get('link'))
    if not moving:
        return None

    def chain(link: str) -> List[str]:
        out = [link]
        while out[-1] in parent_of and len(out) <= len(parent_of) + 1:
            out.append(parent_of[out[-1]][0])
        return out

    # The base: the moving joint's parent closest to the root.
    base = min(moving, key=lambda link: len(chain(link)))
    links = chain(base)
    rotation = np.eye(3)
    joints: List[str] = []
    for link in links[:-1]:
        _, name, kind, rot = parent_of[link]
        if kind != 'fixed':
            break
        rotation = rot @ rotation
        joints.insert(0, name)
    return Mount(root=links[-1], base=base, joints=joints, rotation=rotation)


def mount_warning(spec: RobotSpec, urdf_text: Optional[str] = None) -> Optional[str]:
    """A warning when the arm's base is rotated in the world and gravity does not point
    along the base's −z, with the ``gravity`` value an upright arm needs; None otherwise.

    Both nodes take the URDF's root link as the world and ``gravity`` in it (default −z). A
    URDF written for a y-up simulator rotates its base under a root link, and gravity then
    pulls the arm sideways; nothing fails, the arm just collapses. An arm mounted on a wall or
    a ceiling on purpose is silenced by giving ``gravity`` explicitly along its base's −z
    (or anything else: the warning only fires for the default).
    """
    mount = urdf_mount(urdf_text if urdf_text is not None else spec.urdf_path.read_text())
    if mount is None or np.allclose(mount.rotation, np.eye(3), atol=1e-6):
        return None
    if tuple(spec.gravity) != DEFAULT_GRAVITY:
        return None
    up = mount.rotation[:, 2]
    upright = [round(-STANDARD_GRAVITY * float(v), 4) + 0.0 for v in up]
    via = f' by fixed joint(s) {", ".join(mount.joints)}' if mount.joints else ''
    axis = ', '.join(f'{round(float(v), 3) + 0.0:g}' for v in up)
    return (f'the base link {mount.base!r} is rotated in the world, the root link '
            f'{mount.root!r}{via}: its z axis points along [{axis}] while gravity is '
            f'[0, 0, -9.81] in {mount.root!r}. If the arm stands upright on its base, give '
            f'gravity:={upright}; wall_normal is in {mount.root!r} axes too')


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
