# SPDX-License-Identifier: BSD-3-Clause
"""A URDF unlike example-robot-data's, as another lab would ship it.

Built from the UR5 of example-robot-data so that the expected behaviour is known, with what the
issue's user met changed:

- the root link ``world`` rotates the base for a y-up simulator (base z along world +y);
- meshes sit beside the URDF and are named by relative paths (``meshes/base.stl``);
- every joint says ``effort="0"`` (no torque limit);
- the tool frame faces +x (``tool0`` turned by -90 deg about its y axis) and has no
  ``<inertial>`` at all.
"""

from __future__ import annotations

import math
import re
import shutil
from pathlib import Path

import numpy as np
import pinocchio as pin

from impact_qp.core.robots import resolve_robot

# The UR5's torque limits (the URDF of the lab says 0) and its registry start configuration.
UR5_TORQUE = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
UR5_Q0 = [0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0]
Y_UP_GRAVITY = [0.0, -9.81, 0.0]
TOOL_FRAME = 'tool0'
TOOL_AXIS = [1.0, 0.0, 0.0]
CONTACT_OFFSET = [0.02, 0.0, 0.0]


def _rpy_text(rotation: np.ndarray) -> str:
    return ' '.join(repr(float(v)) for v in pin.rpy.matrixToRpy(rotation))


def write_foreign_ur5(folder: Path) -> Path:
    """Write ``folder/lab_arm.urdf`` and ``folder/meshes/``; return the URDF path."""
    spec = resolve_robot('ur5')
    text = spec.urdf_path.read_text()
    mesh_dir = folder / 'meshes'
    mesh_dir.mkdir(parents=True, exist_ok=True)
    mesh_root = spec.urdf_path.parents[2]        # .../robots (package://example-robot-data/robots)

    def relative_mesh(match: re.Match) -> str:
        source = mesh_root / match.group(2)
        target = mesh_dir / f'{source.parent.name}_{source.name}'
        shutil.copyfile(source, target)
        return f'{match.group(1)}meshes/{target.name}"'

    text = re.sub(r'(filename=")package://example-robot-data/robots/([^"]+)"', relative_mesh,
                  text)
    text = re.sub(r'effort="[^"]*"', 'effort="0"', text)
    # y-up world: the base's z axis along the root's +y.
    up = _rpy_text(pin.rpy.rpyToMatrix(-math.pi / 2, 0.0, 0.0))
    text = re.sub(r'(<joint name="world_joint" type="fixed">\s*<parent link="world"/>\s*'
                  r'<child link="base_link"/>\s*<origin rpy=")[^"]*"', rf'\g<1>{up}"', text)
    # The tool faces +x of tool0: tool0 turned so that its x axis is the old z axis.
    turned = pin.rpy.rpyToMatrix(-1.57079632679, 0.0, 0.0) @ pin.rpy.rpyToMatrix(
        0.0, -math.pi / 2, 0.0)
    text = text.replace('<origin rpy="-1.57079632679 0 0" xyz="0 0.0823 0"/>\n'
                        '    <parent link="wrist_3_link"/>',
                        f'<origin rpy="{_rpy_text(turned)}" xyz="0 0.0823 0"/>\n'
                        '    <parent link="wrist_3_link"/>')
    text = re.sub(r'<link name="tool0">.*?</link>', '<link name="tool0"/>', text,
                  flags=re.S)
    path = folder / 'lab_arm.urdf'
    path.write_text(text)
    return path
