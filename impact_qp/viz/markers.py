# SPDX-License-Identifier: BSD-3-Clause
"""The markers of one instant of the simulated scene (``visualization_msgs/MarkerArray``).

Namespaces (``ns``), every marker in the ``world`` frame (= the robot's base frame):

=====================  =============================================================
``wall``               a cube at the wall's true pose and size (the simulator's view;
                       the controller never gets it)
``contact_point``      a sphere at the contact point: yellow, red while touching
``contact_force``      an arrow from the contact point along the measured force of the
                       wall on the tip, ``force_scale`` m per N (deleted below 0.5 N)
``predicted_impulse``  an arrow from the contact point along the controller's predicted
                       impulse F̄ δt (:func:`predicted_impulsive_force`), ``impulse_scale``
                       m per N s, drawn only while the controller is in its approach phase
``label``              a text: sim time, measured normal force, normal velocity (and the
                       predicted impulse while there is one)
``links``              one mesh (or primitive) per visual of every link, at its pose, so a
                       viewer shows the arm without TF
=====================  =============================================================

Built from plain arrays (:class:`SceneState`), no rclpy, no pybullet: the bridge fills it
from pybullet (``sim_bridge/scene.py``), a test from anywhere.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin

from impact_qp.viz.urdf import quaternion_matrix, quaternion_xyzw, Visual

FRAME = 'world'
MARKERS_TOPIC = '/impact_qp/markers'
FORCE_DRAW_MIN_N = 0.5
IMPULSE_DRAW_MIN_NS = 1e-3
NS_WALL, NS_POINT, NS_FORCE, NS_IMPULSE, NS_LABEL, NS_LINKS = (
    'wall', 'contact_point', 'contact_force', 'predicted_impulse', 'label', 'links')
_GREY = (0.75, 0.75, 0.78, 1.0)

Pose = Tuple[np.ndarray, Tuple[float, float, float, float]]   # position, quaternion xyzw


@dataclasses.dataclass
class SceneState:
    """One instant of the simulated scene, world frame, SI units.

    Attributes:
        time_ns: sim time [ns].
        link_poses: URDF link name -> (position, quaternion x y z w) of the link frame.
        wall_center, wall_quat, wall_size: the wall box: centre, orientation (its local x
            axis is the outward normal) and full edge lengths (thickness, width, height) [m].
        contact_point: the contact point [m].
        force: force of the wall on the tip [N].
        in_contact: the tip touches the wall.
        normal: the wall's outward unit normal.
        normal_velocity: approach velocity v_n = -nᵀṗ of the contact point [m/s].
        predicted_impulse: the controller's predicted impulse on the tip [N s], or None.

    """

    time_ns: int
    link_poses: Dict[str, Pose]
    wall_center: np.ndarray
    wall_quat: Tuple[float, float, float, float]
    wall_size: Tuple[float, float, float]
    contact_point: np.ndarray
    force: np.ndarray
    in_contact: bool
    normal: np.ndarray
    normal_velocity: float = 0.0
    predicted_impulse: Optional[np.ndarray] = None


def visual_pose(link_pose: Pose, visual: Visual) -> Pose:
    """World pose of a visual: the link frame composed with the visual's origin."""
    position, quat = link_pose
    R = quaternion_matrix(quat)
    return (np.asarray(position, float) + R @ np.asarray(visual.xyz, float),
            quaternion_xyzw(R @ pin.rpy.rpyToMatrix(np.array(visual.rpy, dtype=float))))


def predicted_impulsive_force(status: Dict[str, Any], joint_names: Sequence[str],
                              jacobian: np.ndarray) -> Optional[np.ndarray]:
    """The controller's predicted impulsive force [N] from its status message, or None.

    The status gives the predicted impulsive joint torque Δτ = M δq̇ / δt of the jump
    prediction (22); it is Jᵀ F̄ for the average impulsive force F̄ at the contact point,
    so F̄ = (Jᵀ)⁺ Δτ with the contact Jacobian ``jacobian`` (3 × dof, ``joint_names``
    order). None outside the approach phase, in a fallback, or when the status lacks a
    joint.
    """
    if status.get('phase') != 'approach' or not str(status.get('status', '')).startswith('ok'):
        return None
    names, dtau = status.get('joints'), status.get('predicted_dtau')
    if not names or not dtau or len(names) != len(dtau):
        return None
    by_name = dict(zip(names, dtau))
    try:
        tau = np.array([float(by_name[name]) for name in joint_names])
    except (KeyError, TypeError, ValueError):
        return None
    if not np.all(np.isfinite(tau)):
        return None
    force, *_ = np.linalg.lstsq(np.asarray(jacobian, float).T, tau, rcond=None)
    return force


def _color(msg_color, rgba: Sequence[float]) -> None:
    msg_color.r, msg_color.g, msg_color.b, msg_color.a = (float(v) for v in rgba)


def _pose(msg_pose, position: Sequence[float], quat: Sequence[float]) -> None:
    msg_pose.position.x, msg_pose.position.y, msg_pose.position.z = (float(v) for v in position)
    (msg_pose.orientation.x, msg_pose.orientation.y, msg_pose.orientation.z,
     msg_pose.orientation.w) = (float(v) for v in quat)


def _scale(msg_scale, size: Sequence[float]) -> None:
    msg_scale.x, msg_scale.y, msg_scale.z = (float(v) for v in size)


