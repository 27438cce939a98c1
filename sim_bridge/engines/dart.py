# SPDX-License-Identifier: BSD-3-Clause
"""The DART backend (dartpy): the engine of the paper's Section VII, rigid LCP contacts.

The arm: the URDF of :func:`sim_bridge.robot.simulated_urdf_text` (visuals dropped, collision
meshes kept) through ``dart.utils.DartLoader``, welded to the world, joint limits not
enforced, no joint damping, friction or springs; torques through ``setForces`` before every
step. The wall: a welded box skeleton. Restitution and friction live on the collision shape
nodes' DynamicsAspect; DART multiplies the two restitutions and takes the smaller friction,
so the wall carries 1.0 of each and every robot shape the configured c and μ.

DART's contact constraint applies restitution only when the bouncing velocity c·v_n is above
its DART_BOUNCING_VELOCITY_THRESHOLD (compiled in); slower impacts are inelastic. The rebound
is measured (docs/sim_bridge.md, "Engines").
"""

from __future__ import annotations

import math
import re
from typing import Dict, List, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError
from sim_bridge import uncertainty
from sim_bridge.engines.base import PointEngine
from sim_bridge.engines.bullet import WALL_FRICTION, WALL_HALF_THICKNESS, WALL_RESTITUTION
from sim_bridge.robot import TIP_LINK, simulated_urdf_text

# The speed below which DART's contact applies no restitution: its bouncing velocity c·v_n
# must exceed 0.1 m/s (DART_BOUNCING_VELOCITY_THRESHOLD of ContactConstraint.cpp).
BOUNCING_VELOCITY_THRESHOLD = 0.1


