# SPDX-License-Identifier: BSD-3-Clause
"""The pybullet backend (the default): Bullet's multibody with constraint contacts.

Settings (docs/sim_bridge.md, "pybullet set-up and calibration"): fixed step, no sub-steps,
contactERP = 0, contactSlop = 0, contact processing threshold ~0, restitution and friction
split between the bodies so that Bullet's product equals the configured value, no damping,
inertia from the URDF, velocity motors off, torque re-applied before every step.
"""

from __future__ import annotations

import math
from typing import Dict, List, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError
from sim_bridge import uncertainty
from sim_bridge.contact import ContactReading, ContactSensor, cross3
from sim_bridge.engines.base import Engine
from sim_bridge.robot import load_arm

# Bullet multiplies the two bodies' coefficients; the wall carries 1.0 so that the tip's (and
# every robot link's) value is the effective one.
WALL_RESTITUTION = 1.0
WALL_FRICTION = 1.0
WALL_HALF_THICKNESS = 0.05


class BulletEngine(Engine):
    """A pybullet client (DIRECT, or GUI with ``config.gui``) holding the arm and the wall."""

    name = 'pybullet'

    def __init__(self, config, spec, dt: float, wall_quat) -> None:
        import pybullet  # imported here so that importing the module stays cheap

        self.p = p = pybullet
        self.config = config
        self.cid = p.connect(p.GUI if config.gui else p.DIRECT)
        if self.cid < 0:
            raise ConfigurationError('pybullet could not connect (GUI needs a display)')
        self._closed = False
        try:
            self._build(spec, dt, wall_quat)
        except Exception:
            self.close()
            raise

    def _build(self, spec, dt: float, wall_quat) -> None:
        p, cid, cfg = self.p, self.cid, self.config
        with uncertainty.urdf_with_com_error(spec, cfg.link_com_error) as loaded:
            arm = load_arm(p, cid, loaded, cfg.tip, cfg.tip_radius, cfg.tip_mass,
                           cfg.palm_size)
        self.robot, self.front = arm.body, arm.front
        self.joint_indices: List[int] = arm.joint_indices
        self.tip_link = arm.tip_link
        self.link_names: Dict[int, str] = arm.link_names
        self.joint_names: List[str] = arm.joint_names
        self.q_min, self.q_max, self.dq_max = arm.q_min, arm.q_max, arm.dq_max
        self.urdf_effort = arm.urdf_effort
        p.setPhysicsEngineParameter(
            fixedTimeStep=dt, numSubSteps=0, numSolverIterations=int(cfg.solver_iterations),
            restitutionVelocityThreshold=float(cfg.restitution_velocity_threshold),
            contactERP=0.0, contactSlop=0.0, deterministicOverlappingPairs=1,
            physicsClientId=cid)
        p.setGravity(*spec.gravity, physicsClientId=cid)
        # Wall: static box whose face (local +x side) has the outward normal n.
        half = [WALL_HALF_THICKNESS, cfg.wall_size / 2.0, cfg.wall_size / 2.0]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.6, 0.6, 0.7, 0.6],
                                     physicsClientId=cid)
        self.wall = p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=shape,
                                      baseVisualShapeIndex=visual, basePosition=[5.0, 0.0, 0.0],
                                      baseOrientation=wall_quat, physicsClientId=cid)
        p.changeDynamics(self.wall, -1, restitution=WALL_RESTITUTION,
                         lateralFriction=WALL_FRICTION, rollingFriction=0.0,
                         spinningFriction=0.0, linearDamping=0.0, angularDamping=0.0,
                         contactProcessingThreshold=float(cfg.contact_processing_threshold),
                         physicsClientId=cid)
        uncertainty.apply_wall_compliance(p, cid, self.wall, cfg.wall_stiffness,
                                          cfg.wall_damping)
        self.sensor = ContactSensor(p, cid, self.robot, self.wall, self.tip_link,
                                    len(self.joint_names))
        self.set_contact_coefficients(cfg.restitution, cfg.friction,
                                      cfg.restitution_velocity_threshold, physics=False)
        # link_mass_scale (masses and inertias together) and the study's separate errors.
        scale = float(cfg.link_mass_scale)
        uncertainty.apply_link_errors(p, cid, self.robot, scale * (1.0 + cfg.link_mass_error),
                                      scale * (1.0 + cfg.link_inertia_error))
        if cfg.wall_collision == 'tip':
            for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
                if link != self.tip_link:
                    p.setCollisionFilterPair(self.robot, self.wall, link, -1, 0,
                                             physicsClientId=cid)
        # Velocity motors off, so torque control acts alone.
        p.setJointMotorControlArray(self.robot, self.joint_indices, p.VELOCITY_CONTROL,
                                    forces=[0.0] * self.dof, physicsClientId=cid)

    # ------------------------------------------------------------------ set-up
    def set_contact_coefficients(self, restitution: float, friction: float,
                                 restitution_velocity_threshold: float,
                                 physics: bool = True) -> None:
        """Give every robot link the values (the wall's are 1.0) and no damping; with
        ``physics`` also the restitution velocity threshold."""
        p, cid, cfg = self.p, self.cid, self.config
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
            p.changeDynamics(
                self.robot, link, restitution=float(restitution) / WALL_RESTITUTION,
                lateralFriction=float(friction) / WALL_FRICTION, rollingFriction=0.0,
                spinningFriction=0.0, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                contactProcessingThreshold=float(cfg.contact_processing_threshold),
                physicsClientId=cid)
        self._restitution = float(restitution)
        self._threshold = float(restitution_velocity_threshold)
        if physics:
            p.setPhysicsEngineParameter(
                restitutionVelocityThreshold=float(restitution_velocity_threshold),
                physicsClientId=cid)

    def restitution_applied(self, normal_velocity: float) -> float:
        """Bullet applies none below restitution_velocity_threshold."""
        return self._restitution if normal_velocity >= self._threshold else 0.0

    def place_wall(self, centre, quat) -> None:
        self.p.resetBasePositionAndOrientation(self.wall, list(centre), tuple(quat),
                                               physicsClientId=self.cid)

    # ------------------------------------------------------------------ state and stepping
    def set_state(self, q, dq) -> None:
        for j, qi, dqi in zip(self.joint_indices, q, dq):
            self.p.resetJointState(self.robot, j, float(qi), float(dqi),
                                   physicsClientId=self.cid)

    def raw_state(self):
        return self.p.getJointStates(self.robot, self.joint_indices, physicsClientId=self.cid)

    @staticmethod
    def convert(raw) -> Tuple[np.ndarray, np.ndarray]:
        arr = np.array([s[:2] for s in raw], dtype=float)
        return arr[:, 0].copy(), arr[:, 1].copy()

    def step(self, forces) -> None:
        p, cid = self.p, self.cid
        p.setJointMotorControlArray(self.robot, self.joint_indices, p.TORQUE_CONTROL,
                                    forces=forces, physicsClientId=cid)
        p.stepSimulation(physicsClientId=cid)

    def contacts(self):
        return self.p.getContactPoints(self.robot, self.wall, physicsClientId=self.cid)

    def read_contacts(self, pts, q, contact_point) -> ContactReading:
        return self.sensor.read(pts, q, contact_point)

    def links_touching(self) -> frozenset:
        return self.sensor.links_touching()

    def tip_touching(self) -> bool:
        return self.sensor.tip_touching()

    # ------------------------------------------------------------------ kinematics, dynamics
    def tip_frame(self):
        pos, orn = self.p.getLinkState(self.robot, self.tip_link, computeForwardKinematics=1,
                                       physicsClientId=self.cid)[4:6]
        return np.array(pos), np.array(self.p.getMatrixFromQuaternion(orn)).reshape(3, 3)

    def tip_state(self):
        """(origin, rotation, linear velocity, angular velocity) of the tip link."""
        st = self.p.getLinkState(self.robot, self.tip_link, computeLinkVelocity=1,
                                 computeForwardKinematics=1, physicsClientId=self.cid)
        R = np.array(self.p.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        return np.array(st[4]), R, st[6], st[7]

    def tip_velocity(self):
        _pos, _R, lin, ang = self.tip_state()
        return np.asarray(lin), np.asarray(ang)

    def contact_point_velocity(self, front: float) -> np.ndarray:
        """Linear velocity of the point ``front`` along the tip's z [m/s]."""
        _pos, R, lin, ang = self.tip_state()
        return np.array(lin) + cross3(ang, front * R[:, 2])

    def jacobian(self, local, q) -> np.ndarray:
        zeros = [0.0] * self.dof
        lin, _ = self.p.calculateJacobian(self.robot, self.tip_link, local.tolist(),
                                          q.tolist(), zeros, zeros, physicsClientId=self.cid)
        return np.array(lin, dtype=float)

    def mass_matrix(self, q) -> np.ndarray:
        return np.array(self.p.calculateMassMatrix(self.robot, q.tolist(),
                                                   physicsClientId=self.cid))

    def inverse_dynamics(self, q, dq, ddq) -> np.ndarray:
        return np.array(self.p.calculateInverseDynamics(
            self.robot, q.tolist(), dq.tolist(), ddq.tolist(), physicsClientId=self.cid))

    def link_distances(self, max_distance: float) -> Dict[int, float]:
        p, cid = self.p, self.cid
        out: Dict[int, float] = {}
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
            if link == self.tip_link:
                continue
            for pt in p.getClosestPoints(self.robot, self.wall, max_distance, link, -1,
                                         physicsClientId=cid):
                out[link] = min(out.get(link, math.inf), float(pt[8]))
        return out

    # ------------------------------------------------------------------ viewers
    def link_poses(self, root: str):
        from sim_bridge.scene import bullet_link_poses
        return bullet_link_poses(self, root)

    def wall_box(self):
        p, cid = self.p, self.cid
        centre, quat = p.getBasePositionAndOrientation(self.wall, physicsClientId=cid)
        shape = p.getCollisionShapeData(self.wall, -1, physicsClientId=cid)[0]
        return np.array(centre), tuple(quat), tuple(float(v) for v in shape[3])

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.p.disconnect(physicsClientId=self.cid)
            except self.p.error:
                pass