class MarkerBuilder:
    """MarkerArray messages of a scene; the link visuals are set up once.

    ``visuals`` are those of the robot description the viewer gets (mesh URIs as
    :func:`impact_qp.viz.urdf.viewer_uri` writes them).
    """

    def __init__(self, visuals: Sequence[Visual], force_scale: float = 0.005,
                 impulse_scale: float = 0.1, frame: str = FRAME) -> None:
        from visualization_msgs.msg import Marker
        self._Marker = Marker
        self.visuals = list(visuals)
        self.force_scale = float(force_scale)
        self.impulse_scale = float(impulse_scale)
        self.frame = frame

    def _marker(self, ns: str, kind: int, stamp, marker_id: int = 0):
        m = self._Marker()
        m.header.frame_id = self.frame
        m.header.stamp = stamp
        m.ns, m.id, m.type, m.action = ns, marker_id, kind, self._Marker.ADD
        m.pose.orientation.w = 1.0
        return m

    def _arrow(self, ns: str, stamp, start: np.ndarray, vector: Optional[np.ndarray],
               scale: float, smallest: float, rgba: Sequence[float]):
        from geometry_msgs.msg import Point
        m = self._marker(ns, self._Marker.ARROW, stamp)
        if vector is None or not np.all(np.isfinite(vector)) or \
                np.linalg.norm(vector) < smallest:
            m.action = self._Marker.DELETE
            return m
        end = np.asarray(start, float) + scale * np.asarray(vector, float)
        m.points = [Point(x=float(a), y=float(b), z=float(c)) for a, b, c in (start, end)]
        _scale(m.scale, (0.012, 0.024, 0.03))
        _color(m.color, rgba)
        return m

    def markers(self, scene: SceneState) -> List[Any]:
        """The markers of ``scene`` (Marker messages, in a fixed order)."""
        from builtin_interfaces.msg import Time
        M = self._Marker
        stamp = Time(sec=int(scene.time_ns // 1_000_000_000),
                     nanosec=int(scene.time_ns % 1_000_000_000))
        out = []
        wall = self._marker(NS_WALL, M.CUBE, stamp)
        _pose(wall.pose, scene.wall_center, scene.wall_quat)
        _scale(wall.scale, scene.wall_size)
        _color(wall.color, (0.55, 0.6, 0.72, 0.45))
        out.append(wall)
        point = self._marker(NS_POINT, M.SPHERE, stamp)
        _pose(point.pose, scene.contact_point, (0, 0, 0, 1))
        _scale(point.scale, (0.025, 0.025, 0.025))
        _color(point.color, (1.0, 0.1, 0.1, 1.0) if scene.in_contact else (1.0, 0.85, 0.0, 1.0))
        out.append(point)
        out.append(self._arrow(NS_FORCE, stamp, scene.contact_point, scene.force,
                               self.force_scale, FORCE_DRAW_MIN_N, (0.9, 0.1, 0.1, 1.0)))
        out.append(self._arrow(NS_IMPULSE, stamp, scene.contact_point, scene.predicted_impulse,
                               self.impulse_scale, IMPULSE_DRAW_MIN_NS, (1.0, 0.55, 0.0, 0.9)))
        label = self._marker(NS_LABEL, M.TEXT_VIEW_FACING, stamp)
        f_n = float(np.dot(scene.normal, scene.force))
        label.text = (f't = {scene.time_ns * 1e-9:.3f} s   f_n = {f_n:.1f} N   '
                      f'v_n = {scene.normal_velocity:.3f} m/s')
        if scene.predicted_impulse is not None:
            impulse = float(np.linalg.norm(scene.predicted_impulse))
            label.text += f'   predicted impulse {impulse:.2f} N s'
        _pose(label.pose, np.asarray(scene.contact_point, float) + (0.0, 0.0, 0.15),
              (0, 0, 0, 1))
        label.scale.z = 0.04
        _color(label.color, (1.0, 1.0, 1.0, 1.0))
        out.append(label)
        out.extend(self.link_markers(scene, stamp))
        return out

    def link_markers(self, scene: SceneState, stamp) -> List[Any]:
        M = self._Marker
        kinds = {'mesh': M.MESH_RESOURCE, 'box': M.CUBE, 'sphere': M.SPHERE,
                 'cylinder': M.CYLINDER}
        out = []
        for index, visual in enumerate(self.visuals):
            pose = scene.link_poses.get(visual.link)
            if pose is None:
                continue
            m = self._marker(NS_LINKS, kinds[visual.kind], stamp, index)
            _pose(m.pose, *visual_pose(pose, visual))
            _scale(m.scale, visual.size)
            if visual.kind == 'mesh':
                m.mesh_resource = visual.mesh
                # Without a URDF colour a COLLADA mesh shows its own materials (RViz tints a
                # mesh with any colour other than 0 0 0 0).
                if visual.rgba is None and visual.mesh.lower().endswith('.dae'):
                    m.mesh_use_embedded_materials = True
                else:
                    _color(m.color, visual.rgba or _GREY)
            else:
                _color(m.color, visual.rgba or _GREY)
            out.append(m)
        return out

    def marker_array(self, scene: SceneState):
        from visualization_msgs.msg import MarkerArray
        return MarkerArray(markers=self.markers(scene))