def _quat_matrix(quat) -> np.ndarray:
    x, y, z, w = (float(v) for v in quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


class DartEngine(PointEngine):
    """A dartpy world holding the arm skeleton and a welded wall skeleton."""

    name = 'dart'

    def __init__(self, config, spec, dt: float, wall_quat) -> None:
        import dartpy as dart

        self.dart = dart
        self.config = cfg = config
        if cfg.wall_stiffness > 0:
            raise ConfigurationError('wall_stiffness/wall_damping (a compliant wall) are '
                                     'pybullet-only; DART contacts are rigid')
        with uncertainty.urdf_with_com_error(spec, cfg.link_com_error) as loaded:
            text, self.front = simulated_urdf_text(loaded, cfg.tip, cfg.tip_radius,
                                                   cfg.tip_mass, cfg.palm_size)
        text = re.sub(r'<visual\b.*?</visual>', '', text, flags=re.S)
        loader = dart.utils.DartLoader()
        options = loader.getOptions()
        options.mDefaultRootJointType = dart.utils.DartLoader.RootJointType.FIXED
        loader.setOptions(options)
        skel = loader.parseSkeletonString(text, dart.common.Uri(
            f'file://{spec.urdf_path.parent}/'))
        if skel is None:
            raise ConfigurationError(f'DART cannot load {spec.urdf_path}')
        self.skel = skel
        self.world = world = dart.simulation.World()
        world.setTimeStep(dt)
        world.setGravity(np.asarray(spec.gravity, dtype=float))
        world.addSkeleton(skel)
        skel.disableSelfCollisionCheck()
        self.dofs = []
        for j in range(skel.getNumJoints()):
            joint = skel.getJoint(j)
            if joint.getNumDofs() == 0:
                continue
            if joint.getType() not in ('RevoluteJoint', 'PrismaticJoint'):
                raise ConfigurationError(f'joint {joint.getName()!r}: only revolute and '
                                         'prismatic joints are supported')
            joint.setLimitEnforcement(False)
            for k in range(joint.getNumDofs()):
                joint.setDampingCoefficient(k, 0.0)
                joint.setCoulombFriction(k, 0.0)
                joint.setSpringStiffness(k, 0.0)
            self.dofs.append(joint)
        self.joint_names: List[str] = [joint.getName() for joint in self.dofs]
        self._index = np.array([joint.getIndexInSkeleton(0) for joint in self.dofs])
        if len(self._index) != skel.getNumDofs():
            raise ConfigurationError('every degree of freedom must be an actuated joint')
        self.q_min = np.array([j.getPositionLowerLimit(0) for j in self.dofs])
        self.q_max = np.array([j.getPositionUpperLimit(0) for j in self.dofs])
        self.dq_max = np.array([j.getVelocityUpperLimit(0) for j in self.dofs])
        self.dq_max = np.where(np.isfinite(self.dq_max) & (self.dq_max > 0), self.dq_max,
                               np.inf)
        self.urdf_effort = np.array([j.getForceUpperLimit(0) for j in self.dofs])
        self.urdf_effort = np.where(np.isfinite(self.urdf_effort), self.urdf_effort, 0.0)
        for j in self.dofs:     # the world clips to the effort limits; DART must not
            j.setForceLowerLimit(0, -math.inf)
            j.setForceUpperLimit(0, math.inf)
            j.setVelocityLowerLimit(0, -math.inf)
            j.setVelocityUpperLimit(0, math.inf)
        # Links: body node indices, -1 for the URDF root (welded to the world).
        self.bodies = [skel.getBodyNode(i) for i in range(skel.getNumBodyNodes())]
        self.link_names: Dict[int, str] = {-1: self.bodies[0].getName()}
        for i, body in enumerate(self.bodies[1:], start=1):
            self.link_names[i] = body.getName()
        self._link_of = {body.getName(): (i if i > 0 else -1)
                         for i, body in enumerate(self.bodies)}
        self.tip = skel.getBodyNode(TIP_LINK)
        self.tip_link = self._link_of[TIP_LINK]
        scale = float(cfg.link_mass_scale)
        mass_scale = scale * (1.0 + cfg.link_mass_error)
        inertia_scale = scale * (1.0 + cfg.link_inertia_error)
        if mass_scale != 1.0 or inertia_scale != 1.0:
            for body in self.bodies:
                mass = body.getMass()
                if mass > 0:
                    inertia = body.getInertia()
                    moment = np.array(inertia.getMoment()) * inertia_scale
                    inertia.setMass(mass * mass_scale)
                    inertia.setMoment(moment)
                    body.setInertia(inertia)
        self._build_wall(cfg)
        self.set_contact_coefficients(cfg.restitution, cfg.friction,
                                      cfg.restitution_velocity_threshold)
        if cfg.wall_collision == 'tip':
            self._tip_only()
        self.place_wall(np.array([5.0, 0.0, 0.0]), wall_quat)
        self._pts: list = []
        self._gen = np.zeros(self.dof)
        self._scratch = skel.clone()

    def _build_wall(self, cfg) -> None:
        dart = self.dart
        wall = dart.dynamics.Skeleton('impact_qp_wall')
        _joint, body = wall.createWeldJointAndBodyNodePair()
        size = [2 * WALL_HALF_THICKNESS, cfg.wall_size, cfg.wall_size]
        shape = dart.dynamics.BoxShape(np.array(size))
        node = body.createShapeNode(shape)
        node.createCollisionAspect()
        node.createDynamicsAspect()
        node.getDynamicsAspect().setRestitutionCoeff(WALL_RESTITUTION)
        node.getDynamicsAspect().setFrictionCoeff(WALL_FRICTION)
        self.wall_skel, self.wall_body, self._wall_size = wall, body, tuple(size)
        self.world.addSkeleton(wall)

    def _robot_shape_nodes(self):
        for body in self.bodies:
            for node in body.getShapeNodes():
                if node.hasCollisionAspect():
                    yield body, node

    def _tip_only(self) -> None:
        for body, node in self._robot_shape_nodes():
            if body.getName() != TIP_LINK:
                node.removeCollisionAspect()

    # ------------------------------------------------------------------ set-up
    def set_contact_coefficients(self, restitution: float, friction: float,
                                 restitution_velocity_threshold: float) -> None:
        for _body, node in self._robot_shape_nodes():
            if not node.hasDynamicsAspect():
                node.createDynamicsAspect()
            node.getDynamicsAspect().setRestitutionCoeff(float(restitution))
            node.getDynamicsAspect().setFrictionCoeff(float(friction))
        self._restitution = float(restitution)

    def restitution_applied(self, normal_velocity: float) -> float:
        """None when c·v_n is below DART's bouncing-velocity threshold."""
        c = self._restitution
        return c if c * normal_velocity > BOUNCING_VELOCITY_THRESHOLD else 0.0

    def place_wall(self, centre, quat) -> None:
        T = self.dart.math.Isometry3()
        T.set_rotation(_quat_matrix(quat))
        T.set_translation(np.asarray(centre, dtype=float))
        self.wall_skel.getJoint(0).setTransformFromParentBodyNode(T)
        self._pts = []

    # ------------------------------------------------------------------ state and stepping
    def set_state(self, q, dq) -> None:
        self.skel.setPositions(self._index, np.asarray(q, dtype=float))
        self.skel.setVelocities(self._index, np.asarray(dq, dtype=float))
        self._pts = []

    def raw_state(self):
        return self.skel.getPositions(), self.skel.getVelocities()

    def convert(self, raw) -> Tuple[np.ndarray, np.ndarray]:
        return (np.array(raw[0], dtype=float)[self._index],
                np.array(raw[1], dtype=float)[self._index])

    def step(self, forces) -> None:
        skel = self.skel
        tau = np.zeros(skel.getNumDofs())
        tau[self._index] = forces
        skel.setForces(tau)
        self.world.step()
        self._pts = self._read()

    def _read(self) -> list:
        """The contacts of the step just taken with DART's contact forces (the tip's wrench,
        the links touching); their Σ_l J_lᵀ f_l is DART's generalized constraint force of the
        step (its LCP's impulse / dt, exact: with several links at once, summing Jᵀ over the
        reported contact forces misses up to a few %)."""
        contacts = self.world.getLastCollisionResult().getContacts()
        if not contacts:
            self._gen = np.zeros(self.dof)
            return []
        pts = []
        for con in contacts:
            robot_body, sign = self._robot_side(con)
            if robot_body is None:
                continue
            # DART's contact force acts on the first object.
            force = sign * np.array(con.force, dtype=float)
            fn = abs(float(force @ np.array(con.normal, dtype=float)))
            if fn > 0.0:
                pts.append((self._link_of[robot_body], np.array(con.point, dtype=float),
                            force, fn))
        self._gen = np.array(self.skel.getConstraintForces(), dtype=float)[self._index]
        return pts

    def _robot_side(self, con):
        """(robot body name, +1 when the robot is the contact's first object, else -1), or
        (None, 0) for a contact that is not robot-wall."""
        frames = []
        for obj in (con.collisionObject1, con.collisionObject2):
            node = obj.getShapeFrame().asShapeNode()
            frames.append((node.getSkeleton().getName(), node.getBodyNodePtr().getName()))
        if frames[1][0] == 'impact_qp_wall' and frames[0][0] != 'impact_qp_wall':
            return frames[0][1], 1.0
        if frames[0][0] == 'impact_qp_wall' and frames[1][0] != 'impact_qp_wall':
            return frames[1][1], -1.0
        return None, 0.0

    # ------------------------------------------------------------------ kinematics, dynamics
    def _at(self, q, dq=None):
        s = self._scratch
        full = np.zeros(s.getNumDofs())
        full[self._index] = q
        s.setPositions(full)
        vel = np.zeros(s.getNumDofs())
        if dq is not None:
            vel[self._index] = dq
        s.setVelocities(vel)
        return s

    def tip_frame(self):
        T = self.tip.getWorldTransform()
        return np.array(T.translation()), np.array(T.rotation())

    def tip_velocity(self):
        return (np.array(self.tip.getLinearVelocity()),
                np.array(self.tip.getAngularVelocity()))

    def jacobian(self, local, q) -> np.ndarray:
        s = self._at(q)
        J = np.array(s.getLinearJacobian(s.getBodyNode(TIP_LINK),
                                         np.asarray(local, dtype=float)))
        return J[:, self._index]

    def mass_matrix(self, q) -> np.ndarray:
        M = np.array(self._at(q).getMassMatrix())
        return M[np.ix_(self._index, self._index)]

    def inverse_dynamics(self, q, dq, ddq) -> np.ndarray:
        s = self._at(q, dq)
        acc = np.zeros(s.getNumDofs())
        acc[self._index] = ddq
        s.setAccelerations(acc)
        s.clearExternalForces()
        s.computeInverseDynamics(False, False, False)
        return np.array(s.getForces())[self._index]

    def link_distances(self, max_distance: float) -> Dict[int, float]:
        """Penetrating links from DART's collision check (minus the deepest penetration),
        the others from its distance query (FCL's) when closer than ``max_distance``."""
        dart = self.dart
        detector = self.world.getConstraintSolver().getCollisionDetector()
        out: Dict[int, float] = {}
        wall_node = self.wall_body.getShapeNodes()[0]
        for body, node in self._robot_shape_nodes():
            if body.getName() == TIP_LINK:
                continue
            link = self._link_of[body.getName()]
            one, wall = detector.createCollisionGroup(), detector.createCollisionGroup()
            one.addShapeFrame(node)
            wall.addShapeFrame(wall_node)
            result = dart.collision.CollisionResult()
            if one.collide(wall, dart.collision.CollisionOption(), result) and \
                    result.getNumContacts():
                dist = -max(float(c.penetrationDepth) for c in result.getContacts())
            else:
                pair = detector.createCollisionGroup()
                pair.addShapeFrame(node)
                pair.addShapeFrame(wall_node)
                dist = float(pair.distance(dart.collision.DistanceOption(),
                                           dart.collision.DistanceResult()))
            if dist < max_distance:
                out[link] = min(out.get(link, math.inf), dist)
        return out

    # ------------------------------------------------------------------ viewers
    def link_poses(self, root: str):
        from impact_qp.viz.urdf import quaternion_xyzw
        poses = {}
        for body in self.bodies:
            T = body.getWorldTransform()
            poses[body.getName()] = (np.array(T.translation()),
                                     quaternion_xyzw(np.array(T.rotation())))
        return poses

    def wall_box(self):
        T = self.wall_body.getWorldTransform()
        from impact_qp.viz.urdf import quaternion_xyzw
        return (np.array(T.translation()), quaternion_xyzw(np.array(T.rotation())),
                self._wall_size)
