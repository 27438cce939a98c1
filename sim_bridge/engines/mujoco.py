# SPDX-License-Identifier: BSD-3-Clause
"""The MuJoCo backend: the same URDF through MuJoCo's compiler, soft constraint contacts.

The arm: the URDF of :func:`sim_bridge.robot.simulated_urdf_text` with its visuals dropped
(MuJoCo's URDF compiler reads STL/OBJ, not the COLLADA visuals; the collision meshes are STL),
every link a body of its own (``fusestatic`` off, so the tip stays one), inertia from the file,
no joint limits, damping, armature or friction loss (pybullet enforces none under torque
control either). Torques go into ``qfrc_applied``; the integrator is semi-implicit Euler at the
physics rate, friction an elliptic cone with μ, no self-collision.

Restitution: MuJoCo has none. A contact is a spring-damper in constraint space,
``a_ref = -b v - k r`` (``solref = (-k, -b)``, impedance ``d`` from ``solimp``), so a
rebound comes from a damping ratio: ζ = -ln c / sqrt(π² + ln² c) gives c for a linear
oscillator. The stiffness sets the contact's duration, :data:`CONTACT_DURATION_S` (half a
period of the damped oscillator), long enough for the 1 kHz step to resolve it. The rebound
this gives is measured (docs/sim_bridge.md, "Engines"), not assumed. As in Bullet, a tip
approaching slower than ``restitution_velocity_threshold`` gets no rebound (a damping that
stops it in one step, :func:`damped_solref`); without that a pressed tip bounces on its
spring forever.
"""

from __future__ import annotations

import math
import re
from typing import Dict, List, Tuple

import numpy as np

from impact_qp.core.errors import ConfigurationError
from sim_bridge import uncertainty
from sim_bridge.engines.base import PointEngine
from sim_bridge.engines.bullet import WALL_HALF_THICKNESS
from sim_bridge.robot import TIP_LINK, simulated_urdf_text

CONTACT_DURATION_S = 0.005     # half a period of the contact oscillator [s]
IMPEDANCE = 0.99               # solimp d (constant over the penetration width)
ROBOT_GROUP, WALL_GROUP = 1, 2  # contype / conaffinity bits: robot-wall only
_COMPILER = ('<mujoco><compiler fusestatic="false" discardvisual="true" '
             'balanceinertia="false" strippath="false" angle="radian"/></mujoco>')


def damping_ratio(restitution: float) -> float:
    """ζ of a linear oscillator whose rebound ratio is ``restitution``."""
    c = min(max(float(restitution), 1e-6), 1.0)
    if c >= 1.0:
        return 0.0
    log_c = math.log(c)
    return -log_c / math.sqrt(math.pi ** 2 + log_c ** 2)


def solref(restitution: float, duration: float = CONTACT_DURATION_S) -> Tuple[float, float]:
    """MuJoCo's direct ``solref = (-k, -b)`` of a contact lasting ``duration`` with the
    rebound ``restitution``: k and b of ``a_ref = -b v - k r`` with the impedance
    :data:`IMPEDANCE` folded in (MuJoCo scales k by d/d_max² and b by 1/d_max)."""
    zeta = damping_ratio(restitution)
    omega_d = math.pi / duration
    omega = omega_d / math.sqrt(1.0 - zeta ** 2)
    d = IMPEDANCE
    # The effective stiffness is d·k/d², the effective damping d·b/d: ω² = k/d, 2ζω = b.
    return -omega ** 2 * d, -2.0 * zeta * omega


def damped_solref(restitution: float, dt: float) -> Tuple[float, float]:
    """A contact without rebound, what one approaching slower than
    restitution_velocity_threshold gets: the damping stops the approach in one physics step
    (b dt = 1; critical damping, b = 2ω, overshoots at 1 kHz: b dt = 1.3 gave a rebound of
    0.28), the stiffness a tenth of :func:`solref`'s so that the penetration of that step
    pushes back little (18 µm → 0.18 mm under 57 N on the UR5)."""
    return 0.1 * solref(restitution)[0], -1.0 / dt


def mujoco_urdf_text(spec, cfg) -> Tuple[str, float]:
    """The simulated URDF for MuJoCo's compiler (no visuals, the compiler options) and the
    tip's ``front``."""
    text, front = simulated_urdf_text(spec, cfg.tip, cfg.tip_radius, cfg.tip_mass,
                                      cfg.palm_size)
    text = re.sub(r'<visual\b.*?</visual>', '', text, flags=re.S)
    end = text.rfind('</robot>')
    return text[:end] + _COMPILER + text[end:], front


