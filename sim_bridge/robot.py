# SPDX-License-Identifier: BSD-3-Clause
"""The simulated arm: its URDF with the contact tip appended, loaded into pybullet.

The tip link hangs off ``contact_frame`` by a fixed joint, axes of that frame, placed so that
the front point of its shape along the frame's z axis *is* the contact point
(``contact_offset``): a sphere of ``tip_radius``, or a thin palm box whose front face holds the
point. :func:`load_arm` loads the result and reads the joint table and limits back from
pybullet (the joint order of the whole bridge).
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import xml.etree.ElementTree as ET
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.robots import RobotSpec, prepared_urdf_text

TIP_LINK = 'impact_qp_tip'
TIP_JOINT = 'impact_qp_tip_joint'
TIP_SHAPES = ('sphere', 'palm')


def tip_urdf_text(urdf_text: str, contact_frame: str, contact_offset: Sequence[float],
                  tip: str, tip_radius: float, tip_mass: float,
                  palm_size: Sequence[float]) -> Tuple[str, float]:
    """URDF text with the tip link and its fixed joint appended.

    The tip link's frame is the centre of the tip shape, axes of ``contact_frame``; the contact
    point is at ``(0, 0, front)`` in it. Returns the text and ``front`` [m].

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
    ox, oy, oz = (float(v) for v in contact_offset)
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
    <origin xyz="{ox!r} {oy!r} {oz - front!r}" rpy="0 0 0"/>
  </joint>
"""
    end = urdf_text.rfind('</robot>')
    if end < 0:
        raise ConfigurationError('prepared URDF has no closing </robot> tag')
    return urdf_text[:end] + extra + urdf_text[end:], front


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
    text, front = tip_urdf_text(prepared_urdf_text(spec), spec.contact_frame,
                                spec.contact_offset, tip, tip_radius, tip_mass, palm_size)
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
    """The torque limits [Nm]: the URDF's (infinite where it has none), or ``override``.

    Raises:
        ConfigurationError: the override has the wrong length, a value <= 0, or a value above
            the URDF effort of its joint (an override may only tighten the limits).

    """
    if override is None:
        return np.where(urdf_effort > 0, urdf_effort, np.inf)  # no effort attribute: none
    dof = len(names)
    lim = np.asarray(override, dtype=float).reshape(-1)
    if lim.shape != (dof,) or not np.all(lim > 0):
        raise ConfigurationError(f'effort_limits needs {dof} positive values '
                                 f'({", ".join(names)}), got {list(lim)}')
    # Only tighter than the robot's: the URDF effort caps an override (where the URDF has one;
    # a joint without an effort attribute accepts any positive value).
    looser = (urdf_effort > 0) & (lim > urdf_effort)
    if looser.any():
        i = int(np.argmax(looser))
        raise ConfigurationError(
            f'effort_limits[{i}] ({names[i]}) = {lim[i]:g} Nm is above the URDF limit '
            f"{urdf_effort[i]:g} Nm: an override may only tighten the robot's limits; "
            f'URDF effort: [{", ".join(f"{v:g}" for v in urdf_effort)}]')
    return lim
