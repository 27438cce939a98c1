# SPDX-License-Identifier: BSD-3-Clause
"""Rigid-body terms of the arm from Pinocchio, one update per control step.

Frames: every Jacobian here is ``pin.LOCAL_WORLD_ALIGNED`` (origin at the contact point, axes of
the world frame), named at each call. Units: SI (m, rad, s, N, Nm).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Sequence

import numpy as np
import pinocchio as pin

from impact_qp.core.errors import ConfigurationError, InputError, UnknownFrameError
from impact_qp.core.jit import all_finite, kernel
from impact_qp.core.robots import RobotSpec, prepared_urdf_text, resolve_robot

CONTACT_FRAME_NAME = 'impact_qp_contact'


@dataclasses.dataclass
class JointLimits:
    """Joint limits of the actuated joints (arrays of length n)."""

    q_min: np.ndarray
    q_max: np.ndarray
    dq_max: np.ndarray
    tau_max: np.ndarray
    # A lower torque bound other than −tau_max (a one-step window, see
    # ImpactController.start_bumpless); None: the symmetric limit.
    tau_lower: Optional[np.ndarray] = None
    # [lower; upper] per kind, with the arrays they were stacked from (see bounds()).
    _pairs: dict = dataclasses.field(default_factory=dict, init=False, repr=False,
                                     compare=False)

    def bounds(self, kind: str) -> np.ndarray:
        """[lower; upper] limits of ``kind`` ('position', 'velocity', 'torque') as one
        read-only 2 × n array, stacked again only when a limit array is replaced (limits are
        replaced, never written in place)."""
        if kind == 'position':
            lo, hi = self.q_min, self.q_max
        elif kind == 'velocity':
            lo, hi = None, self.dq_max
        else:
            lo, hi = self.tau_lower, self.tau_max
        cached = self._pairs.get(kind)
        if cached is not None and cached[0] is lo and cached[1] is hi:
            return cached[2]
        pair = np.array([-hi if lo is None else lo, hi], dtype=float)
        pair.setflags(write=False)
        self._pairs[kind] = (lo, hi, pair)
        return pair

    @property
    def dq_min(self) -> np.ndarray:
        return -self.dq_max

    @property
    def tau_min(self) -> np.ndarray:
        return -self.tau_max if self.tau_lower is None else self.tau_lower

    def torque_window(self, center: np.ndarray, half_width: np.ndarray) -> 'JointLimits':
        """These limits with the torque box narrowed to center ± half_width (never wider
        than the limits, never empty: center is clipped into them first)."""
        c = np.clip(np.asarray(center, dtype=float), self.tau_min, self.tau_max)
        return dataclasses.replace(self, tau_max=np.minimum(self.tau_max, c + half_width),
                                   tau_lower=np.maximum(self.tau_min, c - half_width))


LIMIT_UNITS = {'torque_limit': 'Nm', 'velocity_limit': 'rad/s', 'position_limit_lower': 'rad',
               'position_limit_upper': 'rad'}


def _known(ref: np.ndarray, name: str) -> np.ndarray:
    """Where the URDF gives the limit ``name`` (0 or missing torque/velocity: none)."""
    finite = np.isfinite(ref) & (np.abs(ref) < 1e300)
    return finite if name.startswith('position') else finite & (ref > 0)


def limit_with_override(name: str, urdf: np.ndarray, override: Optional[Sequence[float]],
                        joints: Sequence[str]) -> np.ndarray:
    """One limit vector: the URDF's, or ``override`` (the controller's and the simulator's
    rule alike).

    ``name`` is the parameter: torque_limit, velocity_limit, position_limit_lower or
    position_limit_upper. An override may only tighten a limit the URDF gives; where the URDF
    has none (0, missing or infinite) any value is accepted. Raises ConfigurationError naming
    the parameter, the joint, the value and the URDF's limits.
    """
    ref = np.asarray(urdf, dtype=float)
    if override is None or len(override) == 0:
        return ref.copy()
    arr = np.asarray(override, dtype=float).reshape(-1)
    unit = LIMIT_UNITS[name]
    if arr.shape != ref.shape:
        raise ConfigurationError(
            f'{name} needs {ref.size} values ({", ".join(joints)}) or none (= URDF), got '
            f'{arr.size}: {list(override)}')
    if not np.all(np.isfinite(arr)):
        raise ConfigurationError(f'{name} must be finite, got {arr.tolist()}')
    if not name.startswith('position') and np.any(arr <= 0):
        raise ConfigurationError(f'{name} values must be > 0 {unit}, got {arr.tolist()}')
    if name == 'position_limit_lower':
        looser = _known(ref, name) & (arr < ref)
    else:
        looser = _known(ref, name) & (arr > ref)
    if looser.any():
        i = int(np.argmax(looser))
        bound = 'below' if name == 'position_limit_lower' else 'above'
        raise ConfigurationError(
            f'{name}[{i}] ({joints[i]}) = {arr[i]:g} {unit} is {bound} the URDF '
            f"limit {ref[i]:g} {unit}: an override may only tighten the robot's "
            f'limits; URDF {name}: [{", ".join(f"{v:g}" for v in ref)}]')
    return arr


def require_limit(name: str, values: np.ndarray, joints: Sequence[str]) -> None:
    """Raise ConfigurationError naming the joints without a usable ``name`` (torque_limit or
    velocity_limit) and the parameter that gives it."""
    bad = [j for j, v in zip(joints, values) if not (0 < v < 1e300)]
    if bad:
        raise ConfigurationError(
            f'no {name.replace("_", " ")} in the URDF for joint(s) {", ".join(bad)}: '
            f'give {name} ({len(joints)} values, {LIMIT_UNITS[name]}, joints '
            f'{", ".join(joints)})')


@dataclasses.dataclass
class DynamicsState:
    """Terms evaluated at one (q, q̇); read-only for everything downstream.

    Attributes:
        q, dq: joint position [rad] and velocity [rad/s].
        M: joint-space inertia (symmetric, n×n) [kg m²].
        M_inv: its inverse.
        N: Coriolis, centrifugal and gravity torques N(q, q̇) of (1) [Nm].
        g: gravity torques alone [Nm].
        p: contact point position in the world [m].
        R: orientation of the contact frame in the world.
        J: contact-point translation Jacobian, 3×n, LOCAL_WORLD_ALIGNED [m/rad].
        J_ang: contact-frame angular Jacobian, 3×n, LOCAL_WORLD_ALIGNED.
        dJ_dq: J̇ q̇ of the contact point (classical acceleration with q̈ = 0) [m/s²].
        dJ_ang_dq: J̇_ang q̇ [rad/s²].
        v: contact-point linear velocity J q̇ [m/s].
        omega: contact-frame angular velocity [rad/s].

    """

    q: np.ndarray
    dq: np.ndarray
    M: np.ndarray
    M_inv: np.ndarray
    N: np.ndarray
    g: np.ndarray
    p: np.ndarray
    R: np.ndarray
    J: np.ndarray
    J_ang: np.ndarray
    dJ_dq: np.ndarray
    dJ_ang_dq: np.ndarray
    v: np.ndarray
    omega: np.ndarray

    @property
    def M_eq(self) -> np.ndarray:
        """Equivalent mass at the contact point, eq. (6)."""
        from impact_qp.core.impact_model import equivalent_mass_eq6
        return equivalent_mass_eq6(self.J, self.M_inv)


class RobotModel:
    """Pinocchio model of one arm with a contact point (frame + offset).

    ``model`` is immutable after construction; ``data`` is the workspace of :meth:`update`.
    """

    def __init__(self, spec: RobotSpec, *, q_min: Optional[Sequence[float]] = None,
                 q_max: Optional[Sequence[float]] = None,
                 dq_max: Optional[Sequence[float]] = None,
                 tau_max: Optional[Sequence[float]] = None) -> None:
        self.spec = spec
        try:
            self.model = pin.buildModelFromXML(prepared_urdf_text(spec))
        except (RuntimeError, ValueError) as exc:
            raise ConfigurationError(f'cannot build a model from {spec.urdf_path}: {exc}') from exc
        # The world is the URDF's root link; gravity in it is the spec's (default −z).
        self.model.gravity = pin.Motion(np.array(spec.gravity, dtype=float), np.zeros(3))
        if self.model.nq != self.model.nv:
            raise ConfigurationError(f'{spec.urdf_path}: only revolute/prismatic arms are '
                                     f'supported (nq={self.model.nq}, nv={self.model.nv})')
        if not self.model.existFrame(spec.contact_frame):
            frames = sorted({f.name for f in self.model.frames})
            raise UnknownFrameError(
                f'contact frame {spec.contact_frame!r} does not exist in {spec.urdf_path.name}; '
                f'frames: {", ".join(frames)}')
        parent = self.model.frames[self.model.getFrameId(spec.contact_frame)]
        placement = parent.placement * pin.SE3(np.eye(3), np.array(spec.contact_offset))
        self.contact_frame_id = self.model.addFrame(
            pin.Frame(CONTACT_FRAME_NAME, parent.parentJoint, self.model.getFrameId(
                spec.contact_frame), placement, pin.FrameType.OP_FRAME))
        self.data = self.model.createData()
        self.n = self.model.nv
        # The contact frame's joint, its placement in it, and the velocity columns of the
        # joints that move it (what getFrameJacobian takes of the joint Jacobians).
        frame = self.model.frames[self.contact_frame_id]
        self._frame_joint = frame.parentJoint
        self._frame_placement = np.array(frame.placement.homogeneous)
        self._frame_mask = np.zeros(self.n)
        for k in self.model.supports[frame.parentJoint]:
            if k > 0:
                joint = self.model.joints[k]
                self._frame_mask[joint.idx_v:joint.idx_v + joint.nv] = 1.0
        self.joint_names = [self.model.names[i] for i in range(1, self.model.njoints)]
        self.limits = JointLimits(
            q_min=self._override('q_min', q_min, self.model.lowerPositionLimit),
            q_max=self._override('q_max', q_max, self.model.upperPositionLimit),
            dq_max=self._override('dq_max', dq_max, self.model.velocityLimit),
            tau_max=self._override('tau_max', tau_max, self.model.effortLimit))
        if np.any(self.limits.q_min >= self.limits.q_max):
            raise ConfigurationError('q_min must be below q_max for every joint')
        # Overrides must be positive; a URDF without a limit (0, missing) is left for the
        # caller to fill (ImpactController names the joint and the parameter to set).
        for key, value in (('dq_max', dq_max), ('tau_max', tau_max)):
            if value is not None and len(value) and np.any(getattr(self.limits, key) <= 0):
                raise ConfigurationError(f'{key} override must be positive, got '
                                         f'{getattr(self.limits, key).tolist()}')

    def missing_limits(self) -> dict:
        """Joints without a usable |q̇| or |τ| limit in these limits: {'dq_max': [names], ...}."""
        out = {}
        for key in ('dq_max', 'tau_max'):
            values = getattr(self.limits, key)
            bad = [j for j, v in zip(self.joint_names, values) if not (0 < v < 1e300)]
            if bad:
                out[key] = bad
        return out

    @classmethod
    def from_name(cls, robot: str = 'ur5', contact_frame: Optional[str] = None,
                  contact_offset: Optional[Sequence[float]] = None,
                  tool_axis: Optional[Sequence[float]] = None,
                  gravity: Optional[Sequence[float]] = None, **limits) -> 'RobotModel':
        """Build from an example-robot-data name or a URDF path (see :func:`resolve_robot`)."""
        return cls(resolve_robot(robot, contact_frame, contact_offset, tool_axis, gravity),
                   **limits)

    def _override(self, name: str, value, default: np.ndarray) -> np.ndarray:
        if value is None or len(value) == 0:
            return np.array(default, dtype=float).copy()
        arr = np.asarray(value, dtype=float)
        if arr.shape != (self.n,):
            raise ConfigurationError(f'{name} override needs {self.n} values '
                                     f'({", ".join(self.joint_names)}), got {arr.size}')
        if not np.all(np.isfinite(arr)):
            raise ConfigurationError(f'{name} override must be finite, got {arr.tolist()}')
        return arr

    def set_limits(self, **values) -> None:
        """Override limits at run time (validated like the constructor)."""
        for key, value in values.items():
            default = getattr(self.limits, key)
            setattr(self.limits, key, self._override(key, value, default))

    def neutral(self) -> np.ndarray:
        q0 = self.spec.q0
        return np.array(q0, dtype=float) if q0 is not None else pin.neutral(self.model)

    def check_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Raise :class:`InputError` unless q and q̇ are finite vectors of length n."""
        for name, arr in (('q', q), ('dq', dq)):
            if arr.shape != (self.n,):
                raise InputError(f'{name} must have {self.n} values, got shape {arr.shape}')
            if not all_finite(arr):
                raise InputError(f'{name} is not finite: {arr.tolist()}')

    def update(self, q: Sequence[float], dq: Sequence[float],
               checked: bool = False) -> DynamicsState:
        """Evaluate every term the QP needs at (q, q̇).

        ``checked=True`` skips :meth:`check_state` for float arrays the caller has just checked.
        """
        q = np.asarray(q, dtype=float)
        dq = np.asarray(dq, dtype=float)
        if not checked:
            self.check_state(q, dq)
        model, data = self.model, self.data
        # One pass of computeAllTerms: kinematics with q̈ = 0 (so frame accelerations are the
        # bias J̇q̇), the upper triangle of M, nle = N(q, q̇), g(q), the joint Jacobians J and
        # their time variation J̇ (link clearance reads the last two from data).
        pin.computeAllTerms(model, data, q, dq)
        # M⁻¹ (whole) from the Cholesky factors of the M just computed: no second pass over the
        # tree (computeMinverse runs one) and several times cheaper than numpy's inv.
        pin.cholesky.decompose(model, data)
        M_inv = pin.cholesky.computeMinv(model, data)
        # The rest from this pass's arrays in one kernel, into one new block the state owns
        # (its fields are views of it): M whole (Pinocchio fills the upper triangle), N, g,
        # and the contact frame's placement, Jacobian, velocity and classical acceleration.
        n = self.n
        block = np.empty(n * n + 8 * n + 24)
        M, J6 = block[:n * n].reshape(n, n), block[n * n:n * n + 6 * n].reshape(6, n)
        rest = block[n * n + 6 * n:]
        N, g, H = rest[:n], rest[n:2 * n], rest[2 * n:2 * n + 9].reshape(3, 3)
        p, vel, acc = rest[2 * n + 9:2 * n + 12], rest[2 * n + 12:2 * n + 18], rest[2 * n + 18:]
        frame_terms(data.M, data.nle, data.g, data.oMi[self._frame_joint].homogeneous,
                    self._frame_placement, data.J, data.dJ, dq, self._frame_mask, M, N, g, H,
                    p, J6, vel, acc)
        return DynamicsState(
            q=q, dq=dq, M=M, M_inv=M_inv, N=N, g=g, p=p, R=H, J=J6[:3], J_ang=J6[3:],
            dJ_dq=acc[:3], dJ_ang_dq=acc[3:], v=vel[:3], omega=vel[3:])

    def contact_position(self, q: Sequence[float]) -> np.ndarray:
        """Contact point in the world [m] (forward kinematics only)."""
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        return self.data.oMf[self.contact_frame_id].translation.copy()

    def inverse_dynamics(self, q, dq, ddq) -> np.ndarray:
        """RNEA torques for (q, q̇, q̈) with no contact force [Nm]."""
        return pin.rnea(self.model, self.data, np.asarray(q, float), np.asarray(dq, float),
                        np.asarray(ddq, float)).copy()