class MujocoEngine(PointEngine):
    """A MuJoCo model and data holding the arm and a mocap wall box."""

    name = 'mujoco'
    # An impact lasts about CONTACT_DURATION_S; the window closes when the contact ends.
    min_impact_window_steps = 50

    def __init__(self, config, spec, dt: float, wall_quat) -> None:
        import mujoco

        self.mj = mujoco
        self.config = cfg = config
        if cfg.wall_stiffness > 0:
            raise ConfigurationError('wall_stiffness/wall_damping (a compliant wall) are '
                                     'pybullet-only; MuJoCo contacts are soft already')
        self.dt = dt
        with uncertainty.urdf_with_com_error(spec, cfg.link_com_error) as loaded:
            text, self.front = mujoco_urdf_text(loaded, cfg)
        try:
            ms = mujoco.MjSpec.from_string(text)
        except Exception as exc:   # mujoco raises ValueError with the compiler's message
            raise ConfigurationError(f'MuJoCo cannot load {spec.urdf_path}: {exc}') from exc
        ms.option.timestep = dt
        ms.option.gravity = list(spec.gravity)
        ms.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
        ms.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        wall = ms.worldbody.add_body(name='impact_qp_wall', mocap=True, pos=[5.0, 0.0, 0.0])
        half = [WALL_HALF_THICKNESS, cfg.wall_size / 2.0, cfg.wall_size / 2.0]
        wall.add_geom(name='impact_qp_wall', type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                      contype=WALL_GROUP, conaffinity=ROBOT_GROUP)
        for geom in ms.geoms:
            if geom.name != 'impact_qp_wall':
                geom.contype, geom.conaffinity = ROBOT_GROUP, WALL_GROUP
        try:
            self.model = m = ms.compile()
        except Exception as exc:
            raise ConfigurationError(f'MuJoCo cannot compile {spec.urdf_path}: {exc}') from exc
        m.jnt_limited[:] = 0
        m.dof_damping[:] = 0.0
        m.dof_armature[:] = 0.0
        m.dof_frictionloss[:] = 0.0
        self.data = mujoco.MjData(m)
        self._scratch = mujoco.MjData(m)
        self.wall_geom = m.geom('impact_qp_wall').id
        self._mocap = m.body('impact_qp_wall').mocapid[0]
        self.tip_body = m.body(TIP_LINK).id
        # Links: body ids, -1 for the URDF root (fixed to the world).
        root = m.body(1).name
        self.link_names: Dict[int, str] = {-1: root}
        self._link_of_body = {0: -1, 1: -1}
        for b in range(2, m.nbody):
            if b != m.body('impact_qp_wall').id:
                self.link_names[b] = m.body(b).name
                self._link_of_body[b] = b
        self.tip_link = self.tip_body
        self._robot_geoms = [g for g in range(m.ngeom) if g != self.wall_geom]
        if cfg.wall_collision == 'tip':
            for g in self._robot_geoms:
                if m.geom_bodyid[g] != self.tip_body:
                    m.geom_contype[g] = m.geom_conaffinity[g] = 0
        self.joint_names: List[str] = [m.joint(j).name for j in range(m.njnt)]
        self._qadr = np.array([m.jnt_qposadr[j] for j in range(m.njnt)])
        self._vadr = np.array([m.jnt_dofadr[j] for j in range(m.njnt)])
        if m.nq != m.njnt or m.nv != m.njnt:
            raise ConfigurationError('only revolute and prismatic joints are supported')
        self.q_min, self.q_max, self.dq_max, self.urdf_effort = self._limits(spec)
        scale = float(cfg.link_mass_scale)
        mass_scale = scale * (1.0 + cfg.link_mass_error)
        inertia_scale = scale * (1.0 + cfg.link_inertia_error)
        if mass_scale != 1.0 or inertia_scale != 1.0:
            moving = m.body_mass > 0
            m.body_mass[moving] *= mass_scale
            m.body_inertia[moving] *= inertia_scale
            mujoco.mj_setConst(m, self.data)
        # The tip's geoms take precedence over the wall's in their contacts (MuJoCo uses the
        # higher priority's solref and friction): their solref follows the approach speed.
        self._tip_geoms = [g for g in self._robot_geoms if m.geom_bodyid[g] == self.tip_body]
        m.geom_priority[self._tip_geoms] = 1
        self._normal = np.array([1.0, 0.0, 0.0])
        self._tip_ref = None
        self.set_contact_coefficients(cfg.restitution, cfg.friction,
                                      cfg.restitution_velocity_threshold)
        self.place_wall(np.array([5.0, 0.0, 0.0]), wall_quat)
        self._pts: list = []
        self._gen = np.zeros(self.dof)

    def _limits(self, spec):
        """Position, velocity and effort limits from the URDF (MuJoCo keeps only ranges)."""
        import xml.etree.ElementTree as ET
        from impact_qp.core.robots import prepared_urdf_text
        root = ET.fromstring(prepared_urdf_text(spec))
        joints = {el.get('name'): el for el in root.findall('joint')}
        lo, hi, vel, eff = [], [], [], []
        for name in self.joint_names:
            limit = joints[name].find('limit')
            jtype = joints[name].get('type')
            get = (lambda key: float(limit.get(key, 0.0))) if limit is not None else (
                lambda key: 0.0)
            bounded = jtype != 'continuous' and limit is not None and (
                'lower' in limit.attrib or 'upper' in limit.attrib)
            lo.append(get('lower') if bounded else -np.inf)
            hi.append(get('upper') if bounded else np.inf)
            vel.append(get('velocity') if get('velocity') > 0 else np.inf)
            eff.append(get('effort'))
        return np.array(lo), np.array(hi), np.array(vel), np.array(eff)

    # ------------------------------------------------------------------ set-up
    def set_contact_coefficients(self, restitution: float, friction: float,
                                 restitution_velocity_threshold: float) -> None:
        """Every geom the same solref, solimp and friction (MuJoCo mixes two geoms' values;
        equal ones stay as they are)."""
        m = self.model
        self._restitution = float(restitution)
        self._threshold = float(restitution_velocity_threshold)
        ref = solref(restitution)
        self._refs = (ref, damped_solref(restitution, self.dt))
        self._tip_ref = None
        for g in range(m.ngeom):
            m.geom_solref[g] = ref
            m.geom_solimp[g] = (IMPEDANCE, IMPEDANCE, 0.001, 0.5, 2.0)
            m.geom_friction[g] = (float(friction), 0.0, 0.0)
            m.geom_condim[g] = 3

    def restitution_applied(self, normal_velocity: float) -> float:
        """The configured c from restitution_velocity_threshold up (the tip), none below; the
        realised one is the measured rebound."""
        return self._restitution if normal_velocity >= self._threshold else 0.0

    def place_wall(self, centre, quat) -> None:
        x, y, z, w = (float(v) for v in quat)
        self._normal = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + z * w),
                                 2 * (x * z - y * w)])   # the box's x axis: the face normal
        self.data.mocap_pos[self._mocap] = centre
        self.data.mocap_quat[self._mocap] = (w, x, y, z)
        self.mj.mj_forward(self.model, self.data)
        self._pts = []

    # ------------------------------------------------------------------ state and stepping
    def set_state(self, q, dq) -> None:
        d = self.data
        d.qpos[self._qadr] = q
        d.qvel[self._vadr] = dq
        d.qacc_warmstart[:] = 0.0
        self.mj.mj_forward(self.model, d)
        self._pts = []

    def raw_state(self):
        d = self.data
        return d.qpos[self._qadr], d.qvel[self._vadr]

    def convert(self, raw) -> Tuple[np.ndarray, np.ndarray]:
        return np.array(raw[0], dtype=float), np.array(raw[1], dtype=float)

    def step(self, forces) -> None:
        d = self.data
        if not any(pt[0] == self.tip_link for pt in self._pts):
            self._choose_tip_contact()
        d.qfrc_applied[self._vadr] = forces
        self.mj.mj_step(self.model, d)
        self._pts = self._read()

    def _choose_tip_contact(self) -> None:
        """Before the tip touches: the rebounding contact if it approaches at
        restitution_velocity_threshold or faster, else the critically damped one (kept while
        the contact lasts, like Bullet's threshold)."""
        v_n = float(-self._normal @ self.contact_point_velocity(self.front))
        ref = self._refs[0] if v_n >= self._threshold else self._refs[1]
        if ref != self._tip_ref:
            self._tip_ref = ref
            self.model.geom_solref[self._tip_geoms] = ref

    def contact_point_velocity(self, front: float) -> np.ndarray:
        q, dq = self.raw_state()
        return self.jacobian(np.array([0.0, 0.0, front]), q) @ dq

    def _read(self) -> list:
        """The contacts of the step just taken: forces of its constraint solution at the
        state it started from (MuJoCo's kinematics in ``data`` are still that state's)."""
        mj, m, d = self.mj, self.model, self.data
        if d.ncon == 0:
            self._gen = np.zeros(self.dof)
            return []
        pts = []
        f6 = np.zeros(6)
        gen = np.zeros(self.dof)
        jacp = np.zeros((3, m.nv))
        for i in range(d.ncon):
            con = d.contact[i]
            if con.efc_address < 0:
                continue
            if con.geom1 == self.wall_geom:
                robot_geom, sign = con.geom2, 1.0
            elif con.geom2 == self.wall_geom:
                robot_geom, sign = con.geom1, -1.0
            else:
                continue
            mj.mj_contactForce(m, d, i, f6)
            frame = con.frame.reshape(3, 3)
            # f6 is the force of geom1 on geom2 in the contact frame (normal first).
            force = sign * (frame.T @ f6[:3])
            if f6[0] <= 0.0:
                continue
            body = int(m.geom_bodyid[robot_geom])
            link = self._link_of_body.get(body, -1)
            pos = np.array(con.pos)
            mj.mj_jac(m, d, jacp, None, pos, body)
            gen += jacp[:, self._vadr].T @ force
            pts.append((link, pos, force, float(f6[0])))
        self._gen = gen
        return pts

    def links_touching(self) -> frozenset:
        return frozenset(pt[0] for pt in (self._pts or self._read_now()))

    def _read_now(self) -> list:
        """The contacts of the current state (after a teleport: ``mj_forward``'s)."""
        return self._read() if self.data.ncon else []

    # ------------------------------------------------------------------ kinematics, dynamics
    def _at(self, q, dq=None):
        """The scratch data at (q, q̇), kinematics and velocities computed."""
        s = self._scratch
        s.qpos[self._qadr] = q
        s.qvel[self._vadr] = 0.0 if dq is None else dq
        s.mocap_pos[self._mocap] = (1e3, 1e3, 1e3)     # no contact in the scratch copy
        self.mj.mj_kinematics(self.model, s)
        self.mj.mj_comPos(self.model, s)
        return s

    def tip_frame(self):
        q, _dq = self.raw_state()
        s = self._at(q)
        return np.array(s.xpos[self.tip_body]), np.array(s.xmat[self.tip_body]).reshape(3, 3)

    def tip_velocity(self):
        q, dq = self.raw_state()
        s = self._at(q)
        jacp = np.zeros((3, self.model.nv))
        jacr = np.zeros((3, self.model.nv))
        self.mj.mj_jacBody(self.model, s, jacp, jacr, self.tip_body)
        return jacp[:, self._vadr] @ dq, jacr[:, self._vadr] @ dq

    def jacobian(self, local, q) -> np.ndarray:
        s = self._at(q)
        R = np.array(s.xmat[self.tip_body]).reshape(3, 3)
        point = np.array(s.xpos[self.tip_body]) + R @ np.asarray(local, dtype=float)
        jacp = np.zeros((3, self.model.nv))
        self.mj.mj_jac(self.model, s, jacp, None, point, self.tip_body)
        return jacp[:, self._vadr]

    def mass_matrix(self, q) -> np.ndarray:
        s = self._at(q)
        self.mj.mj_crb(self.model, s)
        M = np.zeros((self.model.nv, self.model.nv))
        self.mj.mj_fullM(self.model, s, M)
        return M[np.ix_(self._vadr, self._vadr)]

    def inverse_dynamics(self, q, dq, ddq) -> np.ndarray:
        s = self._at(q, dq)
        s.qacc[self._vadr] = ddq
        s.qfrc_applied[:] = 0.0
        self.mj.mj_inverse(self.model, s)
        return np.array(s.qfrc_inverse[self._vadr])

    def link_distances(self, max_distance: float) -> Dict[int, float]:
        m, d = self.model, self.data
        self.mj.mj_kinematics(m, d)
        out: Dict[int, float] = {}
        fromto = np.zeros(6)
        for g in self._robot_geoms:
            body = int(m.geom_bodyid[g])
            if body == self.tip_body or m.geom_contype[g] == 0:
                continue
            dist = self.mj.mj_geomDistance(m, d, g, self.wall_geom, max_distance, fromto)
            if dist < max_distance:
                link = self._link_of_body.get(body, -1)
                out[link] = min(out.get(link, math.inf), float(dist))
        return out

    # ------------------------------------------------------------------ viewers
    def link_poses(self, root: str):
        from impact_qp.viz.urdf import quaternion_xyzw
        q, _dq = self.raw_state()
        s = self._at(q)
        poses = {}
        for b in range(1, self.model.nbody):
            name = self.model.body(b).name
            if name == 'impact_qp_wall':
                continue
            R = np.array(s.xmat[b]).reshape(3, 3)
            poses[name] = (np.array(s.xpos[b]), quaternion_xyzw(R))
        return poses

    def wall_box(self):
        w, x, y, z = (float(v) for v in self.data.mocap_quat[self._mocap])
        size = tuple(2.0 * float(v) for v in self.model.geom_size[self.wall_geom])
        return np.array(self.data.mocap_pos[self._mocap]), (x, y, z, w), size
