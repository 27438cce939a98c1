# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp check-robot``: what a run needs from a robot description, each with its value.

The robot is loaded twice, as the two nodes of an experiment load it: the controller's
Pinocchio model with its link clearance geometry, and the simulator's pybullet arm with its
tip. Then, at the start configuration q0 and in a few lines:

- **contact offset**: the foremost point of the collision geometry that moves with the contact
  frame, along the tool axis, and the offset that puts the contact point
  :data:`CONTACT_MARGIN` ahead of it (``--contact-offset auto``);
- **tool axis**: the axis of the contact frame that faces the wall at q0;
- **gravity**: the value in the URDF's root link that stands the arm upright on its base;
- **limits**: joints without a torque or velocity limit, with the torque each needs at q0
  (gravity, and gravity with the stabilization's push) as a floor;
- **reach**: whether the wall at the run's distances can be touched at the start height, the
  tool held as at q0, within the joint and torque limits, and the largest distance that can;
- **singularity**: the smallest singular value of the contact Jacobian at q0, the joints that
  then move without moving the tool, joint axes in line, and a nearby posture that is not;
- **leading links**: links that lead the contact point towards the wall, and the margin to
  each (the controller's clearance rows forbid it from the first step).

Each check ends ``ok``, ``warn`` (a run starts, and the line says what to expect) or ``fail``
(a run would fail: ``impact_qp check-robot`` exits with the first failed check's code of
:data:`CHECK_EXIT_CODES`, and ``impact_qp experiment`` stops unless ``--force``). No ROS here
(the simulator's side is sim_bridge's pybullet loader).
"""

from __future__ import annotations

import dataclasses
import math
import textwrap
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import pinocchio as pin

from impact_qp.core.errors import ConfigurationError, ImpactQPError
from impact_qp.core.robot_model import (LIMIT_UNITS, RobotModel, limit_with_override)
from impact_qp.core.robots import (DEFAULT_GRAVITY, STANDARD_GRAVITY, RobotSpec,
                                   prepared_urdf_text, resolve_robot, urdf_mount)

# Exit codes of a failed check (checked in this order; the first failure gives the code).
# 3-9 are the outcomes of a run (impact_qp.summary.OUTCOME_EXIT_CODES).
CHECK_EXIT_CODES = {'models': 10, 'limits': 11, 'tool_axis': 12, 'contact_offset': 13,
                    'leading_links': 14, 'reach': 15, 'singularity': 16, 'impulse_start': 17}
CHECK_TITLES = {'models': 'models', 'limits': 'limits', 'tool_axis': 'tool axis',
                'gravity': 'gravity', 'contact_offset': 'contact offset',
                'leading_links': 'leading links', 'reach': 'reach',
                'singularity': 'singularity', 'impulse_start': 'impulse start'}
# max-impulse: the dry run lasts the run's duration_s, or this long where none is set [s].
IMPULSE_PROBE_S = 3.0
# ... and where the tip does not touch the wall, again with w_impulse times these.
IMPULSE_WEIGHT_FACTORS = (3.0, 10.0, 30.0)
# --contact-offset auto: the contact point this far ahead of the foremost point of the tool's
# collision geometry along the tool axis, rounded up to the millimetre [m]. The registered arms'
# offsets are this value (the UR's flange face is at tool0, the Panda's fingertips 9.5 mm past
# panda_hand_tcp).
CONTACT_MARGIN = 0.02
# The tool axis further than this from the direction into the wall fails (the simulator's
# start-up warning, sim_bridge.world.TOOL_FACING_WARN_DEG); further than TOOL_TILT_WARN_DEG
# warns.
TOOL_FACING_FAIL_DEG = 30.0
TOOL_TILT_WARN_DEG = 5.0
# Smallest singular value of the 6×n contact Jacobian (LOCAL_WORLD_ALIGNED at the contact
# point, m/rad and rad/rad) below which q0 fails / warns; a nearby posture aims at
# SINGULAR_TARGET.
SINGULAR_FAIL = 0.02
SINGULAR_WARN = 0.05
SINGULAR_TARGET = 0.1
# Two joint axes are in line when their directions differ by less than this [rad] and the lines
# pass closer than AXIS_LINE_TOL [m].
AXIS_ANGLE_TOL = 1e-3
AXIS_LINE_TOL = 1e-3
# The controller's and the simulator's contact points (and tool axes) further apart at q0 than
# this [m] (and the same number for the axes' unit vectors) fail: not the same arm.
MODELS_GAP_MAX = 1e-4
# Reach: distances tried along -n from the start contact point [m].
REACH_STEP = 0.01
REACH_RESOLUTION = 0.001
REACH_MAX = 2.0


class RobotCheckError(ImpactQPError):
    """A check predicts that the run fails; ``exit_code`` is the check's code."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


@dataclasses.dataclass
class Finding:
    """The result of one check.

    Attributes:
        check: the check's key (a key of :data:`CHECK_TITLES`).
        status: 'ok', 'warn' or 'fail'.
        text: what was found, with the value to set.

    """

    check: str
    status: str
    text: str


@dataclasses.dataclass
class RobotCheck:
    """Every finding of one robot description, and the option values a run needs.

    Attributes:
        robot: the robot's name (registry name or URDF file stem).
        findings: one or more per check, in the order of the checks.
        values: option name (``--contact-offset``, ...) -> value text, what to set for a run.
        data: the numbers behind the findings (tests, the docs' examples).

    """

    robot: str
    findings: List[Finding]
    values: Dict[str, str]
    data: Dict[str, Any]

    @property
    def failures(self) -> List[Finding]:
        order = list(CHECK_EXIT_CODES)
        return sorted((f for f in self.findings if f.status == 'fail'),
                      key=lambda f: order.index(f.check))

    @property
    def exit_code(self) -> int:
        """0, or the code of the first failed check in the order of :data:`CHECK_EXIT_CODES`."""
        failures = self.failures
        return CHECK_EXIT_CODES[failures[0].check] if failures else 0

    def reason(self) -> str:
        """The first failed check with its finding, and the names of the others (empty when
        none failed)."""
        failures = self.failures
        if not failures:
            return ''
        first = failures[0]
        others = [CHECK_TITLES[f.check] for f in failures[1:] if f.check != first.check]
        also = f' (failed too: {", ".join(dict.fromkeys(others))})' if others else ''
        return f'{CHECK_TITLES[first.check]}: {first.text}{also}'

    def lines(self, width: int = 99, only_problems: bool = False) -> List[str]:
        """The findings, one wrapped paragraph each, and the values for a run (with
        ``only_problems``, the warnings and failures only, and nothing when all are ok)."""
        if only_problems and all(f.status == 'ok' for f in self.findings):
            return []
        out = [f'robot check of {self.robot}:']
        for f in self.findings:
            if only_problems and f.status == 'ok':
                continue
            head = f'  {f.status:<4} {CHECK_TITLES[f.check]}: '
            out += textwrap.wrap(f.text, width, initial_indent=head,
                                 subsequent_indent=' ' * 7, break_on_hyphens=False)
        if self.values:
            # one option never splits across lines
            opts = ' '.join(f'{k} {v}'.replace(' ', '\0') for k, v in self.values.items())
            out += [line.replace('\0', ' ') for line in textwrap.wrap(
                opts, width, initial_indent='  values for a run: ', subsequent_indent=' ' * 7,
                break_on_hyphens=False, break_long_words=False)]
        code = self.exit_code
        failed = ', '.join(dict.fromkeys(CHECK_TITLES[f.check] for f in self.failures))
        out.append(f'  a run would fail ({failed}): exit {code}' if code else
                   '  a run can start')
        return out


# ----------------------------------------------------------------------------- formatting
def _num(v: float, digits: int = 4) -> str:
    """A number as a command line would take it: no trailing zeros, no -0."""
    r = round(float(v), digits) + 0.0
    text = f'{r:.{digits}f}'.rstrip('0').rstrip('.')
    return '0' if text in ('', '-0') else text


def _vec(values: Sequence[float], digits: int = 4, sep: str = ' ') -> str:
    return sep.join(_num(v, digits) for v in values)


def _bracket(values: Sequence[float], digits: int = 3) -> str:
    return '[' + _vec(values, digits, ', ') + ']'


def _mm(v: float) -> str:
    return f'{1000.0 * v:.1f} mm'


def _snap_axis(axis: np.ndarray, tol_deg: float = 1.0) -> np.ndarray:
    """``axis`` normalised, or the ± unit axis within ``tol_deg`` of it."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = int(np.argmax(np.abs(a)))
    if abs(a[k]) >= math.cos(math.radians(tol_deg)):
        out = np.zeros(3)
        out[k] = math.copysign(1.0, a[k])
        return out
    return a


# ----------------------------------------------------------------------------- the inputs
@dataclasses.dataclass
class _Setup:
    """The robot and the run as both nodes would see them."""

    spec: RobotSpec
    model: RobotModel
    urdf_text: str
    joint_names: List[str]
    q0: np.ndarray
    n: np.ndarray                 # the wall's outward normal (world)
    distances: List[float]        # wall distances of the run [m]
    distance_text: str
    clearance_margin: float
    link_clearance: bool          # the controller's clearance rows are on (impact-aware)
    force: float                  # the stabilization's f* (0 for the other task sets)
    task_set: str
    tau_max: Optional[np.ndarray]   # None where a limit is missing (see missing)
    limits_error: Optional[str]
    missing: Dict[str, List[str]]
    q_min: np.ndarray
    q_max: np.ndarray
    bridge: Dict[str, Any]
    given: Dict[str, Any]         # the robot options the user gave (None: default)


def _bridge_values(brg: Mapping[str, Any]) -> Dict[str, Any]:
    from impact_qp.core.params import defaults, validate_all
    from sim_bridge.params import BRIDGE_PARAMS, BRIDGE_PARAMS_BY_NAME
    values = defaults(BRIDGE_PARAMS)
    known = {k: v for k, v in brg.items() if k in BRIDGE_PARAMS_BY_NAME}
    values.update(validate_all(BRIDGE_PARAMS_BY_NAME, known, 'sim_bridge parameter'))
    return values


def _controller_config(ctl: Mapping[str, Any]):
    from impact_qp.core.config import ControllerConfig, PARAMS_BY_NAME
    return ControllerConfig(**{k: v for k, v in ctl.items() if k in PARAMS_BY_NAME})


def _setup(ctl: Mapping[str, Any], brg: Mapping[str, Any], run: bool) -> _Setup:
    cfg = _controller_config(ctl)
    values = _bridge_values(brg)
    spec = resolve_robot(cfg.robot, cfg.contact_frame or None, cfg.contact_offset or None,
                         cfg.tool_axis, cfg.gravity)
    model = RobotModel(spec)
    names = model.joint_names
    q0 = values['q0'] or spec.q0
    q0 = np.zeros(model.n) if not q0 else np.asarray(q0, dtype=float)
    if q0.shape != (model.n,):
        raise ConfigurationError(f'q0 needs {model.n} values ({", ".join(names)}), got '
                                 f'{q0.size}')
    urdf = model.model
    ref = {'torque_limit': urdf.effortLimit, 'velocity_limit': urdf.velocityLimit,
           'position_limit_lower': urdf.lowerPositionLimit,
           'position_limit_upper': urdf.upperPositionLimit}
    limits, error = {}, None
    for name in ref:
        try:
            limits[name] = limit_with_override(name, np.asarray(ref[name], dtype=float),
                                               getattr(cfg, name), names)
        except ConfigurationError as exc:
            who = 'both nodes refuse' if name == 'torque_limit' else 'the controller refuses'
            error = error or f'{who} it: {exc}'
            limits[name] = np.asarray(ref[name], dtype=float)
    missing = {}
    for name in ('torque_limit', 'velocity_limit'):
        bad = [j for j, v in zip(names, limits[name]) if not (0 < v < 1e300)]
        if bad:
            missing[name] = bad
    tau = limits['torque_limit']
    wd = float(values['wall_distance'])
    if wd < 0 and run:
        # the run's wall: the bridge's draw from its seed (SimWorld.wall_distance_for_seed)
        wd = float(np.random.default_rng(int(values['seed'])).uniform(
            values['wall_distance_min'], values['wall_distance_max']))
        distances, text = [wd], f'{_num(wd, 3)} m (seed {values["seed"]})'
    elif wd >= 0:
        distances, text = [wd], f'{_num(wd, 3)} m'
    else:
        lo, hi = float(values['wall_distance_min']), float(values['wall_distance_max'])
        distances, text = [lo, hi], f'{_num(lo, 3)}-{_num(hi, 3)} m'
    n = np.asarray(cfg.wall_normal, dtype=float)
    given = {'contact_offset': ctl.get('contact_offset'), 'tool_axis': ctl.get('tool_axis'),
             'gravity': ctl.get('gravity'), 'torque_limit': ctl.get('torque_limit'),
             'q0': brg.get('q0')}
    return _Setup(
        spec=spec, model=model, urdf_text=prepared_urdf_text(spec), joint_names=names, q0=q0,
        n=n / np.linalg.norm(n), distances=distances, distance_text=text,
        clearance_margin=float(cfg.clearance_margin),
        link_clearance=bool(cfg.link_clearance) and cfg.formulation == 'impact-aware',
        force=float(cfg.desired_force) if cfg.task_set == 'stabilization' else 0.0,
        task_set=cfg.task_set, tau_max=None if 'torque_limit' in missing else tau,
        limits_error=error, missing=missing, q_min=limits['position_limit_lower'],
        q_max=limits['position_limit_upper'], bridge=values, given=given)


# ----------------------------------------------------------------------------- kinematics
def _contact_frame(model: RobotModel) -> pin.Frame:
    return model.model.frames[model.contact_frame_id]


def _place(model: RobotModel, q: np.ndarray) -> pin.SE3:
    """The contact frame (offset included) in the world at q."""
    pin.forwardKinematics(model.model, model.data, q)
    pin.updateFramePlacement(model.model, model.data, model.contact_frame_id)
    return model.data.oMf[model.contact_frame_id].copy()


def _jacobian6(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """6×n Jacobian of the contact point (LOCAL_WORLD_ALIGNED: linear; angular)."""
    return pin.computeFrameJacobian(model.model, model.data, q, model.contact_frame_id,
                                    pin.LOCAL_WORLD_ALIGNED)


def _sigma(model: RobotModel, q: np.ndarray) -> Tuple[float, np.ndarray]:
    """Smallest singular value of the 6×n contact Jacobian, and its joint-space direction."""
    J = _jacobian6(model, q)
    _, s, vt = np.linalg.svd(J)
    k = min(6, model.n) - 1
    return float(s[k]), vt[k]


def _static_torque(model: RobotModel, q: np.ndarray, n: np.ndarray, force: float) -> np.ndarray:
    """τ = g(q) − Jᵀ n f: holding q while the wall pushes back with ``force`` along n."""
    g = pin.computeGeneralizedGravity(model.model, model.data, q).copy()
    if force == 0.0:
        return g
    J = _jacobian6(model, q)[:3]
    return g - J.T @ (n * force)


def _solve_pose(model: RobotModel, q: np.ndarray, target: pin.SE3, lo: np.ndarray,
                hi: np.ndarray, iterations: int = 100,
                tol: float = 1e-6) -> Tuple[np.ndarray, bool]:
    """Damped least-squares inverse kinematics of the contact frame, from q, inside [lo, hi]."""
    fid = model.contact_frame_id
    q = q.copy()
    for _ in range(iterations):
        current = _place(model, q)
        error_pose = current.actInv(target)
        err = pin.log6(error_pose).vector
        if float(err @ err) < tol * tol:
            return q, True
        J = pin.computeFrameJacobian(model.model, model.data, q, fid, pin.LOCAL)
        J = pin.Jlog6(error_pose.inverse()) @ J
        step = J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), err)
        biggest = float(np.max(np.abs(step)))
        if biggest > 0.2:
            step *= 0.2 / biggest
        q = np.clip(q + step, lo, hi)
    current = _place(model, q)
    err = pin.log6(current.actInv(target)).vector
    return q, bool(float(err @ err) < 1e-8)


def _joint_axes(model: RobotModel, q: np.ndarray) -> List[Tuple[int, np.ndarray, np.ndarray]]:
    """(column, unit direction, point) of each revolute joint's axis in the world at q."""
    pin.computeJointJacobians(model.model, model.data, q)
    out = []
    for k in range(model.n):
        v, w = model.data.J[:3, k], model.data.J[3:, k]
        norm = float(np.linalg.norm(w))
        if norm < 1e-9:
            continue                     # prismatic
        out.append((k, w / norm, np.cross(w, v) / norm ** 2))
    return out


def axes_in_line(model: RobotModel, q: np.ndarray) -> List[Tuple[str, str]]:
    """Pairs of joints whose axes lie on one line at q (their motions are the same)."""
    axes = _joint_axes(model, q)
    out = []
    for i, (ki, wi, pi) in enumerate(axes):
        for kj, wj, pj in axes[i + 1:]:
            if np.linalg.norm(np.cross(wi, wj)) > AXIS_ANGLE_TOL:
                continue
            gap = pj - pi
            if np.linalg.norm(gap - (gap @ wi) * wi) < AXIS_LINE_TOL:
                out.append((model.joint_names[ki], model.joint_names[kj]))
    return out


def _svd_objective(model: RobotModel, q: np.ndarray, target: float) -> float:
    """Σ min(σᵢ, target) over the contact Jacobian's singular values: it grows when any of
    the small ones grows (two singularities at once lift one at a time)."""
    s = np.linalg.svd(_jacobian6(model, q), compute_uv=False)[:min(6, model.n)]
    return float(np.minimum(s, target).sum())


def nonsingular_nearby(model: RobotModel, q0: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                       target: float = SINGULAR_TARGET) -> Tuple[np.ndarray, float]:
    """A posture near q0 whose contact Jacobian's smallest singular value reaches ``target``
    (or the best found), with the tool axis pointing where it points at q0.

    Postures drawn around q0 in boxes of growing half-width (0.05 to 0.8 rad, a fixed seed),
    each brought back onto the tool direction of q0 (Gauss-Newton on the direction's two
    components across it); the nearest one (largest joint change) that reaches ``target``, or
    a projected gradient ascent of :func:`_svd_objective` from the best one.
    """
    axis = np.asarray(model.spec.tool_axis, dtype=float)
    a0 = _place(model, q0).rotation @ axis
    lo_in = np.where(np.isfinite(lo), lo + 0.05, -np.inf)
    hi_in = np.where(np.isfinite(hi), hi - 0.05, np.inf)
    rng = np.random.default_rng(0)
    best_q, best = q0.copy(), _sigma(model, q0)[0]
    for radius in (0.05, 0.1, 0.2, 0.4, 0.8):
        found = []
        for _ in range(48):
            q = np.clip(q0 + radius * rng.uniform(-1.0, 1.0, model.n), lo_in, hi_in)
            q = _onto_axis(model, q, axis, a0, lo_in, hi_in)
            if q is None:
                continue
            sigma = _sigma(model, q)[0]
            if sigma >= target:
                found.append((float(np.max(np.abs(q - q0))), sigma, q))
            elif sigma > best:
                best_q, best = q, sigma
        if found:
            _, sigma, q = min(found, key=lambda x: x[0])
            return q, sigma
    return _ascend(model, best_q, axis, a0, lo_in, hi_in, target)


def _onto_axis(model: RobotModel, q: np.ndarray, axis: np.ndarray, a0: np.ndarray,
               lo: np.ndarray, hi: np.ndarray) -> Optional[np.ndarray]:
    """q moved (least norm) until the tool axis points along a0; None if it does not get
    there in 10 steps."""
    for _ in range(10):
        C, r = _axis_rows(model, q, axis, a0)
        if float(r @ r) < 1e-14:
            return q
        q = np.clip(q + np.linalg.pinv(C) @ r, lo, hi)
    C, r = _axis_rows(model, q, axis, a0)
    return q if float(r @ r) < 1e-12 else None


def _ascend(model: RobotModel, q: np.ndarray, axis: np.ndarray, a0: np.ndarray,
            lo: np.ndarray, hi: np.ndarray, target: float,
            iterations: int = 200) -> Tuple[np.ndarray, float]:
    """Projected gradient ascent of :func:`_svd_objective`, the tool axis kept along a0."""
    best_q, best = q.copy(), _sigma(model, q)[0]
    h = 1e-6
    for _ in range(iterations):
        if best >= target:
            break
        f = _svd_objective(model, q, target)
        grad = np.array([(_svd_objective(model, q + h * e, target) - f) / h
                         for e in np.eye(model.n)])
        C, _ = _axis_rows(model, q, axis, a0)
        step = grad - np.linalg.pinv(C) @ (C @ grad)
        biggest = float(np.max(np.abs(step)))
        if biggest < 1e-9:
            break
        moved = _onto_axis(model, np.clip(q + step * (0.02 / biggest), lo, hi), axis, a0,
                           lo, hi)
        if moved is None:
            break
        q = moved
        sigma = _sigma(model, q)[0]
        if sigma > best:
            best_q, best = q.copy(), sigma
    return best_q, best


def _axis_rows(model: RobotModel, q: np.ndarray, axis: np.ndarray,
               a0: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Rows C (2×n) of the tool axis's change across a0, and the residual r towards a0."""
    a = _place(model, q).rotation @ axis
    e1 = np.cross(a0, [1.0, 0.0, 0.0] if abs(a0[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a0, e1)
    J_ang = _jacobian6(model, q)[3:]
    # ȧ = ω × a = −[a]× ω
    rows = -np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]]) @ J_ang
    E = np.array([e1, e2])
    return E @ rows, E @ (a0 - a)


# ----------------------------------------------------------------------------- the checks
def tool_collision_points(model: RobotModel, urdf_text: str) -> List[Tuple[str, np.ndarray]]:
    """The collision shapes moved by the contact frame's joint: (link, reach along the tool
    axis of each point, in the contact frame, measured from the contact frame's origin) [m]."""
    from impact_qp.core.link_geometry import collision_points
    spec = model.spec
    user = model.model.frames[model.model.getFrameId(spec.contact_frame)]
    axis = np.asarray(spec.tool_axis, dtype=float)
    out = []
    for joint, link, pts, radius in collision_points(model.model, urdf_text):
        if joint != user.parentJoint:
            continue
        local = (user.placement.rotation.T @ (pts - user.placement.translation).T).T
        out.append((link, local @ axis + radius))
    return out


def auto_offset(spec: RobotSpec, foremost: Optional[float]) -> Tuple[float, float, float]:
    """The contact offset of ``--contact-offset auto``: the given offset's part across the
    tool axis, and along it :data:`CONTACT_MARGIN` past ``foremost``, rounded up to the mm."""
    axis = np.asarray(spec.tool_axis, dtype=float)
    offset = np.asarray(spec.contact_offset, dtype=float)
    across = offset - (offset @ axis) * axis
    along = 0.0 if foremost is None else foremost
    along = math.ceil(round((along + CONTACT_MARGIN) * 1000.0, 6)) / 1000.0
    return tuple(round(float(v), 6) + 0.0 for v in across + along * axis)


def auto_contact_offset(ctl: Mapping[str, Any]) -> List[float]:
    """``--contact-offset auto`` for a controller's parameters (robot, contact frame, tool
    axis): the offset :func:`auto_offset` gives."""
    from impact_qp.core.config import PARAMS_BY_NAME
    values = {k: v for k, v in ctl.items() if k in PARAMS_BY_NAME and k != 'contact_offset'}
    cfg = _controller_config(values)
    spec = resolve_robot(cfg.robot, cfg.contact_frame or None, None, cfg.tool_axis,
                         cfg.gravity)
    spec = dataclasses.replace(spec, contact_offset=(0.0, 0.0, 0.0))
    model = RobotModel(spec)
    reach = [r for _, r in tool_collision_points(model, prepared_urdf_text(spec))]
    foremost = max(float(r.max()) for r in reach) if reach else None
    return list(auto_offset(spec, foremost))


def _check_contact_offset(s: _Setup, axis_ok: bool, facing: np.ndarray,
                          data: Dict[str, Any]) -> Tuple[Finding, Tuple[float, ...]]:
    spec, frame = s.spec, s.spec.contact_frame
    points = tool_collision_points(s.model, s.urdf_text)
    axis_text = _bracket(spec.tool_axis)
    if not points:
        data.update(foremost=None, gap=None)
        auto = auto_offset(spec, None)
        return Finding('contact_offset', 'ok', f'no collision shape moves with {frame}: the '
                       f'contact point may sit anywhere ({CONTACT_MARGIN * 1000:.0f} mm along '
                       f'the tool axis with auto)'), auto
    link, reach = max(((name, float(r.max())) for name, r in points), key=lambda x: x[1])
    along = float(np.asarray(spec.contact_offset) @ np.asarray(spec.tool_axis))
    gap = along - reach
    auto = auto_offset(spec, reach)
    data.update(foremost=reach, foremost_link=link, gap=gap, auto_offset=auto)
    where = (f'the foremost collision point along the tool axis '
             f'{axis_text} is {link} at {_num(reach, 4)} m in {frame}; the contact point '
             f'({_num(along, 4)} m) is {_mm(abs(gap))} {"ahead of" if gap >= 0 else "behind"} it')
    if not axis_ok:
        # The suggested tool axis: the foremost point along it, for the offset to set with it.
        moved = dataclasses.replace(spec, tool_axis=tuple(facing), contact_offset=(0.0, 0.0, 0.0))
        model = RobotModel(moved)
        pts = tool_collision_points(model, s.urdf_text)
        fore = max(float(r.max()) for _, r in pts)
        auto = auto_offset(moved, fore)
        data['auto_offset_for_suggested_axis'] = auto
        where += (f'; along the tool axis to set, {_bracket(facing)}, it is at '
                  f'{_num(fore, 4)} m')
    need = 2.0 * s.clearance_margin
    offset = f'--contact-offset {_vec(auto)}'
    margin = f'{CONTACT_MARGIN * 1000:.0f} mm ahead'
    if gap < 0.0:
        return Finding('contact_offset', 'fail', f'{where}: {link} reaches {_mm(-gap)} past '
                       f'the contact point and strikes the wall first; set {offset} '
                       f'({margin}, or auto)'), auto
    if gap < need:
        return Finding('contact_offset', 'fail', f'{where}: the tool face sits on the '
                       f'clearance margin ({_mm(s.clearance_margin)}): the controller keeps it '
                       f'{_mm(s.clearance_margin)} off the wall, so the tip cannot press, and '
                       f'a tilt of the tool brings it to the wall; it needs at least '
                       f'{_mm(need)} (2 x clearance_margin); set {offset} ({margin}, or '
                       'auto)'), auto
    if gap < CONTACT_MARGIN - 5e-4:
        return Finding('contact_offset', 'warn', f'{where}, less than the {margin} of auto: '
                       'an impact that tilts the tool may bring its face to the wall; '
                       f'{offset} (auto)'), auto
    return Finding('contact_offset', 'ok', f'{where} (auto: {offset})'), auto


def _check_tool_axis(s: _Setup, data: Dict[str, Any]) -> Tuple[Finding, bool, np.ndarray]:
    spec = s.spec
    R = _place(s.model, s.q0).rotation
    world = R @ np.asarray(spec.tool_axis)
    angle = math.degrees(math.acos(float(np.clip(-s.n @ world, -1.0, 1.0))))
    facing = _snap_axis(R.T @ -s.n)
    data.update(tool_axis_angle_deg=angle, tool_axis_facing=facing.tolist())
    frame = spec.contact_frame
    text = f'{_bracket(spec.tool_axis)} in {frame} points {angle:.0f} deg from the wall at q0'
    if angle <= TOOL_TILT_WARN_DEG:
        return Finding('tool_axis', 'ok', text), True, facing
    text += (f' (along {_bracket(world, 2)} in the world; the wall is at -wall_normal = '
             f'{_bracket(-s.n, 2)}); the axis of {frame} that faces the wall is '
             f'{_bracket(facing)}')
    if angle > TOOL_FACING_FAIL_DEG:
        return (Finding('tool_axis', 'fail', f'{text}: set --tool-axis {_vec(facing)} (or '
                        'turn q0 or wall_normal); another part of the arm would touch first'),
                False, facing)
    return (Finding('tool_axis', 'warn', f'{text}: the tool strikes at {angle:.0f} deg '
                    f'(--tool-axis {_vec(facing)} strikes head-on)'), True, facing)


def _check_gravity(s: _Setup, data: Dict[str, Any]) -> Tuple[Finding, Tuple[float, ...]]:
    mount = urdf_mount(s.urdf_text)
    rotation = np.eye(3) if mount is None else mount.rotation
    root = 'the root link' if mount is None else repr(mount.root)
    base = 'base' if mount is None else repr(mount.base)
    up = rotation[:, 2]
    upright = tuple(round(-STANDARD_GRAVITY * float(v), 4) + 0.0 for v in up)
    given = np.asarray(s.spec.gravity, dtype=float)
    data.update(upright_gravity=list(upright))
    if np.allclose(given, upright, atol=1e-3):
        return Finding('gravity', 'ok', f'{_bracket(given, 4)} in {root}, along the {base} '
                       "link's -z (upright)"), upright
    text = (f"{_bracket(given, 4)} in {root}; the {base} link's z axis is along "
            f'{_bracket(up, 3)} there, so an upright arm needs --gravity {_vec(upright)}')
    if s.given['gravity'] in (None, []) and tuple(given) == DEFAULT_GRAVITY:
        return Finding('gravity', 'warn', f'{text}: with the default the arm hangs as if '
                       'mounted on a wall (set it, or give the default explicitly if that is '
                       'the mount)'), upright
    return Finding('gravity', 'ok', f'{text} (the given value mounts it otherwise)'), \
        tuple(float(v) for v in given)


def _check_limits(s: _Setup, data: Dict[str, Any]) -> List[Finding]:
    g0 = _static_torque(s.model, s.q0, s.n, 0.0)
    floors = np.abs(g0)
    push = ''
    if s.force > 0.0:
        pressed = np.abs(_static_torque(s.model, s.q0, s.n, s.force))
        floors = np.maximum(floors, pressed)
        push = (f', and with the push of {_num(s.force, 1)} N '
                f'{_vec(np.round(pressed, 1), 1)} Nm')
    data.update(gravity_torque_q0=g0.tolist(), torque_floor_q0=floors.tolist())
    need = f'at q0 gravity needs {_vec(np.round(np.abs(g0), 1), 1)} Nm{push}'
    out = []
    if s.limits_error:
        out.append(Finding('limits', 'fail', s.limits_error))
    if 'torque_limit' in s.missing:
        joints = s.missing['torque_limit']
        out.append(Finding('limits', 'fail', f'no torque limit for joint(s) '
                           f'{", ".join(joints)} (URDF effort 0 or missing): give '
                           f'--torque-limit with {s.model.n} values (Nm, joints '
                           f'{", ".join(s.joint_names)}), each above its floor: {need}'))
    if 'velocity_limit' in s.missing:
        joints = s.missing['velocity_limit']
        out.append(Finding('limits', 'fail', f'no velocity limit for joint(s) '
                           f'{", ".join(joints)}: give -p velocity_limit:=[...] '
                           f'({s.model.n} values, {LIMIT_UNITS["velocity_limit"]})'))
    if s.tau_max is not None:
        low = [j for j, f, t in zip(s.joint_names, floors, s.tau_max) if f > t]
        if low:
            out.append(Finding('limits', 'fail', f'the torque limits cannot hold q0: '
                               f'{", ".join(low)} ({need}; limits '
                               f'{_vec(s.tau_max, 1)} Nm)'))
        elif not out:
            ratio = float(np.max(floors / s.tau_max))
            out.append(Finding('limits', 'ok', f'torque limits {_vec(s.tau_max, 1)} Nm; '
                               f'{need} (at most {100 * ratio:.0f} % of a limit)'))
    return out


def _reach(s: _Setup, tau_max: Optional[np.ndarray]) -> Dict[str, Any]:
    """The largest distance along −n from the start contact point the contact point reaches
    with the tool held as at q0, inside the joint limits and (where known) the torque limits,
    pushing f* (stabilization), without coming nearer a singularity than SINGULAR_FAIL (or
    half of q0's smallest singular value, when q0 is nearer: the singularity check names it);
    and why it stops there."""
    model = s.model
    sigma_floor = min(SINGULAR_FAIL, 0.5 * _sigma(model, s.q0)[0])
    start = _place(model, s.q0)
    lo = np.where(np.isfinite(s.q_min), s.q_min, -1e9)
    hi = np.where(np.isfinite(s.q_max), s.q_max, 1e9)

    def ok(q: np.ndarray, d: float) -> Tuple[Optional[np.ndarray], str]:
        target = pin.SE3(start.rotation, start.translation - d * s.n)
        q_d, done = _solve_pose(model, q, target, lo, hi)
        if not done:
            at = [j for j, v, a, b in zip(s.joint_names, q_d, lo, hi)
                  if v <= a + 1e-6 or v >= b - 1e-6]
            return None, (f'{", ".join(at)} at a position limit' if at else
                          "out of the arm's workspace with the tool held")
        if tau_max is not None:
            need = np.abs(_static_torque(model, q_d, s.n, s.force))
            over = [f'{j} needs {t:.2f} Nm > {_num(m, 2)} Nm'
                    for j, t, m in zip(s.joint_names, need, tau_max) if t > m]
            if over:
                return None, ', '.join(over)
        sigma = _sigma(model, q_d)[0]
        if sigma < sigma_floor:
            return None, f'near-singular (smallest singular value {sigma:.3f})'
        return q_d, ''

    q, d, why = s.q0.copy(), 0.0, ''
    while d < REACH_MAX:
        q_next, why = ok(q, d + REACH_STEP)
        if q_next is None:
            break
        q, d = q_next, d + REACH_STEP
    else:
        why = ''
    step = REACH_STEP
    while step > REACH_RESOLUTION + 1e-12 and why:
        step /= 2.0
        q_next, reason = ok(q, d + step)
        if q_next is not None:
            q, d = q_next, d + step
        else:
            why = reason
    torque = np.abs(_static_torque(model, q, s.n, s.force)).tolist()
    return {'max_distance': d, 'stop': why, 'q': q.tolist(), 'torque': torque}


def _check_reach(s: _Setup, data: Dict[str, Any]) -> Tuple[Finding, Optional[float]]:
    r = _reach(s, s.tau_max)
    data['reach'] = r
    d_max, far = r['max_distance'], max(s.distances)
    pushing = f', pushing {_num(s.force, 1)} N' if s.force > 0 else ''
    torque = 'within the torque limits' if s.tau_max is not None else (
        'within the joint limits (no torque limits to check)')
    beyond = f' (beyond: {r["stop"]})' if r['stop'] else ''
    text = (f'the tool held as at q0, the contact point reaches {_num(d_max, 3)} m towards the '
            f'wall at the start height {torque}{pushing}{beyond}')
    if far <= d_max:
        text += f"; the run's wall is at {s.distance_text}"
    if far > d_max:
        fix = 'another q0'
        if d_max >= 0.01:
            fix = (f'--wall-distance {_num(d_max, 3)} or less, -b wall_distance_max:='
                   f'{_num(d_max, 3)}, or {fix}')
        return Finding('reach', 'fail', f'{text}; the wall at {_num(far, 3)} m is out of '
                       f'reach: give {fix}'), d_max
    if s.tau_max is None:
        need = np.abs(_static_torque(s.model, np.asarray(r['q']), s.n, s.force))
        return Finding('reach', 'warn', f'{text}; at {_num(d_max, 3)} m the joints need '
                       f'{_vec(np.round(need, 1), 1)} Nm'), None
    return Finding('reach', 'ok', text), None


def _check_singularity(s: _Setup, data: Dict[str, Any]) -> Tuple[Finding, Optional[np.ndarray]]:
    sigma, v = _sigma(s.model, s.q0)
    line = axes_in_line(s.model, s.q0)
    data.update(sigma_min=sigma, axes_in_line=line)
    text = (f'smallest singular value of the contact Jacobian at q0 {sigma:.3f} (fails below '
            f'{SINGULAR_FAIL}, warns below {SINGULAR_WARN})')
    if line:
        text += '; axes in line: ' + ', '.join(f'{a} and {b}' for a, b in line)
    if sigma >= SINGULAR_WARN and not line:
        return Finding('singularity', 'ok', text + '; no joint axes in line'), None
    weights = np.abs(v) / float(np.max(np.abs(v)))
    moving = [j for j, w in zip(s.joint_names, weights) if w > 0.3]
    text += (f'; joints {", ".join(moving)} can counter-rotate without moving the tool, and '
             'the tasks do not hold them')
    q, best = nonsingular_nearby(s.model, s.q0, s.q_min, s.q_max)
    data.update(nearby_q0=q.tolist(), nearby_sigma=best)
    moved = float(np.linalg.norm(_place(s.model, q).translation -
                                 _place(s.model, s.q0).translation))
    text += (f'; a nearby posture with the tool axis unchanged: --q0 {_vec(q, 4)} (smallest '
             f'singular value {best:.3f}, the contact point {_mm(moved)} away)')
    status = 'fail' if sigma < SINGULAR_FAIL or line else 'warn'
    return Finding('singularity', status, text), q


def _check_leading_links(s: _Setup, world, data: Dict[str, Any]) -> Finding:
    from impact_qp.core.link_geometry import LinkGeometry
    model = s.model
    frame = _contact_frame(model)
    geometry = LinkGeometry(model.model, s.urdf_text, exclude_joint=frame.parentJoint,
                            exclude_ahead_of=(frame.placement, s.clearance_margin),
                            tool_axis=s.spec.tool_axis)
    st = model.update(s.q0, np.zeros(model.n))
    sup = geometry.support(model.model, model.data, s.n, s.q0, np.zeros(model.n))
    s_tip = float(-s.n @ st.p)
    margins = sorted(zip(s_tip - sup.advance, sup.names))
    simulated = list(world.protruding_links) if world is not None else []
    data.update(link_margins={name: float(m) for m, name in margins},
                simulator_leading=simulated)
    need = s.clearance_margin
    lead = [(m, name) for m, name in margins if m < need - 1e-9]

    def item(m: float, name: str) -> str:
        return f'{name} {_mm(abs(m))} {"behind" if m >= 0 else "ahead of"} it'
    if lead or simulated:
        parts = []
        if lead:
            parts.append("the controller's model: " + ', '.join(item(m, n) for m, n in lead))
        if simulated:
            parts.append('the simulator: ' + ', '.join(simulated) + ' cross the wall at the '
                         'contact point')
        clearance = ('link clearance forbids it from the first step (every QP fails)'
                     if s.link_clearance else 'they strike the wall before the tip')
        return Finding('leading_links', 'fail', f'links lead the contact point towards the '
                       f'wall at q0 (each must stay {_mm(need)} behind it): '
                       f'{"; ".join(parts)}: {clearance}; change q0, the tool axis or the '
                       'contact offset')
    closest = ', '.join(item(m, n) for m, n in margins[:2])
    return Finding('leading_links', 'ok', f'none at q0; the closest: {closest} (each must stay '
                   f'{_mm(need)} behind the contact point)')


def _check_models(s: _Setup, world, data: Dict[str, Any]) -> Optional[Finding]:
    if world is None:
        return None
    world.set_state(s.q0, np.zeros(s.model.n))
    p_sim = world.contact_point()
    p_ctl = _place(s.model, s.q0).translation
    a_sim = world.tool_axis_world()
    a_ctl = _place(s.model, s.q0).rotation @ np.asarray(s.spec.tool_axis)
    dp, da = float(np.linalg.norm(p_sim - p_ctl)), float(np.linalg.norm(a_sim - a_ctl))
    data.update(models_contact_point_gap=dp)
    if world.joint_names != s.joint_names:
        return Finding('models', 'fail', f"the simulator's joints {world.joint_names} are "
                       f"not the controller's {s.joint_names}")
    if dp > MODELS_GAP_MAX or da > MODELS_GAP_MAX:
        return Finding('models', 'fail', f"the simulator's contact point is {_mm(dp)} from "
                       f"the controller's at q0 (tool axes {da:.1e} apart): the two nodes "
                       'would not describe the same arm')
    return Finding('models', 'ok', f"the controller's and the simulator's contact points "
                   f'agree at q0 ({dp:.1e} m), at {_bracket(p_ctl, 3)} m in the world')


def _simulated_world(s: _Setup):
    """The simulator's arm (SimWorld) at q0, with placeholder torque limits where none are
    known (the limits are the limits check's); None with the reason when it cannot load."""
    from sim_bridge.params import world_config
    from sim_bridge.world import SimWorld
    values = dict(s.bridge)
    values['q0'] = [float(v) for v in s.q0]
    values['wall_distance'] = 0.0
    if s.tau_max is None or s.limits_error:
        urdf = np.asarray(s.model.model.effortLimit, dtype=float)
        values['torque_limit'] = [float(v) if 0 < v < 1e300 else 1e6 for v in urdf]
    try:
        return SimWorld(world_config(values)), None
    except ImpactQPError as exc:
        return None, str(exc)


def _check_impulse_start(s: _Setup, ctl: Mapping[str, Any],
                         data: Dict[str, Any]) -> Optional[Finding]:
    """max-impulse only: (24) alone drives the approach, and on a light arm its push can
    lose to the posture task, so that the arm never leaves q0. A dry run of the direct loop
    (this controller and simulator in one process, no ROS) at the farthest wall of the run;
    where the tip does not touch the wall, the same with ``w_impulse`` times
    IMPULSE_WEIGHT_FACTORS, and the first that does is the value to set."""
    if s.task_set != 'max-impulse':
        return None
    from impact_qp.direct import run_direct
    from sim_bridge.params import world_config
    values = dict(s.bridge)
    values['q0'] = [float(v) for v in s.q0]
    values['wall_distance'] = float(max(s.distances))
    if s.tau_max is not None:
        values['torque_limit'] = [float(v) for v in s.tau_max]
    duration = float(values.get('duration_s') or 0.0) or IMPULSE_PROBE_S
    cfg = _controller_config(ctl)
    w0 = float(cfg.w_impulse)

    def strikes(weight: float) -> Tuple[bool, float]:
        cfg.update({'w_impulse': weight})
        run = run_direct(cfg, duration, world_config=world_config(values))
        v = float(np.max(np.abs(run.normal_velocity))) if len(run.normal_velocity) else 0.0
        return bool(run.impacts) and bool(run.impacts[0]['tip_impact']), v
    hit, v_peak = strikes(w0)
    data['impulse_start'] = {'w_impulse': w0, 'strikes': hit, 'peak_speed_mps': v_peak}
    where = f'the wall at {_num(max(s.distances), 3)} m, {_num(duration, 2)} s'
    if hit:
        return Finding('impulse_start', 'ok', f'a dry run (direct loop, {where}) strikes the '
                       f'wall with the tip first at w_impulse {_num(w0)}')
    for factor in IMPULSE_WEIGHT_FACTORS:
        ok, _ = strikes(w0 * factor)
        if ok:
            data['impulse_start']['suggested_w_impulse'] = w0 * factor
            return Finding('impulse_start', 'fail', f'a dry run (direct loop, {where}) never '
                           f'touches the wall: the push of (24) at w_impulse {_num(w0)} loses to '
                           f'the posture task (peak speed {_num(v_peak, 3)} m/s); with '
                           f'-p w_impulse:={_num(w0 * factor)} it strikes')
    return Finding('impulse_start', 'fail', f'a dry run (direct loop, {where}) never touches '
                   f'the wall, up to w_impulse {_num(w0 * IMPULSE_WEIGHT_FACTORS[-1])}: check '
                   'the reach and the posture (kp_posture)')


def check_robot(ctl: Mapping[str, Any], brg: Mapping[str, Any],
                run: bool = False) -> RobotCheck:
    """Every check on one robot description: ``ctl`` and ``brg`` are the two nodes'
    parameters (as :func:`impact_qp.experiment.build_parameters` merges them).

    The reach is checked at the bridge's ``wall_distance``, or where none is fixed, at
    ``wall_distance_min`` and ``wall_distance_max`` (the distances a sweep's seeds draw from),
    or with ``run`` at the one distance the bridge's ``seed`` draws (an experiment).

    Raises:
        ConfigurationError: the description cannot be loaded at all (unknown robot or frame,
            a parameter out of range).

    """
    ctl = dict(ctl)
    if ctl.get('contact_offset') == 'auto':
        ctl['contact_offset'] = auto_contact_offset(ctl)
    brg = dict(brg)
    if 'contact_offset' in ctl:
        brg['contact_offset'] = ctl['contact_offset']
    s = _setup(ctl, brg, run)
    data: Dict[str, Any] = {'joints': s.joint_names, 'q0': s.q0.tolist()}
    findings: List[Finding] = []
    world, error = _simulated_world(s)
    try:
        models = _check_models(s, world, data)
        if models is None:
            models = Finding('models', 'fail', f'the simulator cannot load the arm: {error}')
        findings.append(models)
        findings += _check_limits(s, data)
        axis, axis_ok, facing = _check_tool_axis(s, data)
        gravity, gravity_value = _check_gravity(s, data)
        offset, auto = _check_contact_offset(s, axis_ok, facing, data)
        findings += [axis, gravity, offset]
        findings.append(_check_leading_links(s, world, data))
        reach, d_max = _check_reach(s, data)
        findings.append(reach)
        singular, q_nearby = _check_singularity(s, data)
        findings.append(singular)
    finally:
        if world is not None:
            world.close()
    if all(f.status != 'fail' for f in findings):     # a dry run of a run that can start
        impulse = _check_impulse_start(s, ctl, data)
        if impulse is not None:
            findings.append(impulse)
    if offset.status == 'ok' and axis_ok:
        auto = s.spec.contact_offset        # the given offset is good: keep it
    values = {'--contact-frame': s.spec.contact_frame,
              '--contact-offset': _vec(data.get('auto_offset_for_suggested_axis', auto)),
              '--tool-axis': _vec(facing if not axis_ok else s.spec.tool_axis),
              '--gravity': _vec(gravity_value)}
    if s.tau_max is not None:
        values['--torque-limit'] = _vec(s.tau_max, 3)
    else:
        values['--torque-limit'] = (f"(the arm's, each above "
                                    f'{_vec(np.round(data["torque_floor_q0"], 1), 1)} Nm)')
    values['--q0'] = _vec(q_nearby if singular.status == 'fail' else s.q0, 7)
    if d_max is not None:
        values['--wall-distance'] = f'(at most {_num(d_max, 3)})'
    suggested = data.get('impulse_start', {}).get('suggested_w_impulse')
    if suggested is not None:
        values['-p'] = f'w_impulse:={_num(suggested)}'
    return RobotCheck(robot=s.spec.name, findings=findings, values=values, data=data)
