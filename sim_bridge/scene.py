# SPDX-License-Identifier: BSD-3-Clause
"""What a viewer needs of the simulated world, read from the physics engine (no rclpy).

:func:`simulated_urdf` is the URDF the bridge simulates, tip included, with mesh URIs a viewer
resolves (the text ``/robot_description`` carries). :class:`SceneReader` reads one instant:
the pose of every link frame, the wall box, the contact point and the measured force, as an
:class:`impact_qp.viz.markers.SceneState`.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from impact_qp.viz.markers import Pose, SceneState
from impact_qp.viz.urdf import (parse_urdf, quaternion_matrix, quaternion_xyzw, UrdfTree,
                                viewer_urdf)
from sim_bridge.robot import simulated_urdf_text


def simulated_urdf(world) -> str:
    """The URDF text of ``world``'s arm with its tip, as :func:`sim_bridge.robot.load_arm`
    builds it for the engine, mesh paths turned into viewer URIs (``package://`` for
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


def bullet_link_poses(engine, root: str) -> Dict[str, Pose]:
    """World pose of every URDF link frame of a :class:`sim_bridge.engines.bullet.BulletEngine`
    arm, current state (``root`` is the URDF's root link, pybullet's base)."""
    p, cid, body = engine.p, engine.cid, engine.robot
    cache = getattr(engine, '_scene_cache', None)
    if cache is None:
        names = {j: p.getJointInfo(body, j, physicsClientId=cid)[12].decode()
                 for j in range(p.getNumJoints(body, physicsClientId=cid))}
        # The base's pose is that of its inertial frame: the link frame is that composed with
        # the inverse of the inertial frame's local pose.
        info = p.getDynamicsInfo(body, -1, physicsClientId=cid)
        cache = engine._scene_cache = (sorted(names), names, _inverse(info[3], info[4]))
    indices, names, base_inertial_inv = cache
    base = p.getBasePositionAndOrientation(body, physicsClientId=cid)
    poses = {root: _compose((np.array(base[0]), base[1]), base_inertial_inv)}
    states = p.getLinkStates(body, indices, computeForwardKinematics=1, physicsClientId=cid)
    for index, state in zip(indices, states):
        poses[names[index]] = (np.array(state[4]), tuple(state[5]))
    return poses


class SceneReader:
    """Reads :class:`SceneState` snapshots of a :class:`sim_bridge.world.SimWorld`."""

    def __init__(self, world, urdf_text: Optional[str] = None) -> None:
        self.world = world
        self.urdf_text = urdf_text if urdf_text is not None else simulated_urdf(world)
        self.tree: UrdfTree = parse_urdf(self.urdf_text)
        # The engine's link index of each URDF link: -1 is the root link (the fixed base).
        self.link_index: Dict[str, int] = {self.tree.root: -1}
        self.link_index.update({name: index for index, name in world.engine.link_names.items()
                                if index >= 0})

    def link_poses(self) -> Dict[str, Pose]:
        """World pose of every URDF link frame, current state."""
        return self.world.engine.link_poses(self.tree.root)

    def wall(self):
        """(centre, quaternion x y z w, full edge lengths) of the wall box, from the engine."""
        return self.world.engine.wall_box()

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
