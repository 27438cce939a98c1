# SPDX-License-Identifier: BSD-3-Clause
"""Every registered arm reaches the wall safely and holds the force (direct loop, no DDS).

The ROS path of the same runs is in docs/robots.md; here the same controller and world run in
one process so that all four arms fit in a CI minute.
"""

import numpy as np
import pytest

from impact_qp.core.config import ControllerConfig, load_param_file
from impact_qp.direct import run_direct
from impact_qp.experiment import CONTROLLER, SCENARIOS, config_file
from impact_qp.summary import BOUND_TOLERANCE

# The force over the last 0.5 s against f*: robots.md's 0.2 %, about twice the largest error
# measured (0.087 %: the Panda, wall at 0.188 m, still settling at 4 s; the UR5 within 0.1 mN).
FORCE_ERROR = 0.002
DURATION_S = 4.0     # the robust default touches the ur10 at 0.188 m after 1.6 s


def _config(scenario, robot):
    values = load_param_file(str(config_file(SCENARIOS[scenario])), CONTROLLER)
    values.pop('use_sim_time', None)
    values['robot'] = robot
    return ControllerConfig(**values)


@pytest.mark.parametrize('robot', ['ur3', 'ur5', 'ur10', 'panda'])
@pytest.mark.parametrize('wall_distance', [0.08, 0.188])
def test_each_arm_strikes_within_its_bounds_and_holds_the_force(robot, wall_distance):
    cfg = _config('stabilization', robot)
    run = run_direct(cfg, DURATION_S, world_options=dict(wall_distance=wall_distance))
    assert run.impacts, f'{robot}: the tip never touched the wall'
    first = run.impacts[0]
    assert first['tip_impact'] and not first['other_links_in_contact'], first['links']
    assert all(ev['tip_impact'] and not ev['other_links_in_contact'] for ev in run.impacts)
    bound = np.array(cfg.impulsive_torque_max * (6 if robot != 'panda' else 7))[:len(
        first['whole_arm_impulsive_torque_Nm'])]
    worst = max(float(np.max(np.abs(ev['whole_arm_impulsive_torque_Nm']) / bound))
                for ev in run.impacts)
    last = run.normal_force[run.t >= run.t[-1] - 0.5]
    print(f'{robot}, wall {wall_distance} m: whole arm {worst:.4f} x the bound, '
          f'{last.mean():.4f} N (std {last.std():.5f} N)')
    assert worst <= BOUND_TOLERANCE, f'{robot}: whole-arm impulsive torque {worst:.4f}'
    assert sum(s != 'ok' for s in run.status) == 0
    assert abs(last.mean() - cfg.desired_force) <= FORCE_ERROR * cfg.desired_force, \
        last.mean()
    assert last.min() > 0.5 * cfg.desired_force       # contact kept


# A UR5 start with wrist 2 at 0 (test_check_robot.SINGULAR_Q0): wrist 1 and wrist 3 parallel to
# the shoulder and elbow, the contact Jacobian singular; check-robot fails it (exit 16).
SINGULAR_Q0 = (-np.pi / 2, -1.9, 2.0, -0.1, 0.0, 0.0)
# robots.md: from a singular start the joints whose axes are in line stay within this much of
# q0 [rad] (measured 0.058 rad for wrist 1 and 0.024 rad for wrist 3, robust default).
ALIGNED_DRIFT_MAX = 0.1


def test_joints_in_line_stay_put_from_a_singular_start():
    """The run the check refuses, made anyway (the direct loop has no check): the joints whose
    axes are in line do not counter-rotate, the task is done and the bound holds."""
    cfg = _config('stabilization', 'ur5')
    run = run_direct(cfg, 3.0, world_options=dict(q0=SINGULAR_Q0, seed=0))
    names = run.controller.model.joint_names
    drift = np.abs(run.q - run.q[0]).max(axis=0)
    aligned = {j: float(drift[names.index(j)]) for j in ('wrist_1_joint', 'wrist_3_joint')}
    print(f'drift from q0 [rad]: {dict(zip(names, np.round(drift, 3)))}')
    assert max(aligned.values()) <= ALIGNED_DRIFT_MAX, aligned
    assert run.impacts and run.impacts[0]['tip_impact']
    assert run.controller.counters['qp_failures'] == 0
    last = run.normal_force[run.t >= run.t[-1] - 0.5]
    assert abs(last.mean() - cfg.desired_force) <= FORCE_ERROR * cfg.desired_force
