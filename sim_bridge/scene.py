# SPDX-License-Identifier: BSD-3-Clause
"""What a viewer needs of the simulated world, read from pybullet (no rclpy).

:func:`simulated_urdf` is the URDF the bridge simulates, tip included, with mesh URIs a viewer
resolves (the text ``/robot_description`` carries). :class:`SceneReader` reads one instant:
the pose of every link frame, the wall box, the contact point and the measured force, as an
:class:`impact_qp.viz.markers.SceneState`.
"""

from __future__ import annotations

from typing import Dict, List, Optional

import numpy as np

from impact_qp.viz.markers import Pose, SceneState
from impact_qp.viz.urdf import (parse_urdf, quaternion_matrix, quaternion_xyzw, UrdfTree,
                                viewer_urdf)
from sim_bridge.robot import simulated_urdf_text


def simulated_urdf(world) -> str:
    """The URDF text of ``world``'s arm with its tip, as :func:`sim_bridge.robot.load_arm`
    builds it for pybullet, mesh paths turned into viewer URIs (``package://`` for
    example-robot-data, ``file://`` otherwise)."""
    cfg = world.config
    text, _front = simulated_urdf_text(world.spec, cfg.tip, cfg.tip_radius, cfg.tip_mass,
                                       cfg.palm_size)
    return viewer_urdf(text)


def _inverse(position, quat) -> Pose:
    R = quaternion_matrix(quat).T
    return -R @ np.asarray(position, float), quaternion_xyzw(R)


def _compose(a: Pose, b: Pose) -> Pose:
    Ra = quaternion_matrix(a[1])
    return (np.asarray(a[0], float) + Ra @ np.asarray(b[0], float),
            quaternion_xyzw(Ra @ quaternion_matrix(b[1])))


class SceneReader:
    """Reads :class:`SceneState` snapshots of a :class:`sim_bridge.world.SimWorld`."""

    def __init__(self, world, urdf_text: Optional[str] = None) -> None:
        self.world = world
        self.urdf_text = urdf_text if urdf_text is not None else simulated_urdf(world)
        self.tree: UrdfTree = parse_urdf(self.urdf_text)
        p, cid, body = world._p, world._cid, world.robot
        self._p, self._cid, self._body = p, cid, body
        # pybullet link index of each URDF link: -1 is the root link (pybullet's base).
        self.link_index: Dict[str, int] = {self.tree.root: -1}
        for j in range(p.getNumJoints(body, physicsClientId=cid)):
            self.link_index[p.getJointInfo(body, j, physicsClientId=cid)[12].decode()] = j
        self._indices: List[int] = sorted(i for i in self.link_index.values() if i >= 0)
        self._names = {i: n for n, i in self.link_index.items()}
        # The base's pose is that of its inertial frame: the link frame is that composed with
        # the inverse of the inertial frame's local pose.
        info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
        self._base_inertial_inv = _inverse(info[3], info[4])

    def link_poses(self) -> Dict[str, Pose]:
        """World pose of every URDF link frame, current state."""
        p, cid, body = self._p, self._cid, self._body
        base = p.getBasePositionAndOrientation(body, physicsClientId=cid)
        poses = {self.tree.root: _compose((np.array(base[0]), base[1]),
                                          self._base_inertial_inv)}
        states = p.getLinkStates(body, self._indices, computeForwardKinematics=1,
                                 physicsClientId=cid)
        for index, state in zip(self._indices, states):
            poses[self._names[index]] = (np.array(state[4]), tuple(state[5]))
        return poses

    def wall(self):
        """(centre, quaternion x y z w, full edge lengths) of the wall box, from pybullet."""
        p, cid, wall = self._p, self._cid, self.world.wall
        centre, quat = p.getBasePositionAndOrientation(wall, physicsClientId=cid)
        shape = p.getCollisionShapeData(wall, -1, physicsClientId=cid)[0]
        return np.array(centre), tuple(quat), tuple(float(v) for v in shape[3])

    def state(self, predicted_impulse: Optional[np.ndarray] = None) -> SceneState:
        """The scene now (force: the wall's on the tip, averaged over the last control step,
        as the bridge publishes it)."""
        world = self.world
        centre, quat, size = self.wall()
        force, _torque = world.contact_wrench()
        return SceneState(
            time_ns=int(world.time_ns), link_poses=self.link_poses(), wall_center=centre,
            wall_quat=quat, wall_size=size, contact_point=world.contact_point(),
            force=force, in_contact=world.in_contact, normal=world.n,
            normal_velocity=world.normal_velocity(), predicted_impulse=predicted_impulse)
