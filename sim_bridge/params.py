# SPDX-License-Identifier: BSD-3-Clause
"""The bridge's parameters, declared once as :class:`impact_qp.core.params.ParamSpec` rows.

ROS-free. The node declares them through :class:`impact_qp.nodes.params.NodeParameters`, the
README's table is generated from them (``impact_qp params-table``) and ``impact_qp
experiment`` checks ``-b`` names against them. Read-only parameters are fixed at start-up
(command line / YAML); the others may change at run time: the contact coefficients at once,
the seed and the wall distances at the next ``~/reset``, timeouts and modes at the next control
step. The checks across parameters are :func:`check_consistency`.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Tuple

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.params import ParamSpec, _p, by_name, check_not_above
from sim_bridge.robot import TIP_SHAPES
from sim_bridge.uncertainty import HOLD_DAMPING_TIME_S, UNCERTAINTY_NAMES, UNCERTAINTY_PARAMS
from sim_bridge.world_config import ENGINES, WALL_COLLISION_MODES, WorldConfig

TIMINGS = ('lockstep', 'realtime')
COMMAND_INTERFACES = ('effort', 'acceleration')
SAFE_MODES = ('gravity_damping', 'zero')
# Live parameters the world takes at once (the others are read by the node when needed).
CONTACT_PARAMS = ('restitution', 'friction', 'restitution_velocity_threshold')
WALL_RANGE_PARAMS = ('wall_distance_min', 'wall_distance_max')

BRIDGE_PARAMS: Tuple[ParamSpec, ...] = (
    # --- the world (read-only unless said otherwise) ---
    _p('engine', 'string', 'pybullet', 'physics engine: pybullet | dart | mujoco '
       '(docs/sim_bridge.md, "Engines")', live=False, choices=ENGINES),
    _p('robot', 'string', 'ur5', 'example-robot-data name (ur5, ur3, ur10, panda) or URDF path',
       live=False),
    _p('contact_frame', 'string', '', 'frame carrying the contact point; empty = robot default',
       live=False),
    _p('contact_offset', 'double_array', [], 'contact point in contact_frame [m]; empty = '
       'robot default', live=False, constraints='3 values or empty'),
    _p('tool_axis', 'double_array', [0.0, 0.0, 1.0], 'direction the tool faces, in '
       'contact_frame (normalised): the tip shape lies behind the contact point along it',
       live=False, length=3, constraints='nonzero'),
    _p('q0', 'double_array', [], 'start configuration [rad], model joint order; empty = robot '
       'default', live=False, constraints='one value per joint or empty'),
    _p('tip', 'string', 'sphere', 'tip shape: sphere | palm', live=False, choices=TIP_SHAPES),
    _p('tip_radius', 'double', 0.01, 'tip sphere radius [m]', live=False, low=1e-4, high=0.2),
    _p('tip_mass', 'double', 1e-3, 'tip mass [kg]', live=False, low=1e-6, high=10.0),
    _p('wall_normal', 'double_array', [-1.0, 0.0, 0.0], 'outward wall normal towards the robot '
       '(world = robot base frame)', live=False, length=3, constraints='nonzero'),
    _p('wall_distance', 'double', -1.0, 'distance [m] from the tip start contact point to the '
       'wall along -n; < 0 = random from seed (applied at ~/reset)', low=-1.0, high=10.0),
    _p('wall_distance_min', 'double', 0.08, 'lower end of the random wall distance [m]',
       low=0.0, high=10.0, constraints='<= wall_distance_max'),
    _p('wall_distance_max', 'double', 0.25, 'upper end of the random wall distance [m]',
       low=0.0, high=10.0, constraints='>= wall_distance_min'),
    _p('wall_collision', 'string', 'all', 'robot links colliding with the wall: all | tip',
       live=False, choices=WALL_COLLISION_MODES),
    _p('seed', 'int', 0, 'seed of the random wall distance (applied at ~/reset)', low=0,
       high=2 ** 31 - 1),
    _p('restitution', 'double', 0.8, 'effective restitution coefficient of tip-wall contact',
       low=0.0, high=1.0),
    _p('friction', 'double', 0.7, 'effective Coulomb friction coefficient', low=0.0, high=10.0),
    _p('restitution_velocity_threshold', 'double', 0.08, 'no restitution below this approach '
       'speed [m/s]; must exceed ~5.5 f* dt / m_eff for a steady push (pybullet, MuJoCo: the '
       'tip; DART has its own, c v_n < 0.1 m/s)', low=0.0, high=10.0),
    _p('contact_processing_threshold', 'double', 1e-6, 'Bullet contact processing threshold '
       '[m]', live=False, low=0.0, high=0.1),
    _p('solver_iterations', 'int', 50, 'Bullet solver iterations per physics step', live=False,
       low=1, high=10000),
    _p('physics_rate_hz', 'double', 1000.0, 'physics steps per second', live=False, low=10.0,
       high=100000.0, constraints='integer multiple of control_rate_hz'),
    _p('gravity', 'double_array', [0.0, 0.0, -9.81], 'gravity in the world frame (the URDF '
       'root link) [m/s^2]', live=False, length=3),
    _p('gui', 'bool', False, 'open the pybullet GUI (needs a display)', live=False),
    _p('torque_limit', 'double_array', [], 'torque limits [Nm] in model joint order, each at '
       'most the URDF effort (any positive value where the URDF has none); empty = URDF '
       'effort', live=False,
       constraints='one positive value per joint, at most the URDF effort, or empty'),
    _p('max_command_ratio', 'double', 10.0, 'commands with |tau| > ratio x limit are rejected',
       low=1.0, high=1e6),
    _p('impact_duration', 'double', 0.005, 'impact duration delta_t [s] for average_force_N',
       live=False, low=1e-6, high=1.0),
    _p('impact_window_steps', 'int', 1, 'physics steps summed into one impact impulse',
       live=False, low=1, high=1000),
    _p('link_mass_scale', 'double', 1.0, 'every link mass and inertia x this in the simulator '
       'only (a model error of the controller; 1.1 = model 10 % light)', live=False, low=0.1,
       high=10.0),
    # --- the interface and the lockstep protocol ---
    _p('joints', 'string_array', [], 'command/state joint order; empty = model order',
       live=False, constraints='a permutation of the model joint names'),
    _p('control_rate_hz', 'double', 200.0, 'control steps per second', live=False, low=1.0,
       high=100000.0, constraints='physics_rate_hz / control_rate_hz must be an integer'),
    _p('timing', 'string', 'lockstep', 'lockstep (wait for each command) | realtime',
       live=False, choices=TIMINGS),
    _p('command_interface', 'string', 'effort', 'effort (torques) | acceleration (joint '
       'accelerations, converted by inverse dynamics)', live=False, choices=COMMAND_INTERFACES),
    _p('command_timeout_s', 'double', 1.0, 'wall time to wait for a command per control step',
       low=1e-4, high=3600.0),
    _p('max_missed_commands', 'int', 5, 'consecutive misses before the safe torque', low=1,
       high=1000000),
    _p('safe_mode', 'string', 'gravity_damping', 'safe torque: gravity_damping | zero',
       choices=SAFE_MODES),
    _p('safe_damping_time_s', 'double', HOLD_DAMPING_TIME_S, 'velocity decay time of the '
       'safe damping tau = g - M dq / T [s]', low=1e-3, high=100.0),
    _p('startup_timeout_s', 'double', 30.0, 'wall time to wait for the first command; 0 = '
       'forever; then the sim starts in safe mode', low=0.0, high=1e6),
    _p('duration_s', 'double', 0.0, 'stop after this sim time and exit 0; 0 = run until '
       'shutdown', low=0.0, high=1e9),
    _p('report_path', 'string', '', 'write a JSON report here at exit; empty = none'),
    _p('wrench_frame', 'string', 'world', 'frame_id of the wrench (values are in world = base '
       'axes)', constraints='non-empty'),
    _p('min_subscribers', 'int', 0, 'before the first step, wait (republishing) until every '
       'published topic has this many matched subscriptions, e.g. 1 so a recorder started '
       'first misses nothing', live=False, low=0, high=100),
    _p('wait_for_subscriber', 'string', '', 'with min_subscribers: also wait until this node '
       '(e.g. impact_qp_recorder) subscribes to every published topic and every subscription '
       'in view is matched; empty = no such wait', live=False),
    _p('status_period_s', 'double', 0.1, 'wall-time period of /sim_bridge/status [s]',
       low=0.001, high=3600.0),
) + UNCERTAINTY_PARAMS   # --- the simulator's model errors and sensing (docs/study.md) ---

# What the bridge shows viewers (sim_bridge/viz_outputs.py, docs/visualize.md).
VIEWER_PARAMS: Tuple[ParamSpec, ...] = (
    _p('marker_rate_hz', 'double', 30.0, '/impact_qp/markers per second of sim time; 0 = no '
       'markers', live=False, low=0.0, high=1000.0),
    _p('marker_force_scale', 'double', 0.005, 'length of the measured-force arrow [m/N]',
       low=1e-6, high=1.0),
    _p('marker_impulse_scale', 'double', 0.1, 'length of the predicted-impulse arrow [m/(N s)]',
       low=1e-6, high=100.0),
    _p('marker_status_topic', 'string', '/impact_qp_controller/status', 'controller status '
       'read for the predicted-impulse arrow; empty = no arrow', live=False),
)
BRIDGE_PARAMS = BRIDGE_PARAMS + VIEWER_PARAMS

BRIDGE_PARAMS_BY_NAME: Dict[str, ParamSpec] = by_name(BRIDGE_PARAMS)


def bridge_param_specs() -> Tuple[ParamSpec, ...]:
    """The bridge's parameter table (:data:`BRIDGE_PARAMS`)."""
    return BRIDGE_PARAMS


