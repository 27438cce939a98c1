# SPDX-License-Identifier: BSD-3-Clause
"""Model errors and imperfect sensing on the simulator's side (the controller keeps its model).

Each error is one bridge parameter (:data:`UNCERTAINTY_PARAMS`, also a :class:`WorldConfig`
field of the same name). Defaults are "no error": a world built with them is the nominal one,
bit for bit. ROS-free; pybullet is only touched through the handles the world passes in.

- Link inertia (:func:`apply_link_errors`, :func:`urdf_with_com_error`): every link's mass,
  rotational inertia and centre-of-mass offset (in its own frame) times ``1 + error``.
- The wall (:func:`tilted_normal`, :func:`apply_wall_compliance`): its face normal tilted
  against the ``wall_normal`` the controller is given; a spring-damper contact instead of a
  rigid one.
- Sensing (:class:`SensorModel`): white noise and a bias on the force the tip sensor reports,
  white noise on the joint positions and velocities. The ground-truth impact records keep the
  exact values.
- Actuation (:class:`CommandDelay`): a command reaches the arm ``k`` control periods late.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import math
import os
import re
import tempfile
import xml.etree.ElementTree as ET
from typing import Any, Callable, Deque, Iterator, Optional, Tuple

import numpy as np

from impact_qp.core.params import ParamSpec, _p

UNCERTAINTY_PARAMS: Tuple[ParamSpec, ...] = (
    _p('link_mass_error', 'double', 0.0, 'relative error of every link mass in the simulator '
       'only: m_sim = (1 + e) m_urdf (0.1 = the controller model is 10 % light)', live=False,
       low=-0.5, high=1.0),
    _p('link_inertia_error', 'double', 0.0, 'relative error of every link rotational inertia '
       'in the simulator only: I_sim = (1 + e) I_urdf', live=False, low=-0.5, high=1.0),
    _p('link_com_error', 'double', 0.0, 'relative error of every link centre-of-mass offset '
       '(in its link frame) in the simulator only: c_sim = (1 + e) c_urdf', live=False,
       low=-1.0, high=1.0),
    _p('wall_tilt_deg', 'double', 0.0, 'angle between the true wall normal and wall_normal '
       '(what the controller is told) [deg]', live=False, low=0.0, high=30.0),
    _p('wall_tilt_azimuth_deg', 'double', 0.0, 'direction of the tilt about wall_normal, from '
       'the world z axis projected on the wall [deg]', live=False, low=-180.0, high=180.0),
    _p('wall_stiffness', 'double', 0.0, 'contact stiffness of the wall [N/m]; 0 = rigid '
       '(Bullet constraint contact)', live=False, low=0.0, high=1e9,
       constraints='> 0 together with wall_damping'),
    _p('wall_damping', 'double', 0.0, 'contact damping of a compliant wall [N s/m]',
       live=False, low=0.0, high=1e7, constraints='> 0 together with wall_stiffness'),
    _p('wrench_noise_std', 'double', 0.0, 'white noise on each axis of the measured force, '
       'per published sample [N]', live=False, low=0.0, high=1000.0),
    _p('wrench_bias', 'double', 0.0, 'bias of the measured force along wall_normal [N]',
       live=False, low=-1000.0, high=1000.0),
    _p('joint_position_noise_std', 'double', 0.0, 'white noise on each published joint '
       'position [rad]', live=False, low=0.0, high=0.1),
    _p('joint_velocity_noise_std', 'double', 0.0, 'white noise on each published joint '
       'velocity [rad/s]', live=False, low=0.0, high=1.0),
    _p('control_delay_steps', 'int', 0, 'a command reaches the arm this many control periods '
       'after the state it answers (the arm holds with gravity compensation until the first '
       'one arrives)', live=False, low=0, high=100),
    _p('noise_seed', 'int', 0, 'seed of the sensor noise', live=False, low=0,
       high=2 ** 31 - 1),
)
UNCERTAINTY_NAMES: Tuple[str, ...] = tuple(spec.name for spec in UNCERTAINTY_PARAMS)
UNCERTAINTY_DEFAULTS = {spec.name: spec.default for spec in UNCERTAINTY_PARAMS}
# The fields of :class:`sim_bridge.world_config.WorldConfig` that hold the errors (its base).
UncertaintyFields = dataclasses.make_dataclass(
    'UncertaintyFields',
    [(spec.name, int if spec.kind == 'int' else float,
      dataclasses.field(default=spec.default)) for spec in UNCERTAINTY_PARAMS])
UncertaintyFields.__doc__ = ('Simulator-side model errors and sensing imperfections '
                             '(defaults: none).')
UncertaintyFields.__module__ = __name__
# The velocity decay time of the hold torque before the first delayed command [s]; also the
# default of the bridge's safe_damping_time_s (sim_bridge.params).
HOLD_DAMPING_TIME_S = 0.2


def check(config: Any) -> None:
    """The checks across the uncertainty fields of a world configuration (raises
    :class:`impact_qp.core.errors.ConfigurationError`)."""
    from impact_qp.core.errors import ConfigurationError
    for spec in UNCERTAINTY_PARAMS:
        value = getattr(config, spec.name)
        if not (isinstance(value, (int, float)) and math.isfinite(value)
                and spec.low <= value <= spec.high):
            raise ConfigurationError(f'{spec.name} must be in [{spec.low:g}, {spec.high:g}], '
                                     f'got {value!r}')
    if (config.wall_stiffness > 0) != (config.wall_damping > 0):
        raise ConfigurationError('wall_stiffness and wall_damping make a compliant wall only '
                                 f'together: got {config.wall_stiffness:g} N/m and '
                                 f'{config.wall_damping:g} N s/m (both 0 = rigid)')


# ------------------------------------------------------------------ the arm's inertia
_XYZ_RE = re.compile(r'\s+')


def scaled_com_urdf_text(text: str, scale: float) -> str:
    """URDF text with every link's ``<inertial><origin xyz>`` multiplied by ``scale``."""
    root = ET.fromstring(text)
    for inertial in root.iter('inertial'):
        origin = inertial.find('origin')
        if origin is None or not origin.get('xyz'):
            continue
        xyz = [float(v) for v in _XYZ_RE.split(origin.get('xyz').strip())]
        origin.set('xyz', ' '.join(repr(scale * v) for v in xyz))
    return ET.tostring(root, encoding='unicode')


