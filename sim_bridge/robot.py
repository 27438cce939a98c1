# SPDX-License-Identifier: BSD-3-Clause
"""The simulated arm: its URDF with the contact tip appended, loaded into pybullet.

The tip link hangs off ``contact_frame`` by a fixed joint, its z axis along ``tool_axis`` (the
direction the tool faces, in that frame), placed so that the front point of its shape along
that axis *is* the contact point (``contact_offset``): a sphere of ``tip_radius``, or a thin
palm box whose front face holds the point. Links without an ``<inertial>`` get an explicit zero
mass (pybullet would give them 1 kg). :func:`load_arm` loads the result and reads the joint
table and limits back from pybullet (the joint order of the whole bridge).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import tempfile
import xml.etree.ElementTree as ET
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.robot_model import limit_with_override, require_limit
from impact_qp.core.robots import RobotSpec, prepared_urdf_text

TIP_LINK = 'impact_qp_tip'
TIP_JOINT = 'impact_qp_tip_joint'
TIP_SHAPES = ('sphere', 'palm')


def _rpy_z_to(axis: Sequence[float]) -> Tuple[float, float, float]:
    """URDF ``rpy`` of the smallest rotation taking +z to the unit vector ``axis``."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a)
    z = np.array([0.0, 0.0, 1.0])
    c = float(z @ a)
    if c > 1.0 - 1e-12:
        return (0.0, 0.0, 0.0)
    if c < -1.0 + 1e-12:
        return (math.pi, 0.0, 0.0)
    k = np.cross(z, a)
    k = k / np.linalg.norm(k)
    rot = pin.AngleAxis(math.acos(max(-1.0, min(1.0, c))), k).matrix()
    return tuple(float(v) for v in pin.rpy.matrixToRpy(rot))


_MASSLESS = ('<inertial><mass value="0"/><origin xyz="0 0 0" rpy="0 0 0"/>'
             '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>')


def _massless_where_no_inertial(urdf_text: str, root: ET.Element) -> str:
    """Give every link without an ``<inertial>`` an explicit zero mass.

    URDF says a link without one has no mass, and Pinocchio reads it so; pybullet gives it
    1 kg and a unit inertia (with a warning on stderr only), so the simulated arm would carry
    a kilogram the controller's model does not have.
    """
    for link in root.findall('link'):
        if link.find('inertial') is not None:
            continue
        name = re.escape(link.get('name', ''))
        urdf_text, count = re.subn(rf'<link\s+name\s*=\s*["\']{name}["\']\s*/>',
                                   f'<link name="{link.get("name")}">{_MASSLESS}</link>',
                                   urdf_text, count=1)
        if not count:
            urdf_text = re.sub(rf'(<link\s+name\s*=\s*["\']{name}["\'][^>]*>)',
                               rf'\g<1>{_MASSLESS}', urdf_text, count=1)
    return urdf_text