def substeps(values: Mapping[str, Any]) -> int:
    """Physics steps per control step; raises ConfigurationError unless the ratio of the two
    rates is an integer >= 1."""
    ratio = values['physics_rate_hz'] / values['control_rate_hz']
    if abs(ratio - round(ratio)) > 1e-9 * ratio or round(ratio) < 1:
        raise ConfigurationError(
            f'physics_rate_hz / control_rate_hz must be an integer >= 1, got '
            f'{values["physics_rate_hz"]:g} / {values["control_rate_hz"]:g} = {ratio:g}')
    return int(round(ratio))


def check_consistency(values: Mapping[str, Any]) -> None:
    """The checks a single row cannot make (raise ConfigurationError with the reason)."""
    substeps(values)
    check_not_above(values, 'wall_distance_min', 'wall_distance_max')
    offset = list(values['contact_offset'])
    if offset and len(offset) != 3:
        raise ConfigurationError(f'contact_offset needs 3 finite values, got {offset}')
    if not values['wrench_frame']:
        raise ConfigurationError('wrench_frame must not be empty')
    world_config(values).validate()


def world_config(values: Mapping[str, Any]) -> WorldConfig:
    """The :class:`WorldConfig` of a full set of bridge parameter values."""
    wd = values['wall_distance']
    return WorldConfig(
        engine=values['engine'], robot=values['robot'],
        contact_frame=values['contact_frame'] or None,
        contact_offset=list(values['contact_offset']) or None,
        tool_axis=list(values['tool_axis']),
        q0=list(values['q0']) or None, tip=values['tip'], tip_radius=values['tip_radius'],
        tip_mass=values['tip_mass'], wall_normal=list(values['wall_normal']),
        wall_distance=None if wd < 0 else wd,
        wall_distance_min=values['wall_distance_min'],
        wall_distance_max=values['wall_distance_max'],
        wall_collision=values['wall_collision'], seed=values['seed'],
        restitution=values['restitution'], friction=values['friction'],
        restitution_velocity_threshold=values['restitution_velocity_threshold'],
        contact_processing_threshold=values['contact_processing_threshold'],
        solver_iterations=values['solver_iterations'],
        physics_rate_hz=values['physics_rate_hz'], gravity=list(values['gravity']),
        gui=values['gui'], torque_limit=list(values['torque_limit']) or None,
        max_command_ratio=values['max_command_ratio'],
        impact_duration=values['impact_duration'],
        impact_window_steps=values['impact_window_steps'],
        link_mass_scale=values['link_mass_scale'],
        **{name: values[name] for name in UNCERTAINTY_NAMES})