@kernel
def frame_terms(M_upper, nle, grav, oMi, placement, J, dJ, dq, mask, M, N, g, R, p, J6, vel,
                acc):
    """What :meth:`RobotModel.update` reads of one computeAllTerms pass, into the outputs.

    M whole from its upper triangle ``M_upper``; N = ``nle``, g = ``grav``; the contact
    frame's placement (R, p) = oMi · placement, with oMi its joint's world placement; with
    ``J`` and ``dJ`` the world-frame joint Jacobians and their time variation (the spatial
    velocity (v₀, ω) of a body at the world origin is J q̇ over the joints that move it,
    ``mask``; its acceleration at q̈ = 0 is J̇ q̇), the frame's LOCAL_WORLD_ALIGNED Jacobian
    J6 = [J_v + J_ω × p; J_ω], velocity (v₀ + ω × p, ω) and classical acceleration
    (a₀ + α × p + ω × ṗ, α).
    """
    n = N.shape[0]
    for j in range(n):
        N[j], g[j] = nle[j], grav[j]
        for k in range(n):
            M[j, k] = M_upper[j, k] if j <= k else M_upper[k, j]
    for r in range(3):
        for c in range(3):
            R[r, c] = oMi[r, 0] * placement[0, c] + oMi[r, 1] * placement[1, c] + \
                oMi[r, 2] * placement[2, c]
        p[r] = oMi[r, 0] * placement[0, 3] + oMi[r, 1] * placement[1, 3] + \
            oMi[r, 2] * placement[2, 3] + oMi[r, 3]
    vel[:] = 0.0
    acc[:] = 0.0
    for j in range(n):
        m = mask[j]
        wx, wy, wz = J[3, j] * m, J[4, j] * m, J[5, j] * m
        J6[0, j] = J[0, j] * m + (wy * p[2] - wz * p[1])
        J6[1, j] = J[1, j] * m + (wz * p[0] - wx * p[2])
        J6[2, j] = J[2, j] * m + (wx * p[1] - wy * p[0])
        J6[3, j], J6[4, j], J6[5, j] = wx, wy, wz
        for c in range(6):
            vel[c] += J[c, j] * m * dq[j]            # (v₀, ω), then v₀ moved to p below
            acc[c] += dJ[c, j] * m * dq[j]           # (a₀, α)
    wx, wy, wz = vel[3], vel[4], vel[5]
    vel[0] += wy * p[2] - wz * p[1]
    vel[1] += wz * p[0] - wx * p[2]
    vel[2] += wx * p[1] - wy * p[0]
    ax, ay, az = acc[3], acc[4], acc[5]
    acc[0] += ay * p[2] - az * p[1] + (wy * vel[2] - wz * vel[1])
    acc[1] += az * p[0] - ax * p[2] + (wz * vel[0] - wx * vel[2])
    acc[2] += ax * p[1] - ay * p[0] + (wx * vel[1] - wy * vel[0])