@contextlib.contextmanager
def urdf_with_com_error(spec, error: float) -> Iterator[Any]:
    """The robot spec to load: ``spec`` itself without a centre-of-mass error, else a copy
    whose URDF (a temporary file, removed on exit) has every link's CoM offset × (1 + error).

    pybullet cannot move a link's centre of mass after loading, so the error goes into the
    URDF it loads.
    """
    if error == 0.0:
        yield spec
        return
    from impact_qp.core.robots import prepared_urdf_text
    text = scaled_com_urdf_text(prepared_urdf_text(spec), 1.0 + float(error))
    tmpdir = tempfile.mkdtemp(prefix='sim_bridge_com_')
    path = os.path.join(tmpdir, spec.urdf_path.name)
    try:
        with open(path, 'w') as stream:
            stream.write(text)
        from pathlib import Path
        yield dataclasses.replace(spec, urdf_path=Path(path), locked_joints=())
    finally:
        with contextlib.suppress(OSError):
            os.remove(path)
            os.rmdir(tmpdir)


def apply_link_errors(bullet, client: int, body: int, mass_scale: float,
                      inertia_scale: float) -> None:
    """Multiply every link's mass by ``mass_scale`` and its principal inertias by
    ``inertia_scale`` (links without mass are left alone)."""
    if mass_scale == 1.0 and inertia_scale == 1.0:
        return
    for link in range(bullet.getNumJoints(body, physicsClientId=client)):
        info = bullet.getDynamicsInfo(body, link, physicsClientId=client)
        mass, inertia = info[0], info[2]
        if mass > 0:
            bullet.changeDynamics(body, link, mass=mass * mass_scale,
                                  localInertiaDiagonal=[v * inertia_scale for v in inertia],
                                  physicsClientId=client)