def tip_urdf_text(urdf_text: str, contact_frame: str, contact_offset: Sequence[float],
                  tip: str, tip_radius: float, tip_mass: float,
                  palm_size: Sequence[float],
                  tool_axis: Sequence[float] = (0.0, 0.0, 1.0)) -> Tuple[str, float]:
    """URDF text with the tip link and its fixed joint appended.

    The tip link's frame is the centre of the tip shape, its z axis along ``tool_axis`` (in
    ``contact_frame``); the contact point is at ``(0, 0, front)`` in it. Returns the text and
    ``front`` [m].

    Raises:
        ConfigurationError: the contact frame is neither a link nor a joint of the URDF.

    """
    try:
        root = ET.fromstring(urdf_text)
    except ET.ParseError as exc:
        raise ConfigurationError(f'prepared URDF is not valid XML: {exc}') from exc
    links = {el.get('name') for el in root.findall('link')}
    joints = {el.get('name'): el for el in root.findall('joint')}
    if TIP_LINK in links:
        raise ConfigurationError(f'the URDF already has a link named {TIP_LINK!r}')
    if contact_frame in links:
        parent = contact_frame
    elif contact_frame in joints and joints[contact_frame].find('child') is not None:
        # A URDF joint frame coincides with its child link's frame.
        parent = joints[contact_frame].find('child').get('link')
    else:
        raise ConfigurationError(
            f'contact frame {contact_frame!r} is neither a link nor a joint of the URDF; links: '
            f'{", ".join(sorted(n for n in links if n))}')
    axis = np.asarray(tool_axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    if tip == 'sphere':
        front = float(tip_radius)
        geometry = f'<sphere radius="{tip_radius!r}"/>'
        i = 0.4 * tip_mass * tip_radius ** 2
        ixx = iyy = izz = i
    else:
        sx, sy, sz = (float(v) for v in palm_size)
        front = sz / 2.0
        geometry = f'<box size="{sx!r} {sy!r} {sz!r}"/>'
        ixx = tip_mass * (sy ** 2 + sz ** 2) / 12.0
        iyy = tip_mass * (sx ** 2 + sz ** 2) / 12.0
        izz = tip_mass * (sx ** 2 + sy ** 2) / 12.0
    cx, cy, cz = (float(v) for v in np.asarray(contact_offset, dtype=float) - front * axis)
    roll, pitch, yaw = _rpy_z_to(axis)
    extra = f"""
  <link name="{TIP_LINK}">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="{tip_mass!r}"/>
      <inertia ixx="{ixx!r}" ixy="0" ixz="0" iyy="{iyy!r}" iyz="0" izz="{izz!r}"/>
    </inertial>
    <visual><origin xyz="0 0 0" rpy="0 0 0"/><geometry>{geometry}</geometry></visual>
    <collision><origin xyz="0 0 0" rpy="0 0 0"/><geometry>{geometry}</geometry></collision>
  </link>
  <joint name="{TIP_JOINT}" type="fixed">
    <parent link="{parent}"/>
    <child link="{TIP_LINK}"/>
    <origin xyz="{cx!r} {cy!r} {cz!r}" rpy="{roll!r} {pitch!r} {yaw!r}"/>
  </joint>
"""
    urdf_text = _massless_where_no_inertial(urdf_text, root)
    end = urdf_text.rfind('</robot>')
    if end < 0:
        raise ConfigurationError('prepared URDF has no closing </robot> tag')
    return urdf_text[:end] + extra + urdf_text[end:], front


def simulated_urdf_text(spec: RobotSpec, tip: str, tip_radius: float, tip_mass: float,
                        palm_size: Sequence[float]) -> Tuple[str, float]:
    """The URDF the simulator loads for ``spec`` (prepared, tip appended along the tool axis)
    and the tip's ``front``: one function for pybullet and for the viewers' description."""
    return tip_urdf_text(prepared_urdf_text(spec), spec.contact_frame, spec.contact_offset,
                         tip, tip_radius, tip_mass, palm_size, spec.tool_axis)


@dataclasses.dataclass
class LoadedArm:
    """The arm as pybullet loaded it.

    Attributes:
        body: pybullet body id.
        front: distance from the tip link's origin to the contact point along its z [m].
        joint_indices: pybullet indices of the actuated joints, in model order.
        joint_names: their names.
        link_names: pybullet link index -> URDF link name (-1: the base).
        tip_link: pybullet link index of the tip.
        q_min, q_max: position limits [rad] (infinite where the URDF has none).
        dq_max: velocity limits [rad/s] (infinite where the URDF has none).
        urdf_effort: the URDF effort attributes [Nm] (0 where there is none).

    """

    body: int
    front: float
    joint_indices: List[int]
    joint_names: List[str]
    link_names: Dict[int, str]
    tip_link: int
    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    urdf_effort: np.ndarray


def load_arm(bullet, client: int, spec: RobotSpec, tip: str, tip_radius: float,
             tip_mass: float, palm_size: Sequence[float]) -> LoadedArm:
    """Load the robot of ``spec`` with its tip into pybullet client ``client`` (fixed base,
    inertia from the URDF).

    Raises:
        ConfigurationError: the URDF cannot be loaded or has joints other than revolute,
            prismatic and fixed ones.

    """
    p, cid = bullet, client
    text, front = simulated_urdf_text(spec, tip, tip_radius, tip_mass, palm_size)
    tmpdir = tempfile.mkdtemp(prefix='sim_bridge_')
    path = os.path.join(tmpdir, f'{spec.name}_with_tip.urdf')
    try:
        with open(path, 'w') as stream:
            stream.write(text)
        body = p.loadURDF(path, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
                          physicsClientId=cid)
    except p.error as exc:
        raise ConfigurationError(f'pybullet cannot load {spec.urdf_path}: {exc}') from exc
    finally:
        try:
            os.remove(path)
            os.rmdir(tmpdir)
        except OSError:
            pass
    joint_idx: List[int] = []
    names, lower, upper, effort, velocity = [], [], [], [], []
    tip_link = -1
    link_names: Dict[int, str] = {-1: 'base'}
    for j in range(p.getNumJoints(body, physicsClientId=cid)):
        info = p.getJointInfo(body, j, physicsClientId=cid)
        link_names[j] = info[12].decode()
        if info[12].decode() == TIP_LINK:
            tip_link = j
        jtype = info[2]
        if jtype == p.JOINT_FIXED:
            continue
        if jtype not in (p.JOINT_REVOLUTE, p.JOINT_PRISMATIC):
            raise ConfigurationError(f'joint {info[1].decode()!r}: only revolute and '
                                     'prismatic joints are supported')
        joint_idx.append(j)
        names.append(info[1].decode())
        lower.append(info[8])
        upper.append(info[9])
        effort.append(info[10])
        velocity.append(info[11])
    if tip_link < 0:
        raise ConfigurationError('tip link missing after loading the URDF')
    lower_a, upper_a = np.array(lower, float), np.array(upper, float)
    bad = lower_a > upper_a  # pybullet reports (0, -1) for joints without limits
    return LoadedArm(
        body=body, front=front, joint_indices=joint_idx, joint_names=names,
        link_names=link_names, tip_link=tip_link, q_min=np.where(bad, -np.inf, lower_a),
        q_max=np.where(bad, np.inf, upper_a),
        dq_max=np.where(np.array(velocity) > 0, np.array(velocity, float), np.inf),
        urdf_effort=np.array(effort, float))


def effort_limits(override: Optional[Sequence[float]], urdf_effort: np.ndarray,
                  names: Sequence[str]) -> np.ndarray:
    """The torque limits [Nm]: the URDF's, or ``override`` (parameter ``torque_limit``), read
    as the controller reads them (:func:`impact_qp.core.robot_model.limit_with_override`).

    Raises:
        ConfigurationError: the override has the wrong length, a value <= 0 or a value above
            the URDF effort of its joint (an override may only tighten the limits), or a joint
            has no limit at all (URDF effort 0 or missing, and no override).

    """
    limits = limit_with_override('torque_limit', urdf_effort, override, names)
    require_limit('torque_limit', limits, names)
    return limits
