# SPDX-License-Identifier: BSD-3-Clause
"""Every tunable of the controller, declared once: type, default, range, live or not, meaning.

The ROS node declares its parameters from :data:`CONTROLLER_PARAMS`; the README's parameter table
is generated from it; the core reads a :class:`ControllerConfig` built from the same list, so the
three can never disagree. The checks of single values are :mod:`impact_qp.core.params`' (the
machinery every node's table shares, re-exported here); the checks across parameters are here.
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Mapping, Tuple

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.params import (ParamSpec, _check_range, _p, by_name,  # noqa: F401
                                   check_not_above, defaults, load_param_file, markdown_table,
                                   validate, validate_all)

TASK_NAMES = ('orientation', 'plane', 'max_normal_velocity', 'normal_velocity', 'impulse',
              'force', 'admittance', 'posture')
# Longest accepted task list: every task once is 8; a list is checked before its names, so an
# absurd length (1e5 entries) is rejected at once.
MAX_TASKS = 16


def _task_list(spec: ParamSpec, value: List[str]) -> List[str]:
    """The extra check of a task list (``approach_tasks``, ``contact_tasks``)."""
    # [''] is how an empty list is written where the type must be explicit (YAML, -p).
    value = [v for v in value if v]
    if len(value) > MAX_TASKS:
        raise ConfigurationError(f'{spec.name}: {len(value)} tasks, at most {MAX_TASKS} '
                                 f'allowed (each of {", ".join(TASK_NAMES)} at most once)')
    unknown = [v for v in value if v not in TASK_NAMES]
    if unknown:
        raise ConfigurationError(f'{spec.name}: unknown task(s) {unknown}; valid: '
                                 f'{", ".join(TASK_NAMES)}')
    repeated = sorted({v for v in value if value.count(v) > 1})
    if repeated:
        raise ConfigurationError(f'{spec.name}: task(s) {repeated} listed more than once; '
                                 f'each of {", ".join(TASK_NAMES)} at most once')
    return value


CONTROLLER_PARAMS: Tuple[ParamSpec, ...] = (
    # --- model (read-only) ---
    _p('robot', 'string', 'ur5', 'example-robot-data name (ur5, ur3, ur10, panda) or URDF path',
       live=False),
    _p('contact_frame', 'string', '', 'frame carrying the contact point; empty = the robot '
       "registry's default", live=False),
    _p('contact_offset', 'double_array', [], 'contact point in contact_frame [m] (3 values; '
       'empty = registry default)', live=False),
    _p('tool_axis', 'double_array', [0.0, 0.0, 1.0], 'direction the tool faces, in '
       'contact_frame (normalised); the start-up check warns when it does not face the wall',
       live=False, length=3, constraints='nonzero'),
    _p('gravity', 'double_array', [0.0, 0.0, -9.81], 'gravity in the world frame (the URDF '
       'root link) [m/s^2]', live=False, length=3),
    _p('joints', 'string_array', [], 'joint order of published commands; empty = model order',
       live=False),
    _p('control_delay_steps', 'int', 0, 'control periods between a state and the moment its '
       'command acts on the arm; k > 0 plans from the state k periods ahead, rolled forward '
       'through the commands in flight (not in the paper; docs/departures.md)', live=False,
       low=0, high=100),
    _p('control_rate_hz', 'double', 200.0, 'control rate; Δt = 1/rate [Hz]', live=False,
       low=10.0, high=5000.0),
    _p('friction_generators', 'int', 4, 'N_c, generators of the friction cone (fixes the QP '
       'size)', live=False, low=3, high=16),
    # --- formulation and task set (live) ---
    _p('formulation', 'string', 'impact-aware', 'generic QP (10) or impact-aware QP (23)',
       choices=('generic', 'impact-aware')),
    _p('task_set', 'string', 'feasibility', 'scenario label reported in the status',
       choices=('feasibility', 'stabilization', 'max-impulse', 'custom')),
    _p('approach_tasks', 'string_array', ['orientation', 'plane', 'max_normal_velocity',
                                          'posture'],
       f'tasks before impact detection: each of {", ".join(TASK_NAMES)} at most once '
       f'(at most {MAX_TASKS} entries)', check=_task_list),
    _p('contact_tasks', 'string_array', [], 'tasks after impact detection, same names and rules '
       'as approach_tasks (empty = keep the approach tasks, the controller stays unaware of the '
       'impact)', check=_task_list),
    # --- impact model (live) ---
    _p('wall_normal', 'double_array', [-1.0, 0.0, 0.0], 'outward unit normal of the surface, '
       'towards the robot (world axes); the wall position is unknown', length=3),
    _p('restitution_min', 'double', 0.0, 'lower bound of the restitution interval', low=0.0,
       high=1.0),
    _p('restitution_max', 'double', 0.8, 'upper bound c̄ of the restitution interval, used by '
       '(22) and (19)', low=0.0, high=1.0),
    # --- declared uncertainty: the robust form (not in the paper; core/robust.py) ---
    _p('robust', 'bool', True, 'robust form: (16), (17), (20), (22) and the contact threshold '
       "hold for every robot in the declared uncertainty_* set; false = the paper's nominal "
       'form (c̄ = restitution_max, exact inertia, no delay, contact_force_threshold as given)'),
    _p('uncertainty_restitution_max', 'double', 0.9, 'c_max of the declared restitution '
       'interval: the robust form uses max(restitution_max, this) in (19), (20), (22)',
       low=0.0, high=1.0),
    _p('uncertainty_inertia', 'double', 0.17, 'declared relative error ρ of the inertia an '
       "impact sees: the robust (20) bounds the model's impulsive torque by δτ_max / (1 + ρ)",
       low=0.0, high=1.0),
    _p('uncertainty_delay_steps', 'int', 1, 'declared largest extra delay d_max [control '
       'periods] beyond control_delay_steps: the robust form adds (16), (17), (20) at the '
       'state each delay up to d_max acts from (fixes the QP size)', live=False, low=0,
       high=5),
    _p('uncertainty_force_noise_std', 'double', 0.5, 'declared white-noise std of the force '
       'sensor, per axis [N]: the robust contact threshold is contact_force_threshold + '
       'uncertainty_force_bias + 6 × this', low=0.0, high=1000.0),
    _p('uncertainty_force_bias', 'double', 2.0, 'declared largest |bias| of the force sensor '
       '[N] (see uncertainty_force_noise_std)', low=0.0, high=1000.0),
    _p('impact_duration_s', 'double', 0.005, 'impact duration δt of (19)-(20) [s]', low=1e-5,
       high=0.1),
    _p('friction_mu', 'double', 0.7, 'friction coefficient μ of the cone', low=0.0, high=5.0),
    _p('jump_model', 'string', 'paper', 'joint-velocity jump model: paper (22), frictionless or '
       'sticking', choices=('paper', 'frictionless', 'sticking')),
    _p('literal_eq16_17', 'bool', False, "use the paper's printed (16)-(17) instead of the "
       'corrected coupled form'),
    _p('impulsive_torque_max', 'double_array', [200.0], 'bounds |δτ_i| ≤ value [Nm]: one value '
       'for all joints or one per joint'),
    _p('impact_band', 'double_array', [], 'optional [s_min, s_max] [m]: impact constraints only '
       'while the approach coordinate s = -nᵀp lies inside; empty = always'),
    _p('separation_gate', 'bool', True, 'when the QP fails while the contact point moves away '
       'from the surface faster than separation_velocity, solve again with (16), (17), (20) '
       'replaced by "no approach at the next step" (no impact can happen then); false = the '
       'paper only'),
    _p('separation_velocity', 'double', 0.01, 'speed away from the surface [m/s] above which '
       'the separation gate applies', low=0.0, high=10.0),
    _p('link_clearance', 'bool', True, 'keep every link but the tool off the wall (not in the '
       'paper, impact-aware only): before the wall is seen no link may lead the contact point '
       'towards it; once the measured force has shown where it is, every link keeps '
       'clearance_margin from it and, in the approach phase, the contact point does not push '
       'into it; false = the paper only', live=False),
    _p('clearance_margin', 'double', 0.005, 'clearance d_s kept between every other link and '
       'the wall (or the contact point plane before contact) [m]', low=0.0, high=0.5),
    _p('clearance_time_constant_s', 'double', 0.05, 'T_c of the clearance velocity damper: a '
       'link approaches the wall at most (d - d_s)/T_c [s]', low=1e-3, high=10.0),
    _p('clearance_influence', 'double', 0.1, 'clearance rows apply to links closer than this '
       'to the wall [m]', low=0.0, high=10.0),
    _p('restitution_velocity_threshold', 'double', 0.08, 'impacts slower than this [m/s] are '
       'predicted inelastic (c = 0) by the reported jump prediction, as the simulator makes '
       'them; the constraints keep c̄ (the conservative bound)', low=0.0, high=10.0),
    # --- limit overrides (live) ---
    _p('torque_limit', 'double_array', [], 'override |τ| limits per joint [Nm], each at most the '
       "URDF's (a looser value is rejected; any positive value where the URDF has none); "
       'empty = URDF'),
    _p('velocity_limit', 'double_array', [], 'override |q̇| limits per joint [rad/s], each at '
       "most the URDF's (as torque_limit); empty = URDF"),
    _p('position_limit_lower', 'double_array', [], 'override lower q limits [rad], each at least '
       "the URDF's; empty = URDF"),
    _p('position_limit_upper', 'double_array', [], 'override upper q limits [rad], each at most '
       "the URDF's; empty = URDF"),
    # --- task weights and gains (live) ---
    _p('w_orientation', 'double', 10.0, 'weight of the orientation task', low=0.0, high=1e6),
    _p('kp_orientation', 'double', 100.0, 'orientation stiffness [1/s²]', low=0.0, high=1e5),
    _p('kd_orientation', 'double', 20.0, 'orientation damping [1/s]', low=0.0, high=1e4),
    _p('w_plane', 'double', 10.0, 'weight of the 2-DoF slide-on-the-plane task', low=0.0,
       high=1e6),
    _p('kp_plane', 'double', 100.0, 'plane-task stiffness [1/s²]', low=0.0, high=1e5),
    _p('kd_plane', 'double', 20.0, 'plane-task damping [1/s]', low=0.0, high=1e4),
    _p('w_normal_velocity', 'double', 100.0, 'weight of the maximise (Sec. V) or track normal '
       'velocity task', low=0.0, high=1e6),
    _p('normal_velocity_desired', 'double', 2.0, 'desired approach velocity of the tracking '
       'task [m/s]', low=-5.0, high=5.0),
    _p('kv_normal', 'double', 20.0, 'normal-velocity tracking gain [1/s]', low=0.0, high=1e4),
    _p('w_impulse', 'double', 1.0, 'weight of the impulsive-momentum task (24)', low=0.0,
       high=1e6),
    _p('impulse_v_floor', 'double', 0.05, 'velocity floor of (24) so the gradient exists at '
       'rest [m/s]', low=0.0, high=1.0),
    _p('desired_force', 'double', 57.0, 'desired normal contact force f* [N]', low=0.0,
       high=1e4),
    _p('w_force', 'double', 1.0, 'weight of ‖Kλ − f*‖² (f_QP inference)', low=0.0, high=1e6),
    _p('w_admittance', 'double', 100.0, 'weight of the admittance task', low=0.0, high=1e6),
    _p('admittance_kf', 'double', 0.0005, 'admittance gain: velocity per force error [m/(N s)]',
       low=0.0, high=1.0),
    _p('admittance_ki', 'double', 0.01, 'integral admittance gain [m/(N s²)]', low=0.0,
       high=10.0),
    _p('admittance_kv', 'double', 50.0, 'velocity gain of the admittance task [1/s]', low=0.0,
       high=1e4),
    _p('admittance_v_max', 'double', 0.05, 'clamp of the admittance velocity set point [m/s]',
       low=0.0, high=1.0),
    _p('w_posture', 'double', 0.01, 'weight of the joint posture/damping task', low=0.0,
       high=1e6),
    _p('kp_posture', 'double', 4.0, 'posture stiffness towards the configuration held at the '
       'phase start (0 = pure damping) [1/s²]; it holds the null space of a redundant arm, '
       "whose elbow otherwise drifts into a joint limit (the Panda's)", low=0.0, high=1e4),
    _p('kd_posture', 'double', 2.0, 'joint damping of the posture task [1/s]', low=0.0,
       high=1e4),
    _p('reg_ddq', 'double', 1e-4, 'regularisation of q̈ in xᵀQx', low=0.0, high=1e3),
    _p('reg_dq_jump', 'double', 1e-6, 'regularisation of δq̇', low=0.0, high=1e3),
    _p('reg_lambda', 'double', 1e-6, 'regularisation of λ', low=0.0, high=1e3),
    # --- impact detection (live) ---
    _p('impact_force_threshold', 'double', 10.0, 'impact detected when the measured normal '
       'force exceeds this [N]', low=0.0, high=1e5),
    _p('impact_velocity_jump_threshold', 'double', 0.05, 'or when the approach velocity departs '
       'from its one-step prediction by more than this [m/s]', low=0.0, high=10.0),
    _p('contact_force_threshold', 'double', 1.0, 'normal force above which the tip counts as '
       'touching [N]', low=0.0, high=1e4),
    _p('contact_gate_s', 'double', 0.02, 'unbroken contact needed before the force loop '
       'integrates [s]', low=0.0, high=5.0),
    # --- solver and safety (live) ---
    _p('solver_max_iter', 'int', 20, 'bound on proxsuite outer iterations per solve (with '
       'solver_max_iter_in: the time budget)', low=1, high=100000),
    _p('solver_max_iter_in', 'int', 10, 'bound on proxsuite inner iterations per outer one; a '
       'solve does at most solver_max_iter x solver_max_iter_in', low=1, high=100000),
    _p('solver_eps_abs', 'double', 1e-8, 'proxsuite absolute tolerance', low=1e-14, high=1e-2),
    _p('fallback_damping', 'double', 5.0, 'joint damping of the fallback torque '
       'τ = g(q) − D q̇ [Nm s/rad]', low=0.0, high=1e4),
    _p('fallback_damping_max_ratio', 'double', 0.25, 'the damping part D q̇ of the fallback '
       'torque is capped at this fraction of each joint torque limit', low=0.0, high=1.0),
    _p('stale_state_periods', 'int', 10, 'state older than this many periods is stale: the '
       'controller commands the fallback and reports it', low=1, high=100000),
    _p('stale_state_min_s', 'double', 1.0, 'wall-time floor of the stale-state watchdog [s]: '
       'a loaded machine in lockstep may legitimately take longer than stale_state_periods',
       low=0.01, high=3600.0),
    _p('max_force_magnitude', 'double', 1e5, 'wrenches with a larger force are rejected as '
       'absurd [N]', low=1.0, high=1e9),
    _p('min_subscribers', 'int', 0, 'answer joint states only once every command and status '
       'publisher has this many matched subscriptions (1 when a recorder must miss nothing)',
       live=False, low=0, high=100),
    _p('wait_for_subscriber', 'string', '', 'with min_subscribers: also wait until this node '
       '(e.g. impact_qp_recorder) subscribes to every output topic and every subscription in '
       'view is matched; empty = no such wait', live=False),
    _p('report_path', 'string', '', 'write a JSON run report here at shutdown (empty: none)'),
    _p('status_period_s', 'double', 0.1, 'the full JSON status is published on the first '
       'step, whenever its status, phase, clipping, impact count or parameters change, and at '
       'least this often in sim time [s]; 0 = every step (step_status is published every '
       'step)', low=0.0, high=3600.0),
)

PARAMS_BY_NAME: Dict[str, ParamSpec] = by_name(CONTROLLER_PARAMS)


class ControllerConfig:
    """Attribute view of the parameters, with cross-parameter checks in :meth:`check`."""

    def __init__(self, **overrides: Any) -> None:
        for name, value in defaults(CONTROLLER_PARAMS).items():
            setattr(self, name, value)
        self.update(overrides)

    def update(self, values: Mapping[str, Any]) -> None:
        """Validate and apply several values at once; nothing changes if one is invalid."""
        staged = validate_all(PARAMS_BY_NAME, values, 'controller parameter')
        trial = dict(self.as_dict(), **staged)
        check_consistency(trial)
        for name, value in staged.items():
            setattr(self, name, value)

    def as_dict(self) -> Dict[str, Any]:
        return {spec.name: getattr(self, spec.name) for spec in CONTROLLER_PARAMS}

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate_hz


def check_consistency(values: Mapping[str, Any]) -> None:
    """Checks across parameters (raise ConfigurationError naming the pair)."""
    check_not_above(values, 'restitution_min', 'restitution_max')
    band = values['impact_band']
    if band and (len(band) != 2 or band[0] >= band[1]):
        raise ConfigurationError(f'impact_band must be empty or [s_min, s_max] with '
                                 f's_min < s_max, got {band}')
    if any(v <= 0 for v in values['impulsive_torque_max']):
        raise ConfigurationError('impulsive_torque_max values must be > 0 Nm')
    for name in ('wall_normal', 'tool_axis'):
        if math.sqrt(sum(v * v for v in values[name])) < 1e-6:
            raise ConfigurationError(f'{name} must be a nonzero vector')
    for name in ('torque_limit', 'velocity_limit'):
        if any(v <= 0 for v in values[name]):
            raise ConfigurationError(f'{name} values must be > 0')
