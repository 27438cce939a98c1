# SPDX-License-Identifier: BSD-3-Clause
"""The physics engine behind :class:`sim_bridge.world.SimWorld`: what a backend provides.

A backend loads the arm (the URDF of :func:`sim_bridge.robot.simulated_urdf_text`, tip
included, fixed base, inertia from the file), builds the wall, takes torques, steps, and
reports the state, the contacts of every robot link with the wall and their forces, and the
kinematics and dynamics of its own model (M, the contact Jacobian, RNEA) that the impact
records use. Everything else of the world (the wall placement, the impact tracker, the sensor
model, the command delay, the statistics) is engine-independent and lives in
:mod:`sim_bridge.world`.

Link indices are the backend's own integers, -1 the root link (the fixed base); the backend's
``link_names`` maps them to URDF link names and ``tip_link`` is the tip's.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from impact_qp.viz.markers import Pose
from sim_bridge.contact import (CONTACT_FORCE_EPS, NO_LINKS, ContactReading, cross3,
                                tip_reading)

# (link index, point on the robot [m], force of the wall on the robot [N], both world axes,
# normal force [N]): one contact point of a physics step, as the generic reader takes it.
ContactPoint = Tuple[int, np.ndarray, np.ndarray, float]


class Engine:
    """Base of the backends (:mod:`sim_bridge.engines`); the methods a world calls.

    Attributes set by a backend's constructor: ``front`` (tip origin to contact point along
    the tip's z [m]), ``joint_names``, ``link_names``, ``tip_link``, ``q_min``, ``q_max``,
    ``dq_max``, ``urdf_effort``.
    """

    name = 'base'
    # Physics steps an impact may last in this engine (a soft contact lasts several): the
    # world's impact window is at least this long.
    min_impact_window_steps = 1

    @property
    def dof(self) -> int:
        """Number of actuated joints."""
        return len(self.joint_names)

    # ------------------------------------------------------------------ set-up
    def set_contact_coefficients(self, restitution: float, friction: float,
                                 restitution_velocity_threshold: float) -> None:
        """Give robot-wall contacts the effective restitution and friction."""
        raise NotImplementedError

    def restitution_applied(self, normal_velocity: float) -> float:
        """The restitution this engine applies to an impact at ``normal_velocity`` [m/s]."""
        raise NotImplementedError

    def place_wall(self, centre: np.ndarray, quat: Sequence[float]) -> None:
        """Put the wall box's centre at ``centre``, orientation ``quat`` (x, y, z, w)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ state and stepping
    def set_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Teleport the actuated joints."""
        raise NotImplementedError

    def raw_state(self):
        """The joint state in the engine's own form (converted by :meth:`convert`)."""
        raise NotImplementedError

    def convert(self, raw) -> Tuple[np.ndarray, np.ndarray]:
        """(q, q̇) of a :meth:`raw_state` value (new arrays)."""
        raise NotImplementedError

    def step(self, forces: List[float]) -> None:
        """Apply the joint torques ``forces`` [Nm] and take one physics step."""
        raise NotImplementedError

    def contacts(self):
        """The robot-wall contacts of the last physics step (falsy when there are none)."""
        raise NotImplementedError

    def read_contacts(self, pts, q, contact_point) -> ContactReading:
        """The wall's action on the robot from :meth:`contacts` ``pts`` (see
        :meth:`sim_bridge.contact.ContactSensor.read` for ``q`` and ``contact_point``)."""
        raise NotImplementedError

    def links_touching(self) -> frozenset:
        """Links pressing on the wall now."""
        raise NotImplementedError

    def tip_touching(self) -> bool:
        """The tip presses on the wall now."""
        return self.tip_link in self.links_touching()

    # ------------------------------------------------------------------ kinematics, dynamics
    def tip_frame(self) -> Tuple[np.ndarray, np.ndarray]:
        """(origin, rotation matrix) of the tip link in the world, current state."""
        raise NotImplementedError

    def tip_velocity(self) -> Tuple[np.ndarray, np.ndarray]:
        """(linear velocity of the tip link's origin, angular velocity), world axes."""
        raise NotImplementedError

    def contact_point_velocity(self, front: float) -> np.ndarray:
        """Linear velocity of the point ``front`` along the tip's z, world axes [m/s]."""
        _pos, R = self.tip_frame()
        lin, ang = self.tip_velocity()
        return lin + cross3(ang, front * R[:, 2])

    def jacobian(self, local: np.ndarray, q: np.ndarray) -> np.ndarray:
        """World-aligned translation Jacobian (3×dof) of the point ``local`` of the tip link
        at joint positions q."""
        raise NotImplementedError

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia M(q) of the engine's model [kg m²]."""
        raise NotImplementedError

    def inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """τ = M q̈ + h(q, q̇) of the engine's model [Nm]."""
        raise NotImplementedError

    def link_distances(self, max_distance: float) -> Dict[int, float]:
        """Smallest signed distance of each robot link but the tip to the wall [m], for the
        links closer than ``max_distance`` (negative: penetrating)."""
        raise NotImplementedError

    # ------------------------------------------------------------------ viewers
    def link_poses(self, root: str) -> Dict[str, Pose]:
        """World pose of every URDF link frame (``root`` is the URDF's root link)."""
        raise NotImplementedError

    def wall_box(self) -> Tuple[np.ndarray, Tuple[float, ...], Tuple[float, ...]]:
        """(centre, quaternion x y z w, full edge lengths) of the wall box."""
        raise NotImplementedError

    def close(self) -> None:
        """Release the engine (idempotent)."""


class PointEngine(Engine):
    """A backend that turns each step's contacts into :data:`ContactPoint` rows itself
    (``_pts``) with their Σ_l J_lᵀ f_l (``_gen``), read by :func:`read_points`."""

    _pts: list = []
    _gen: Optional[np.ndarray] = None

    def contacts(self):
        return self._pts

    def read_contacts(self, pts, q, contact_point) -> ContactReading:
        gen = None if self._gen is None else self._gen.copy()
        return read_points(pts, self.tip_link, self.dof, gen, contact_point)

    def links_touching(self) -> frozenset:
        return frozenset(pt[0] for pt in self._pts)


def read_points(points: Sequence[ContactPoint], tip_link: int, dof: int,
                generalized: Optional[np.ndarray], contact_point) -> ContactReading:
    """A :class:`ContactReading` from engine-neutral contact points.

    ``generalized`` is Σ_l J_lᵀ f_l of the points (the engine computes it with its own
    Jacobians at the state the forces acted in); ``contact_point()`` is the tip's contact
    point, the torque's reference.
    """
    gen = np.zeros(dof) if generalized is None else generalized
    links = set()
    tip_pts = []
    other = False
    for link, pos, f, fn in points:
        if fn <= CONTACT_FORCE_EPS:
            continue
        links.add(link)
        if link == tip_link:
            tip_pts.append((pos, f, fn))
        else:
            other = True
    if not tip_pts:
        return ContactReading(np.zeros(3), np.zeros(3), None, other,
                              frozenset(links) if links else NO_LINKS, gen)
    return tip_reading(tip_pts, contact_point(), other, frozenset(links), gen)