# ------------------------------------------------------------------ the wall
def tilted_normal(normal, tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """``normal`` (normalised) tilted by ``tilt_deg`` towards the direction at ``azimuth_deg``
    about it; azimuth 0 is the world z axis projected on the plane normal to ``normal`` (the
    world x axis where ``normal`` is vertical)."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    if tilt_deg == 0.0:
        return n
    ref = np.array([0.0, 0.0, 1.0])
    if abs(n @ ref) > 0.9:
        ref = np.array([1.0, 0.0, 0.0])
    e1 = ref - (ref @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    az = math.radians(azimuth_deg)
    direction = math.cos(az) * e1 + math.sin(az) * e2
    tilt = math.radians(tilt_deg)
    return math.cos(tilt) * n + math.sin(tilt) * direction


def apply_wall_compliance(bullet, client: int, wall: int, stiffness: float,
                          damping: float) -> None:
    """A spring-damper wall (Bullet's contact stiffness and damping) when both are > 0."""
    if stiffness > 0 and damping > 0:
        bullet.changeDynamics(wall, -1, contactStiffness=float(stiffness),
                              contactDamping=float(damping), physicsClientId=client)


# ------------------------------------------------------------------ sensing
class SensorModel:
    """What the sensors report: the true joint state and tip force plus noise and bias.

    One noise draw per physics-step count and channel (joints, wrench), from two independent
    streams of ``noise_seed``: repeated reads of one state give the same values, and the
    values do not depend on which channel is read first.
    """

    def __init__(self, config: Any, normal: np.ndarray, dof: int) -> None:
        self.q_std = float(config.joint_position_noise_std)
        self.dq_std = float(config.joint_velocity_noise_std)
        self.f_std = float(config.wrench_noise_std)
        self.bias = float(config.wrench_bias) * np.asarray(normal, dtype=float)
        self.dof = dof
        joints, wrench = np.random.SeedSequence(int(config.noise_seed)).spawn(2)
        self._rng_joints = np.random.default_rng(joints)
        self._rng_wrench = np.random.default_rng(wrench)
        self._joint_key: Optional[int] = None
        self._joint_noise = (np.zeros(dof), np.zeros(dof))
        self._wrench_key: Optional[int] = None
        self._wrench_noise = np.zeros(3)

    @property
    def joints_exact(self) -> bool:
        return self.q_std == 0.0 and self.dq_std == 0.0

    @property
    def wrench_exact(self) -> bool:
        return self.f_std == 0.0 and not self.bias.any()

    def joint_state(self, key: int, q: np.ndarray,
                    dq: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Measured (q, q̇) of the state after physics step ``key``."""
        if self.joints_exact:
            return q, dq
        if key != self._joint_key:
            self._joint_key = key
            rng = self._rng_joints
            self._joint_noise = (rng.normal(0.0, self.q_std, self.dof) if self.q_std else
                                 np.zeros(self.dof),
                                 rng.normal(0.0, self.dq_std, self.dof) if self.dq_std else
                                 np.zeros(self.dof))
        return q + self._joint_noise[0], dq + self._joint_noise[1]

    def force(self, key: int, force: np.ndarray) -> np.ndarray:
        """Measured tip force of the state after physics step ``key`` [N]."""
        if self.wrench_exact:
            return force
        if key != self._wrench_key:
            self._wrench_key = key
            self._wrench_noise = (self._rng_wrench.normal(0.0, self.f_std, 3) if self.f_std
                                  else np.zeros(3))
        return force + self.bias + self._wrench_noise


# ------------------------------------------------------------------ actuation
class CommandDelay:
    """A delay line of ``steps`` control periods between a torque command and the arm.

    :meth:`push` takes the command of this period and returns the one to apply: the command
    of ``steps`` periods ago or, while the line fills, ``hold`` (a callable torque of the
    state, evaluated every physics step). Commands that are callables themselves (the
    drive's own safe torque) act at once and leave the line alone.
    """

    def __init__(self, steps: int, hold: Callable[[np.ndarray, np.ndarray], np.ndarray]):
        self.steps = int(steps)
        self.hold = hold
        self._line: Deque[np.ndarray] = collections.deque()

    def clear(self) -> None:
        """Forget the commands in flight (a reset)."""
        self._line.clear()

    def push(self, tau):
        if self.steps == 0 or callable(tau):
            return tau
        self._line.append(np.array(tau, dtype=float, copy=True))
        if len(self._line) > self.steps:
            return self._line.popleft()
        return self.hold
