# SPDX-License-Identifier: BSD-3-Clause
"""The impact-aware task-space controller: one call per control step, no ROS.

Each step: Pinocchio terms at the measured (q, q̇), impact detection from the controller's own
measurements (wrench and approach-velocity jump, never the simulator's ground truth), the task
set of the current phase, assembly of (10) or (23), a proxsuite solve, and the torque
τ* = M q̈* + N − Jᵀ f. A failed solve yields the damped, bounded, rate-limited fallback
τ = g(q) − D q̇ (see :meth:`ImpactController.fallback_torque`) and an explicit status; nothing
here raises on a bad measurement or returns NaN.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import math
import time
from typing import Deque, Dict, List, Optional, Sequence

import numpy as np

from impact_qp.core import tasks as T
from impact_qp.core.config import ControllerConfig
from impact_qp.core.constraints import (friction_cone_generators, link_clearance_inactive,
                                        link_clearance_velocity_damper)
from impact_qp.core.delay import DelayIdentifier, state_after_delay
from impact_qp.core.errors import ConfigurationError, InputError
from impact_qp.core.impact_model import unit_normal
from impact_qp.core.jit import all_finite, kernel
from impact_qp.core.layout import Layout
from impact_qp.core.link_geometry import LinkGeometry
from impact_qp.core.qp import ImpactParameters, ProxQPSolver, QPAssembly
from impact_qp.core.robust import (UncertaintySet, contact_force_threshold,
                                   robust_impulsive_torque_bound_eq20, robust_restitution_eq22)
from impact_qp.core.robots import mount_warning
from impact_qp.core.robot_model import (DynamicsState, JointLimits, RobotModel,
                                        limit_with_override, require_limit)

# The fallback torque moves from the previous command by at most this fraction of each joint's
# torque limit per second (0.1 of the limit per 5 ms period at 200 Hz).
FALLBACK_RATE_PER_S = 20.0
# Bumpless (re)start (start_bumpless): for BUMPLESS_MAX_S of sim time the QP's torque bounds are
# the window previous command ± BUMPLESS_RATE_PER_S dt τ_max, starting from the torque the arm
# receives.
BUMPLESS_RATE_PER_S = 20.0
BUMPLESS_MAX_S = 1.0
BUMPLESS_WIDEN = 5.0


@dataclasses.dataclass
class StepOutput:
    """Everything one control step produces (SI units, joint order of the model)."""

    t: float
    ddq: np.ndarray
    tau: np.ndarray
    status: str                  # 'ok', 'fallback:<reason>'
    qp_status: str
    phase: str                   # 'approach' or 'contact'
    formulation: str
    task_set: str
    predicted_dq_jump: np.ndarray
    predicted_dtau: np.ndarray
    f_qp: np.ndarray
    f_measured: np.ndarray
    normal_velocity: float
    margins: Dict[str, float]
    solve_time_s: float
    step_time_s: float
    iterations: int
    tau_clipped: bool
    impact_detected: bool
    update_time_s: float = 0.0      # Pinocchio terms
    assemble_time_s: float = 0.0    # tasks + constraints + objective (clearance included)
    clearance_time_s: float = 0.0   # of which link clearance: support points and rows

    @property
    def ok(self) -> bool:
        return self.status == 'ok'


class ImpactController:
    """Stateful controller for one arm; reconfigure live with :meth:`configure`."""

    def __init__(self, config: Optional[ControllerConfig] = None,
                 model: Optional[RobotModel] = None) -> None:
        self.config = config or ControllerConfig()
        cfg = self.config
        self.model = model or RobotModel.from_name(
            cfg.robot, cfg.contact_frame or None, cfg.contact_offset or None, cfg.tool_axis,
            cfg.gravity)
        self.n = self.model.n
        # Start-up warnings for the node to log (a rotated base under default gravity).
        self.warnings: List[str] = [w for w in (mount_warning(self.model.spec),) if w]
        self.layout = Layout(self.n, cfg.friction_generators)
        self.link_geometry = self._load_link_geometry() if cfg.link_clearance else None
        self._n_clearance = 1 + (len(self.link_geometry.bodies) if self.link_geometry else 0)
        self._n_delayed = cfg.uncertainty_delay_steps
        # Rows: (7), (8), torque, (16), (17), (20) (n each), λ ≥ 0 (N_c), the separation
        # gate (1), the robust form's delay rows (3n per extra period of delay, allocated
        # whether or not ``robust`` is on, so it can change live), the clearance rows (one
        # per body and the tip's); equality (22) (n).
        self.solver = ProxQPSolver(self.layout.size, self.n,
                                   6 * self.n + self.layout.n_generators + 1 +
                                   3 * self.n * self._n_delayed + self._n_clearance,
                                   eps_abs=cfg.solver_eps_abs, max_iter=cfg.solver_max_iter,
                                   max_iter_in=cfg.solver_max_iter_in)
        self._assembly = QPAssembly(self.layout, self._n_clearance, self._n_delayed)
        self._clearance_buf: Optional[dict] = None
        self._zero_force = np.zeros(3)
        self._zero_force.setflags(write=False)
        self._apply_limits()
        self._refresh_geometry()
        self.counters = {}
        # The last usable measured state and the last commanded torque (model order): what a
        # fallback holds and starts from. Kept across resets (the arm keeps its state).
        self.last_good_state: Optional[DynamicsState] = None
        self.last_tau: Optional[np.ndarray] = None
        # Bumpless window: {'prev': last command, 't0': first step's time} or None.
        self._ramp: Optional[dict] = None
        # The last commands sent, oldest first: the control_delay_steps still in flight, and
        # up to uncertainty_delay_steps more that a longer delay would still be applying.
        self._history: Deque[np.ndarray] = collections.deque(
            maxlen=max(1, cfg.control_delay_steps + cfg.uncertainty_delay_steps))
        # Planned normal accelerations of the last steps (newest last), for impact detection
        # under an unknown delay.
        self._a_n_history: Deque[float] = collections.deque(
            maxlen=1 + cfg.uncertainty_delay_steps)
        self._delayed_states: List[Optional[DynamicsState]] = [None] * self._n_delayed
        self.delay_identifier = DelayIdentifier(self._n_delayed, cfg.dt,
                                                known=cfg.control_delay_steps)
        self.reset(counters=True)
        self.compile_time_s = self._compile_kernels()

    def _compile_kernels(self) -> float:
        """Run the step's code paths once at the start configuration, then forget them; the
        seconds it took.

        The kernels (:mod:`impact_qp.core.jit`) compile at their first call, one variant per
        kind of argument (a view or a whole array, a read-only one): a path first taken in
        a running loop (the generic QP after a live change, the robust form's delay rows)
        would stall that step for the compile, up to seconds, or the load from numba's cache.
        Here each path runs once: both formulations, the printed (16)-(17), a rebuild and an
        in-place assembly, the delay rows, a contact force, the tasks with kernels. Everything
        the steps changed is reset (a new assembly, the solver's warm start, the counters, the
        last command): the controller starts as if they had not run.
        """
        t0 = time.perf_counter()
        cfg = self.config
        formulation, uncertainty, literal = cfg.formulation, self.uncertainty, \
            self._imp.literal_eq16_17
        q, dq = self.model.neutral(), np.zeros(self.n)
        if self._n_delayed and uncertainty is None:
            self.uncertainty = UncertaintySet()       # the delay rows' path
        try:
            k = 0
            imp = self._imp
            for cfg.formulation, imp.literal_eq16_17, steps in (
                    ('impact-aware', False, 3), ('generic', False, 2), ('impact-aware', True, 2),
                    ('impact-aware', False, 1)):
                for _ in range(steps):
                    force = -self._n * (2.0 * self.contact_threshold) if k % 2 else None
                    self.step(k * cfg.dt, q, dq, force)
                    k += 1
            # the tasks with kernels, whether or not this configuration's task lists hold them
            st, size = self.last_good_state, self.layout.size
            for task in (T.OrientationTask(1.0, 1.0, 1.0), T.PostureTask(1.0, 1.0, 1.0),
                         T.PlaneTranslationTask(1.0, 1.0, 1.0, self._tangents)):
                rows = task.rows or self.n
                task.least_squares(self.layout, st, out=(np.zeros((rows, size)), np.zeros(rows)))
        finally:
            cfg.formulation, self.uncertainty = formulation, uncertainty
            self._imp.literal_eq16_17 = literal
            self._assembly = QPAssembly(self.layout, self._n_clearance, self._n_delayed)
            self._clearance_buf = None
            self._delayed_states = [None] * self._n_delayed
            self.last_good_state = self.last_tau = None
            self._ramp = None
            self.reset(counters=True)
            self.solver.solves = self.solver.retries = 0
        return time.perf_counter() - t0

    # ----------------------------------------------------------------- configuration
    READ_ONLY = frozenset({'robot', 'contact_frame', 'contact_offset', 'tool_axis', 'gravity',
                           'control_delay_steps', 'uncertainty_delay_steps', 'joints',
                           'control_rate_hz', 'friction_generators', 'link_clearance'})

    def check(self, **values) -> ControllerConfig:
        """Validate a live change as a whole; return the candidate configuration.

        Nothing is changed: every value, the limits they give (capped at the URDF's), the
        impact model and the task caches are computed from a copy. Raises ConfigurationError
        naming the first bad parameter, its value and what is valid.
        """
        bad = self.READ_ONLY.intersection(values)
        if bad:
            raise ConfigurationError(f'{", ".join(sorted(bad))} cannot change while running')
        candidate = copy.deepcopy(self.config)
        candidate.update(values)
        _, dtau = self._limits_for(candidate)
        self._geometry_for(candidate, dtau)
        return candidate

    def configure(self, **values) -> None:
        """Change parameters live: all or nothing (nothing changes if any value is invalid)."""
        candidate = self.check(**values)
        limits, dtau = self._limits_for(candidate)
        geometry = self._geometry_for(candidate, dtau)
        # Commit: nothing below raises.
        for name, value in candidate.as_dict().items():
            setattr(self.config, name, value)
        self._commit_limits(limits, dtau)
        self.solver.max_iter = self.config.solver_max_iter
        self.solver.max_iter_in = self.config.solver_max_iter_in
        self.solver.eps_abs = self.config.solver_eps_abs
        self._commit_geometry(geometry)
        if 'wall_normal' in values or 'formulation' in values:
            self.solver.reset()

    _limit_names = ('torque_limit', 'velocity_limit', 'position_limit_lower',
                    'position_limit_upper', 'impulsive_torque_max')

    def urdf_limits(self) -> Dict[str, np.ndarray]:
        """The robot description's limits per parameter name (model joint order)."""
        urdf = self.model.model
        return {'torque_limit': np.asarray(urdf.effortLimit, dtype=float).copy(),
                'velocity_limit': np.asarray(urdf.velocityLimit, dtype=float).copy(),
                'position_limit_lower': np.asarray(urdf.lowerPositionLimit, float).copy(),
                'position_limit_upper': np.asarray(urdf.upperPositionLimit, float).copy()}

    def _limits_for(self, cfg: ControllerConfig):
        """({tau_max, dq_max, q_min, q_max}, δτ bound) of a configuration, or raise.

        An override may only tighten the URDF's limit: a larger |τ| or |q̇| bound, a lower
        q_min or a higher q_max than the URDF's is rejected with the URDF value in the reason.
        Where the URDF has no limit (0, missing or infinite), any valid override is accepted.
        """
        urdf, names = self.urdf_limits(), self.model.joint_names
        out = {}
        for name, key in (('torque_limit', 'tau_max'), ('velocity_limit', 'dq_max'),
                          ('position_limit_lower', 'q_min'),
                          ('position_limit_upper', 'q_max')):
            out[key] = limit_with_override(name, urdf[name], getattr(cfg, name), names)
        for key, name in (('tau_max', 'torque_limit'), ('dq_max', 'velocity_limit')):
            require_limit(name, out[key], names)
        if np.any(out['q_min'] >= out['q_max']):
            i = int(np.argmax(out['q_min'] >= out['q_max']))
            raise ConfigurationError(
                f'position_limit_lower must be below position_limit_upper for every joint; '
                f'{names[i]}: {out["q_min"][i]:g} >= {out["q_max"][i]:g} rad')
        dtau = np.asarray(cfg.impulsive_torque_max, dtype=float)
        if dtau.size == 1:
            dtau = np.full(self.n, float(dtau[0]))
        if dtau.shape != (self.n,):
            raise ConfigurationError(f'impulsive_torque_max needs 1 or {self.n} values, got '
                                     f'{dtau.size}')
        return out, dtau

    def _commit_limits(self, limits: Dict[str, np.ndarray], dtau: np.ndarray) -> None:
        self.model.set_limits(**limits)
        self.dtau_max = dtau

    def _apply_limits(self) -> None:
        self._commit_limits(*self._limits_for(self.config))

    def reset(self, counters: bool = False) -> None:
        """Back to the approach phase; the next state sets the held orientation and plane.

        Counters (steps, QP failures, ...) are kept unless ``counters`` is true.
        """
        self.phase = 'approach'
        self.t_impact: Optional[float] = None
        # Reach s = −nᵀp of the wall, estimated from where the tip was while the measured force
        # said it touched (the largest such reach: the tip cannot pass the wall); None until
        # the force has risen once.
        self.wall_reach: Optional[float] = None
        self.reference: Optional[DynamicsState] = None
        self._prev: Optional[dict] = None
        # No contact force inferred since the reset: the admittance's set point is f* until
        # the first step infers one (see _feed_admittance).
        self._f_qp: Optional[np.ndarray] = None
        self._contact_since: Optional[float] = None
        self._admittance: Optional[T.AdmittanceTask] = None
        self._task_cache = {}
        self.solver.reset()
        # The simulator empties its delay line on a reset too, and holds until it refills.
        self._history.clear()
        self._a_n_history.clear()
        if hasattr(self, 'delay_identifier'):
            self.delay_identifier.reset()
        self._delay_wall: Optional[float] = None      # the wall's reach s for the roll-forward
        if counters or not self.counters:
            self.impacts_detected = 0
            self.counters = {'steps': 0, 'qp_failures': 0, 'qp_cold_retries': 0,
                             'separation_gate_steps': 0, 'fallback_steps': 0,
                             'tau_clipped_steps': 0, 'bad_input': 0, 'ramp_steps': 0,
                             'ramp_widened': 0, 'delay_identified': None}

    def start_bumpless(self, effort: Optional[Sequence[float]] = None) -> bool:
        """Make the next commands continuous with the torque the arm receives.

        From the next step and for BUMPLESS_MAX_S of sim time, the torque limits of (9)/(21)
        become the window τ_prev ± BUMPLESS_RATE_PER_S dt τ_max around the previous command,
        starting from ``effort`` (the measured joint torque, model order; else the last command
        of this controller). The QP plans with the window, so its accelerations, its
        predicted approach velocity (impact detection) and the impact constraints all see the
        torque actually commanded; a clip after the solve would break all three. Fallbacks
        move from the same previous command. Returns False (no window) when neither torque is
        known. A departure from the paper, which starts from rest with no torque history.
        """
        start = self._usable_torque(effort)
        if start is None:
            start = self._usable_torque(self.last_tau)
        if start is None:
            self._ramp = None
            return False
        lim = self.model.limits.tau_max
        self._ramp = {'prev': np.clip(start, -lim, lim), 't0': None}
        return True

    def _usable_torque(self, tau) -> Optional[np.ndarray]:
        """``tau`` as a flat array if it is one finite torque per joint, else None."""
        if tau is None:
            return None
        tau = np.asarray(tau, dtype=float).reshape(-1)
        return tau if tau.shape == (self.n,) and np.all(np.isfinite(tau)) else None

    @property
    def bumpless_active(self) -> bool:
        return self._ramp is not None

    def _step_limits(self, t: float) -> List[JointLimits]:
        """The limits to try in turn this step: outside a bumpless start the robot's; during
        one the window, then a window BUMPLESS_WIDEN times as wide (capped at half the limit
        per step), then the robot's limits, each used only where the narrower one is
        infeasible."""
        ramp, limits = self._ramp, self.model.limits
        if ramp is None:
            return [limits]
        if ramp['t0'] is None:
            ramp['t0'] = t
        if t - ramp['t0'] > BUMPLESS_MAX_S:
            self._ramp = None
            return [limits]
        self.counters['ramp_steps'] += 1
        half = BUMPLESS_RATE_PER_S * self.config.dt * limits.tau_max
        wide = np.minimum(BUMPLESS_WIDEN * half, 0.5 * limits.tau_max)
        return [limits.torque_window(ramp['prev'], half),
                limits.torque_window(ramp['prev'], wide), limits]

    def _load_link_geometry(self) -> LinkGeometry:
        """Collision points of the links, less the tool shapes at the contact point."""
        model = self.model
        frame = model.model.frames[model.contact_frame_id]
        from impact_qp.core.robots import prepared_urdf_text
        return LinkGeometry(model.model, prepared_urdf_text(model.spec),
                            exclude_joint=frame.parentJoint,
                            exclude_ahead_of=(frame.placement, self.config.clearance_margin),
                            tool_axis=model.spec.tool_axis)

    def _clearance_rows(self, st: DynamicsState, touching: bool):
        """Link-clearance rows (departure, see constraints.link_clearance_velocity_damper).

        Before the wall has been seen the reference is the contact point itself (no link may
        lead it towards the wall); afterwards it is the wall estimate, and in the approach
        phase the contact point gets a row too (margin 0), so the arm stops pushing into a
        wall it knows and re-contacts arrive slowly.
        """
        cfg = self.config
        out = self._assembly.clearance_rows
        if self.link_geometry is None or cfg.formulation != 'impact-aware':
            return link_clearance_inactive(self.layout, self._n_clearance, out=out)
        n = self._n
        s_tip = float(-n @ st.p)
        if touching:
            self.wall_reach = s_tip if self.wall_reach is None else max(self.wall_reach, s_tip)
        sup = self.link_geometry.support(self.model.model, self.model.data, n, st.q, st.dq)
        m = self._n_clearance
        buf = self._clearance_buf
        if buf is None or buf['margin_value'] != cfg.clearance_margin:
            margin = np.full(m, cfg.clearance_margin)
            margin[-1] = 0.0
            buf = self._clearance_buf = {
                'margin_value': cfg.clearance_margin, 'margin': margin, 's': np.empty(m),
                'rows': np.empty((m, self.n)), 'drift': np.empty(m),
                'active': np.ones(m, dtype=bool)}
        # the bodies' support points, then the contact point
        s, rows, drift, active = buf['s'], buf['rows'], buf['drift'], buf['active']
        s[:-1], s[-1] = sup.advance, s_tip
        rows[:-1] = sup.rows
        tip_rows = rows[-1]
        np.matmul(-n, st.J, out=tip_rows)
        tip_drift = float(-n @ st.dJ_dq)
        drift[:-1], drift[-1] = sup.drift, tip_drift
        margin = buf['margin']
        if self.wall_reach is None:
            active[-1] = False
            ref, ref_rows, ref_drift = s_tip, tip_rows, tip_drift
        else:
            active[-1] = self.phase == 'approach'
            ref, ref_rows, ref_drift = self.wall_reach, None, 0.0
        return link_clearance_velocity_damper(
            self.layout, s, rows, drift, st.dq, ref, ref_rows, ref_drift, margin,
            cfg.clearance_time_constant_s, cfg.clearance_influence, cfg.dt, active, out=out)

    # ----------------------------------------------------------------- helpers
    @property
    def normal(self) -> np.ndarray:
        return self._n

    def impact_parameters(self) -> ImpactParameters:
        return self._imp

    def _geometry_for(self, cfg: ControllerConfig, dtau: np.ndarray) -> dict:
        """What depends only on parameters (n, K, tangent axes, impact model), computed."""
        normal = unit_normal(cfg.wall_normal).copy()
        normal.setflags(write=False)      # shared by the tasks and the impact model
        unc = UncertaintySet.of(cfg)
        return {
            'uncertainty': unc,
            'contact_threshold': contact_force_threshold(cfg.contact_force_threshold, unc),
            '_n': normal,
            '_K': friction_cone_generators(normal, cfg.friction_mu, cfg.friction_generators),
            '_tangents': T.tangent_axes(normal),
            '_imp': ImpactParameters(normal=normal,
                                     restitution_max=robust_restitution_eq22(
                                         cfg.restitution_max, unc),
                                     impact_duration=cfg.impact_duration_s,
                                     dtau_max=robust_impulsive_torque_bound_eq20(dtau, unc),
                                     mu=cfg.friction_mu, n_generators=cfg.friction_generators,
                                     jump_model=cfg.jump_model,
                                     literal_eq16_17=cfg.literal_eq16_17),
            '_reg': T.Regularization(cfg.reg_ddq, cfg.reg_dq_jump, cfg.reg_lambda)}

    def _commit_geometry(self, geometry: dict) -> None:
        for name, value in geometry.items():
            setattr(self, name, value)
        self._task_cache = {}

    def _refresh_geometry(self) -> None:
        """Cache what depends only on parameters: n, K, the tangent axes."""
        self._commit_geometry(self._geometry_for(self.config, self.dtau_max))

    def _tasks_for(self, phase: str) -> List[T.Task]:
        """Task objects of a phase, built once per configuration and phase references."""
        cached = self._task_cache.get(phase)
        if cached is not None:
            return cached
        cfg, n, ref = self.config, self._n, self.reference
        names = cfg.contact_tasks if phase == 'contact' else cfg.approach_tasks
        out: List[T.Task] = []
        for name in names:
            if name == 'orientation':
                out.append(T.OrientationTask(cfg.w_orientation, cfg.kp_orientation,
                                             cfg.kd_orientation, ref.R))
            elif name == 'plane':
                out.append(T.PlaneTranslationTask(cfg.w_plane, cfg.kp_plane, cfg.kd_plane,
                                                  self._tangents, self._plane_point))
            elif name == 'max_normal_velocity':
                out.append(T.MaximizeNormalVelocityTask(cfg.w_normal_velocity, n))
            elif name == 'normal_velocity':
                out.append(T.NormalVelocityTask(cfg.w_normal_velocity, n,
                                                cfg.normal_velocity_desired, cfg.kv_normal))
            elif name == 'impulse':
                out.append(T.ImpulseMaximizationTask(cfg.w_impulse, n, cfg.impulse_v_floor))
            elif name == 'force':
                out.append(T.ContactForceTask(cfg.w_force, self._K, cfg.desired_force * n))
            elif name == 'admittance':
                adm = T.AdmittanceTask(cfg.w_admittance, n, cfg.admittance_kv,
                                       cfg.admittance_kf, cfg.admittance_ki,
                                       cfg.admittance_v_max)
                if self._admittance is not None:
                    adm.integral = self._admittance.integral
                self._admittance = adm
                out.append(adm)
            elif name == 'posture':
                out.append(T.PostureTask(cfg.w_posture, cfg.kp_posture, cfg.kd_posture,
                                         ref.q if cfg.kp_posture > 0 else None))
        self._task_cache[phase] = out
        return out

    def _feed_admittance(self, t: float, f_meas: np.ndarray, touching: bool) -> None:
        adm, cfg = self._admittance, self.config
        if adm is None or self.phase != 'contact':
            return
        gate = (self._contact_since is not None and
                t - self._contact_since >= cfg.contact_gate_s)
        # Set point: f_QP inferred at the previous step while touching (Sec. IV-C); f* itself
        # while the tip is off the wall (f_QP is then zero), so the arm comes back to it, and
        # at the first step after a reset, which has no previous step: a zero set point there
        # (reset on the wall) pulled the arm back for a step, to 0.80 f* (test_bumpless.py).
        use_qp = 'force' in cfg.contact_tasks and touching and self._f_qp is not None
        target = self._f_qp if use_qp else cfg.desired_force * self._n
        adm.update_force(f_meas, target, cfg.dt, gate)

    def _detect_impact(self, t: float, st: DynamicsState, f_meas: np.ndarray) -> bool:
        """An impact at this step: the normal force above its threshold, or an approach
        velocity that departs from its one-step prediction.

        The prediction is v_n of the previous step plus Δt times the normal acceleration the
        command acting since then planned. Nominally that is the previous step's command;
        under the robust form's unknown delay it may be any of the last 1 + d_max commands,
        and a jump is reported only when the velocity departs from every one of them (a
        command that is simply late is not an impact).
        """
        cfg = self.config
        f_n = float(self.normal @ f_meas)
        if f_n > max(cfg.impact_force_threshold, self.contact_threshold):
            return True
        prev = self._prev
        # The velocity test needs exactly one control period since the previous step: a state
        # repeated at the same time (a simulator republishing while it waits) or after a gap
        # says nothing about a jump.
        if prev is None or not 0.5 * cfg.dt < t - prev['t'] < 1.5 * cfg.dt:
            return False
        v = T.approach_velocity(st, self.normal)
        open_delays = (self.uncertainty is not None and self._n_delayed and
                       self.delay_identifier.identified is None)
        if open_delays and len(self._a_n_history) <= self._n_delayed:
            # A longer delay would still be applying a command from before the history (the
            # bridge's hold at a start): nothing to predict the velocity from.
            return False
        candidates = self._a_n_history if open_delays else (prev['a_n'],)
        return min(abs(v - (prev['v_n'] + cfg.dt * a)) for a in candidates) > \
            cfg.impact_velocity_jump_threshold

    # ----------------------------------------------------------------- main step
    def step(self, t: float, q: Sequence[float], dq: Sequence[float],
             f_measured: Optional[Sequence[float]] = None) -> StepOutput:
        """One control step at time t [s] from the measured state and contact force.

        With ``control_delay_steps`` k > 0 (the commands reach the arm k periods late), the
        step plans from the state at t + kΔt instead, rolled forward through the k commands
        still in flight (:func:`impact_qp.core.delay.state_after_delay`; not in the paper).
        In the robust form with ``uncertainty_delay_steps`` d_max > 0, the states at
        t + (k + d)Δt, d = 1..d_max, rolled forward through the k + d last commands, get
        (16), (17), (20) of their own
        (:func:`~impact_qp.core.constraints.impact_limits_after_delay`).
        """
        cfg = self.config
        robust = self.uncertainty is not None and self._n_delayed > 0
        ident = self.delay_identifier
        t_measured = t
        delayed: List[Optional[DynamicsState]] = [None] * self._n_delayed
        history = list(self._history)
        qa = dqa = fa = None
        try:
            qa = np.asarray(q, dtype=float).reshape(-1)
            dqa = np.asarray(dq, dtype=float).reshape(-1)
            fa = np.zeros(3) if f_measured is None else \
                np.asarray(f_measured, dtype=float).reshape(-1)
            self.model.check_state(qa, dqa)
            usable = fa.shape == (3,) and all_finite(fa)
        except InputError:
            usable = False                 # the step below reports the bad state
        touching = usable and float(self._n @ fa) > self.contact_threshold
        extra = None
        if robust:
            before = ident.identified
            extra = ident.observe(t, dqa, usable and not touching and self.phase == 'approach')
            if extra is not None and before is None:
                self.counters['delay_identified'] = extra
                self._a_n_history.clear()      # planned from another state from here on
                self._prev = None
        # Planned from the state after the known delay, and after the identified extra one.
        k = cfg.control_delay_steps + (extra or 0)
        if usable and (k > 0 or (robust and extra is None)):
            if robust and extra is None:
                for d in range(1, self._n_delayed + 1):
                    if len(history) < k + d:
                        break
                    qd, dqd, self._delay_wall = state_after_delay(
                        self.model, qa, dqa, history[-(k + d):], cfg.dt, self._n,
                        self._delay_wall, touching)
                    delayed[d - 1] = self.model.update(qd, dqd, checked=True)
            if k > 0 and len(history) >= k:
                q, dq, self._delay_wall = state_after_delay(
                    self.model, qa, dqa, history[-k:], cfg.dt, self._n, self._delay_wall,
                    touching)
                t = t + k * cfg.dt
        self._delayed_states = delayed
        out = self._step_now(t, q, dq, f_measured)
        if robust:
            ident.record(out.ddq, out.ok)
        if cfg.control_delay_steps > 0 or self._n_delayed:
            self._history.append(np.array(out.tau, dtype=float))
        if k > 0:
            out.t = t_measured      # reported against the state it answers
        return out

    def _step_now(self, t: float, q: Sequence[float], dq: Sequence[float],
                  f_measured: Optional[Sequence[float]] = None) -> StepOutput:
        """One control step at time t [s] from the (measured or predicted) state.

        f_measured is the force the environment exerts on the robot at the contact point, in
        world axes [N]. A malformed measurement is reported (status 'fallback:bad_input') with
        a zero-acceleration, gravity-compensating command when the state itself is unusable.
        """
        t_start = time.perf_counter()
        cfg = self.config
        self.counters['steps'] += 1
        q = np.asarray(q, dtype=float).reshape(-1)
        dq = np.asarray(dq, dtype=float).reshape(-1)
        f_meas = np.zeros(3) if f_measured is None else np.asarray(f_measured, float).reshape(-1)
        try:
            self.model.check_state(q, dq)
        except InputError as exc:
            self.counters['bad_input'] += 1
            return self._fallback(t, None, f'bad_input: {exc}', t_start)
        if f_meas.shape != (3,) or not math.isfinite(float(f_meas @ f_meas)) or \
                float(f_meas @ f_meas) > cfg.max_force_magnitude ** 2:
            self.counters['bad_input'] += 1
            f_meas = np.zeros(3)
        st = self.model.update(q, dq, checked=True)
        self.last_good_state = st
        t_update = time.perf_counter()
        f_n = float(self.normal @ f_meas)
        touching = f_n > self.contact_threshold
        if self.reference is None:
            self.reference = st
            self._plane_point = st.p.copy()
            self._task_cache = {}
            if touching and cfg.contact_tasks and self.phase == 'approach':
                # Started or reset with the tip on the wall: the impact is behind us.
                self.phase = 'contact'
                self.t_impact = t
        if touching:
            if self._contact_since is None:
                self._contact_since = t
        else:
            self._contact_since = None
        impact = self.phase == 'approach' and self._detect_impact(t, st, f_meas)
        if impact:
            self.impacts_detected += 1
            self.t_impact = t
            if cfg.contact_tasks:
                self.phase = 'contact'
                self._plane_point = st.p.copy()
                self._task_cache.pop('contact', None)
        # The contact force K λ is a decision variable only while the tip measurably touches:
        # in a bounce (or right after a reset) a force the wall cannot exert would enter the
        # torque of (21) and make the real acceleration, hence the next impact, differ from
        # the one (20) and (22) were written for.
        contact = self.phase == 'contact' and touching
        tasks = self._tasks_for(self.phase)
        self._feed_admittance(t, f_meas, touching)
        band_ok = True
        if cfg.impact_band:
            s = float(-self._n @ st.p)
            band_ok = cfg.impact_band[0] <= s <= cfg.impact_band[1]
        t_clearance = time.perf_counter()
        clearance = self._clearance_rows(st, touching)
        t_clearance = time.perf_counter() - t_clearance
        windows = self._step_limits(t)
        for limits in windows:
            prob = self._assembly.assemble(self.layout, st, limits, cfg.dt, tasks, self._reg,
                                           self._imp, cfg.formulation, contact, f_meas,
                                           band_ok, self._K, clearance=clearance,
                                           delayed=self._delayed_states)
            t_assemble = time.perf_counter()
            res = self.solver.solve(prob)
            if res.retried:
                self.counters['qp_cold_retries'] += 1
            if (not res.ok and cfg.separation_gate and cfg.formulation == 'impact-aware' and
                    T.approach_velocity(st, self._n) < -cfg.separation_velocity):
                # Departure from the paper, only where its QP fails: the contact point
                # recedes, so no impact can happen at the next step if it keeps receding;
                # solve again with (16), (17), (20) replaced by that condition
                # (constraints.no_approach_next_step).
                self.counters['separation_gate_steps'] += 1
                prob = self._assembly.assemble(self.layout, st, limits, cfg.dt, tasks,
                                               self._reg, self._imp, cfg.formulation,
                                               contact, f_meas, band_ok, self._K,
                                               separating=True, clearance=clearance,
                                               delayed=self._delayed_states)
                res = self.solver.solve(prob)
            if res.ok:
                break
            if limits is not windows[-1]:
                # The bumpless window made the step infeasible (a one-step QP cannot brake
                # in time within it): the impact and limit constraints come first.
                self.counters['ramp_widened'] += 1
        if not res.ok:
            self.counters['qp_failures'] += 1
            out = self._fallback(t, st, f'qp:{res.status}', t_start, res.status)
            out.margins = {}
            out.solve_time_s = res.solve_time_s
            out.iterations = res.iterations
            return out

        ddq, dq_jump, lam = self.layout.split(res.x)
        tau, f_qp, dtau = np.empty(self.n), np.empty(3), np.empty(self.n)
        # generic (9): the measured force (zero off contact); impact-aware (21): f_QP = K λ
        measured = cfg.formulation == 'generic'
        clipped, a_n = command_torque(st.M, st.N, st.J, st.dJ_dq, self._K, self.normal,
                                      res.x, self.n, f_meas if contact else self._zero_force,
                                      measured, self.model.limits.tau_max,
                                      cfg.impact_duration_s, tau, f_qp, dtau)
        if clipped:
            self.counters['tau_clipped_steps'] += 1
        if self._ramp is not None:
            # within the window up to the solver's tolerance; exactly within it from here
            tau = np.clip(tau, limits.tau_min, limits.tau_max)
            self._ramp['prev'] = tau
        self.last_tau = tau
        self._f_qp = f_qp
        v_n = T.approach_velocity(st, self.normal)
        self._prev = {'t': t, 'v_n': v_n, 'a_n': a_n}
        self._a_n_history.appendleft(a_n)
        return StepOutput(
            t=t, ddq=ddq, tau=tau, status='ok', qp_status=res.status, phase=self.phase,
            formulation=cfg.formulation, task_set=cfg.task_set,
            predicted_dq_jump=dq_jump,          # views of res.x, a fresh array every solve
            predicted_dtau=dtau, f_qp=f_qp,
            f_measured=f_meas, normal_velocity=v_n,
            margins=prob.margins(res.x, slack=res.slack, eq_residual=res.eq_residual),
            solve_time_s=res.solve_time_s, step_time_s=time.perf_counter() - t_start,
            iterations=res.iterations, tau_clipped=clipped, impact_detected=impact,
            update_time_s=t_update - t_start, assemble_time_s=t_assemble - t_update,
            clearance_time_s=t_clearance)

    def fallback_torque(self, st: Optional[DynamicsState],
                        previous: Optional[np.ndarray] = None) -> np.ndarray:
        """Damped, bounded, rate-limited hold torque (model order); never NaN.

        τ = g(q) − clip(D q̇, ±r τ_max) with D = ``fallback_damping`` and r =
        ``fallback_damping_max_ratio`` (an absurd q̇ cannot saturate the joints), clipped to
        ±τ_max and moved from ``previous`` (default: the last command) by at most
        ``FALLBACK_RATE_PER_S`` τ_max dt. Without a usable state the last good one is used;
        without any, ``previous`` (e.g. the measured effort) is held, never zero torque
        under gravity unless nothing at all is known.
        """
        lim = self.model.limits.tau_max
        st = st if st is not None else self.last_good_state
        start = self._usable_torque(previous if previous is not None else self.last_tau)
        if st is None:
            tau = np.zeros(self.n) if start is None else start.copy()
        else:
            cap = self.config.fallback_damping_max_ratio * lim
            dq = np.where(np.isfinite(st.dq), st.dq, 0.0)
            damping = np.clip(self.config.fallback_damping * dq, -cap, cap)
            tau = st.g - damping
        tau = np.clip(np.where(np.isfinite(tau), tau, 0.0), -lim, lim)
        if start is not None:
            step = FALLBACK_RATE_PER_S * self.config.dt * lim
            tau = np.clip(tau, start - step, start + step)
        return np.clip(tau, -lim, lim)

    def _fallback(self, t: float, st: Optional[DynamicsState], reason: str, t_start: float,
                  qp_status: str = 'not_run') -> StepOutput:
        self.counters['fallback_steps'] += 1
        tau = self.fallback_torque(st, None if self._ramp is None else self._ramp['prev'])
        if self._ramp is not None:
            self._ramp['prev'] = tau
        self.last_tau = tau
        ddq = np.zeros(self.n) if st is None else st.M_inv @ (tau - st.N)
        v_n = 0.0 if st is None else T.approach_velocity(st, self.normal)
        self._prev = None
        self._a_n_history.clear()
        zeros = np.zeros(self.n)
        return StepOutput(
            t=t, ddq=ddq, tau=tau, status='fallback:' + reason, qp_status=qp_status,
            phase=self.phase, formulation=self.config.formulation,
            task_set=self.config.task_set, predicted_dq_jump=zeros, predicted_dtau=zeros,
            f_qp=np.zeros(3), f_measured=np.zeros(3), normal_velocity=v_n, margins={},
            solve_time_s=0.0, step_time_s=time.perf_counter() - t_start, iterations=0,
            tau_clipped=False, impact_detected=False)


@kernel
def command_torque(M, N, J, dJ_dq, K, normal, x, n, f_fixed, use_fixed, tau_max,
                   impact_duration, tau, f_qp, dtau):
    """The command of a solution x = [q̈*, δq̇, λ]: τ* = M q̈* + N − Jᵀ f into ``tau``, clipped
    to ±τ_max, with f = ``f_fixed`` if ``use_fixed`` (the generic QP's measured force), else
    the QP's contact force f_QP = K λ (into ``f_qp`` either way); the impulsive torque
    M δq̇ / δt the jump predicts into ``dtau``. Returns (whether τ* exceeded τ_max beyond
    round-off, the planned normal acceleration −nᵀ (J q̈* + J̇ q̇))."""
    for r in range(3):
        acc = 0.0
        for k in range(K.shape[1]):
            acc += K[r, k] * x[2 * n + k]
        f_qp[r] = acc
    f = f_fixed if use_fixed else f_qp
    clipped = False
    for j in range(n):
        acc = 0.0
        jump = 0.0
        for k in range(n):
            acc += M[j, k] * x[k]
            jump += M[j, k] * x[n + k]
        value = acc + N[j] - (J[0, j] * f[0] + J[1, j] * f[1] + J[2, j] * f[2])
        if abs(value) > tau_max[j] * (1 + 1e-9):          # beyond round-off
            clipped = True
        tau[j] = min(max(value, -tau_max[j]), tau_max[j])
        dtau[j] = jump / impact_duration
    a_n = 0.0
    for r in range(3):
        acc = dJ_dq[r]
        for k in range(n):
            acc += J[r, k] * x[k]
        a_n -= normal[r] * acc
    return clipped, a_n
