# SPDX-License-Identifier: BSD-3-Clause
"""Contact sensing: what the wall does to the robot in one physics step (pybullet's points;
the other engines' readings come through :func:`sim_bridge.engines.base.read_points`).

The wrench is the wall's action on the tip (a force/torque sensor between the tool and the
tip), world axes, torque about the contact point. Contacts of other robot links act on the arm
and are counted (and summed into the generalised force) but are not part of the wrench.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

# A contact counts as "in contact" once its normal force is above this [N].
CONTACT_FORCE_EPS = 1e-9
NO_LINKS = frozenset()


def cross3(a, b) -> np.ndarray:
    """3-D cross product (np.cross costs ~20 µs per call; this ~2 µs)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array((a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0))


def tip_reading(tip_pts, p_c: np.ndarray, other: bool, links: frozenset,
                gen: np.ndarray) -> 'ContactReading':
    """The reading of a step with tip contact: ``tip_pts`` are (position, force, normal force)
    of the tip's points, ``p_c`` the contact point (the torque's reference)."""
    force = np.zeros(3)
    torque = np.zeros(3)
    weight = 0.0
    point = np.zeros(3)
    for pos, f, fn in tip_pts:
        force += f
        torque += cross3(pos - p_c, f)
        point += fn * pos
        weight += fn
    return ContactReading(force, torque, point / weight, other, links, gen)


class ContactReading(NamedTuple):
    """The wall's action on the robot in one physics step.

    Attributes:
        force: force on the tip [N] (world axes).
        torque: its torque about the contact point [Nm].
        point: force-weighted tip contact position [m] (None without tip contact).
        other: some robot link other than the tip touches.
        links: the links touching (the engine's link indices, tip included).
        generalized: Σ_l J_lᵀ f_l over every robot contact point [N m per joint].

    """

    force: np.ndarray
    torque: np.ndarray
    point: Optional[np.ndarray]
    other: bool
    links: frozenset
    generalized: np.ndarray


@dataclasses.dataclass(frozen=True)
class ContactSensor:
    """Reads the contact points between ``robot`` and ``wall`` (body ids) of the pybullet
    module ``bullet``, client ``client``; ``tip_link`` is the tip's link index, ``dof`` the
    number of actuated joints."""

    bullet: Any
    client: int
    robot: int
    wall: int
    tip_link: int
    dof: int

    def points(self):
        """pybullet's contact points between the robot and the wall (last physics step)."""
        return self.bullet.getContactPoints(self.robot, self.wall, physicsClientId=self.client)

    def links_touching(self) -> frozenset:
        """Links pressing on the wall now."""
        return frozenset(pt[3] for pt in self.points() if pt[9] > CONTACT_FORCE_EPS)

    def tip_touching(self) -> bool:
        """The tip presses on the wall now."""
        pts = self.bullet.getContactPoints(self.robot, self.wall, self.tip_link, -1,
                                           physicsClientId=self.client)
        return any(pt[9] > CONTACT_FORCE_EPS for pt in pts)

    def read(self, pts, q: Callable[[], np.ndarray],
             contact_point: Callable[[], np.ndarray]) -> ContactReading:
        """The wall's action on the robot from the contact points ``pts`` of a physics step.

        ``q()`` gives the joint positions after the step (for the link Jacobians) and
        ``contact_point()`` the tip's contact point (the torque's reference), both asked only
        when needed.
        """
        force = np.zeros(3)
        torque = np.zeros(3)
        gen = np.zeros(self.dof)
        if not pts:
            return ContactReading(force, torque, None, False, NO_LINKS, gen)
        other = False
        tip_pts = []
        links = set()
        per_link: Dict[int, List[Tuple[np.ndarray, np.ndarray]]] = {}
        for pt in pts:
            if pt[9] <= CONTACT_FORCE_EPS:
                continue
            link = pt[3]
            # contactNormalOnB points from the wall (B) towards the robot (A); the friction
            # directions are the ones Bullet applies to A with the reported magnitudes.
            f = (pt[9] * np.asarray(pt[7]) + pt[10] * np.asarray(pt[11])
                 + pt[12] * np.asarray(pt[13]))
            links.add(link)
            per_link.setdefault(link, []).append((np.asarray(pt[5]), f))
            if link != self.tip_link:
                other = True
                continue
            tip_pts.append((np.asarray(pt[6]), f, pt[9]))
        for link, forces in per_link.items():
            gen += self.generalized_force(link, forces, q())
        if not tip_pts:
            return ContactReading(force, torque, None, other, frozenset(links), gen)
        return tip_reading(tip_pts, contact_point(), other, frozenset(links), gen)

    def generalized_force(self, link: int, forces, q: np.ndarray) -> np.ndarray:
        """Σ Jᵀ f for world forces f at world points p on one link at joint positions q: with
        the Jacobians of the link's centre of mass, Jᵀ f = J_vᵀ f + J_ωᵀ ((p − c) × f)
        [N m per joint]."""
        if link < 0:
            return np.zeros(self.dof)       # the fixed base transmits nothing to the joints
        p, cid = self.bullet, self.client
        com = np.asarray(p.getLinkState(self.robot, link, physicsClientId=cid)[0])
        zeros = [0.0] * self.dof
        lin, ang = p.calculateJacobian(self.robot, link, [0.0, 0.0, 0.0], q.tolist(),
                                       zeros, zeros, physicsClientId=cid)
        f_sum = np.zeros(3)
        m_sum = np.zeros(3)
        for pos, f in forces:
            f_sum += f
            m_sum += cross3(pos - com, f)
        return np.asarray(lin).T @ f_sum + np.asarray(ang).T @ m_sum
