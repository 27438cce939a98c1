# SPDX-License-Identifier: BSD-3-Clause
"""Bumpless (re)start in the core: the QP's torque bounds become a window around the previous
command (ImpactController.start_bumpless), in the closed loop without ROS.

The worst start: the arm received zero torque before the first command (it hangs under
gravity). The first command must be continuous with that torque, the accelerations the QP
plans must be the ones commanded (else its predicted approach velocity is wrong and the
controller "detects" an impact in mid-air), and the paper's results must still hold.
"""

import numpy as np
import pytest
from test_closed_loop import scenario_config, worst_ratio

from impact_qp.core.controller import BUMPLESS_MAX_S, BUMPLESS_RATE_PER_S
from impact_qp.direct import run_direct


def _step_changes(run, lim):
    """Per-step change of the command over the limit, the first one from zero torque."""
    tau = np.vstack([np.zeros(len(lim)), run.tau])
    return np.abs(np.diff(tau, axis=0)) / lim


@pytest.mark.parametrize('scenario', ['feasibility.yaml', 'stabilization.yaml'])
def test_bumpless_start_from_zero_torque(scenario):
    cfg = scenario_config(scenario)
    run = run_direct(cfg, 2.0, world_options=dict(seed=1), bumpless_from=np.zeros(6))
    ctl = run.controller
    lim = ctl.model.limits.tau_max
    window = BUMPLESS_RATE_PER_S * cfg.dt
    change = _step_changes(run, lim)
    ramp = run.t - run.t[0] <= BUMPLESS_MAX_S
    widened = ctl.counters['ramp_widened']
    per_step = change[ramp].max(axis=1)
    print(f'{scenario}: first command {np.round(run.tau[0], 2)}, largest step change in the '
          f'window {per_step.max():.3f} x limit, steps over {window:.2f}: '
          f'{int((per_step > window + 1e-6).sum())}, widened {widened}, detections '
          f'{run.detected}, impacts {[round(ev["t_s"], 3) for ev in run.impacts]}')
    assert per_step[0] <= window + 1e-6                      # continuous with zero torque
    assert per_step.max() <= 0.5 + 1e-6                      # never half a limit in a step
    assert int((per_step > window + 1e-6).sum()) <= widened  # only where it was infeasible
    assert ctl.counters['qp_failures'] == 0
    assert run.impacts, 'no impact'
    # no detection before the first real impact (the planned and commanded torques agree)
    assert run.detected and run.detected[0] >= run.impacts[0]['t_s'] - 1e-9, \
        (run.detected, run.impacts[0]['t_s'])
    assert worst_ratio(run) <= 1.02
    if scenario == 'stabilization.yaml':
        last = run.t > run.t[-1] - 0.3
        assert abs(run.normal_force[last].mean() - cfg.desired_force) <= 0.01 * cfg.desired_force


def test_without_a_start_torque_the_paper_start_is_unchanged():
    cfg = scenario_config('feasibility.yaml')
    run = run_direct(cfg, 0.2, world_options=dict(seed=1))
    assert run.controller.counters['ramp_steps'] == 0
    lim = run.controller.model.limits.tau_max
    # the paper's start jumps (what the window is for): measured 1.0 x limit on shoulder_lift
    assert _step_changes(run, lim)[0].max() > 0.5


def test_a_reset_pressing_on_the_wall_keeps_the_force():
    """~/reset while the arm presses on the wall (the node's reset, on the direct path): the
    first step after it has no previous QP force, and its admittance set point is f*, not
    zero. With a zero set point the force dropped for one step to 45.90 N (0.81 f*) and
    then overshot to 59.15 N; now it moves by at most 0.009 N (stabilization, seed 0). The
    bound is 0.1 N, about 11 times that; the largest deviation in the 0.3 s before the reset
    is printed beside it."""
    cfg = scenario_config('stabilization.yaml', robust=True)     # the shipped default
    t_reset = 2.0
    run = run_direct(cfg, 2.5, world_options=dict(seed=0), reset_at=t_reset)
    f_star = cfg.desired_force
    before = (run.t >= t_reset - 0.3) & (run.t < t_reset)
    after = run.t >= t_reset
    dev_before = np.abs(run.normal_force[before] - f_star).max()
    dev_after = np.abs(run.normal_force[after] - f_star).max()
    print(f'largest |f - f*|: {dev_before:.4f} N in the 0.3 s before the reset, '
          f'{dev_after:.4f} N after it (min {run.normal_force[after].min():.3f} N)')
    assert run.phase[int(np.argmax(after))] == 'contact'
    assert dev_before <= 0.1
    assert dev_after <= 0.1, run.normal_force[after][:5]
    assert run.controller.counters['qp_failures'] == 0
