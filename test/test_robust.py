# SPDX-License-Identifier: BSD-3-Clause
"""The robust form (core/robust.py): the bound at the corners of the declared set, the contact
threshold under a biased, noisy sensor, delay identification, outcomes and certificates."""

import numpy as np
import pytest

from impact_qp.core.delay import DelayIdentifier
from impact_qp.experiment import build_parameters
from impact_qp.study.samples import direct_summary
from impact_qp.study.stats import certificate, clopper_pearson, samples_to_certify
from impact_qp.core.config import ControllerConfig
from impact_qp.summary import (BOUND_TOLERANCE, force_metrics, FORCE_TOLERANCE,
                               OUTCOME_EXIT_CODES, exit_code, failures_of, judge)

# The corner of config/uncertainty.yaml where an impact takes the most: every inertia error
# at its top, the restitution at its top, a command one period late.
CORNER = {'restitution': 0.9, 'link_mass_error': 0.05, 'link_inertia_error': 0.1,
          'link_com_error': 0.1, 'control_delay_steps': 1, 'wall_distance': 0.188}


def run(scenario, controller=None, bridge=None, duration=3.0):
    params = build_parameters(scenario, 'impact-aware', duration=duration,
                              controller=dict(controller or {}), bridge=dict(bridge or {}))
    return direct_summary(scenario, 'impact-aware', params, duration)


@pytest.mark.parametrize('scenario', ['feasibility', 'stabilization'])
def test_the_robust_form_keeps_the_bound_at_the_corner_where_the_nominal_breaks_it(scenario):
    robust = run(scenario, bridge=CORNER)
    nominal = run(scenario, controller={'robust': False}, bridge=CORNER)
    print(scenario, {k: (robust[k], nominal[k]) for k in
                     ('max_impulsive_torque_ratio', 'first_contact_velocity_mps', 'outcome')})
    # Measured: robust 0.973 at 0.15165 m/s in both scenarios; nominal 1.141 at 0.1865 m/s in
    # feasibility, and in stabilization the late commands look like an impact to the nominal
    # detector in mid-air: it never reaches the wall.
    assert robust['outcome'] == 'ok' and robust['failures'] == []
    assert robust['max_impulsive_torque_ratio'] <= 0.99
    if scenario == 'feasibility':
        assert nominal['max_impulsive_torque_ratio'] > 1.1
        assert 'bound_exceeded' in nominal['failures']
    else:
        assert nominal['outcome'] == 'no_impact'
    # The robust form pays for it at contact, and stays within its own closed form.
    if nominal['first_contact_velocity_mps'] is not None:
        assert robust['first_contact_velocity_mps'] < \
            0.85 * nominal['first_contact_velocity_mps']
    assert robust['first_contact_velocity_mps'] <= \
        robust['closed_form_max_normal_velocity_controller_mps'] * 1.003
    if scenario == 'stabilization':
        assert abs(robust['post_impact_force_mean_N'] - 57.0) <= 0.05 * 57.0
        assert robust['contact_maintained']


def test_a_biased_noisy_sensor_does_not_hide_the_wall_from_the_robust_threshold():
    # 1.9 N of bias and 0.5 N of noise: above the nominal 1 N threshold every few samples.
    sensor = {'wrench_bias': 1.9, 'wrench_noise_std': 0.5, 'noise_seed': 7,
              'wall_distance': 0.188}
    robust = run('stabilization', bridge=sensor)
    nominal = run('stabilization', controller={'robust': False}, bridge=sensor)
    assert robust['outcome'] == 'ok', robust['failures']
    assert robust['contact_threshold_N'] == pytest.approx(1.0 + 2.0 + 6 * 0.5)
    assert abs(robust['post_impact_force_mean_N'] - 57.0) <= 0.05 * 57.0
    # The nominal 1 N threshold takes noise for the wall: the tip 'touches' in mid-air, the
    # wall estimate follows it, and the task fails (here 1.088 x the bound at the first
    # impact; in other draws the arm stops short of the wall).
    assert nominal['outcome'] != 'ok', nominal['failures']


@pytest.mark.parametrize('true_delay', [0, 1])
def test_delay_identification_picks_the_delay_that_explains_the_velocity(true_delay):
    rng = np.random.default_rng(true_delay)
    dt, n = 0.005, 6
    ident = DelayIdentifier(1, dt)
    commands = [np.zeros(n), np.zeros(n)]
    dq = np.zeros(n)
    decided_at = None
    for k in range(60):
        # a period-2 alternation of the commands (±10 rad/s², ±0.05 rad/s per period), the
        # excitation hedging produces; joint velocity noise 5e-3 rad/s as in the study set
        ddq = np.where(k % 2, 10.0, -10.0) * np.ones(n) + rng.normal(0, 1.0, n)
        d = ident.observe(k * dt, dq + rng.normal(0, 5e-3, n), usable=True)
        if d is not None and decided_at is None:
            decided_at = k
        ident.record(ddq, ok=True)
        commands.insert(0, ddq)
        dq = dq + dt * commands[true_delay]          # the command acting now
    assert ident.identified == true_delay and decided_at is not None and decided_at <= 15


def test_delay_identification_stays_open_while_the_commands_do_not_vary():
    ident = DelayIdentifier(1, 0.005)
    rng = np.random.default_rng(3)
    dq = np.zeros(6)
    for k in range(200):
        ident.observe(k * 0.005, dq + rng.normal(0, 5e-3, 6), usable=True)
        ident.record(np.ones(6), ok=True)
        dq = dq + 0.005 * np.ones(6)
    assert ident.identified is None


def _summary(**kw):
    s = {'impacts': [{'tip_impact': True}], 'qp_failures': 0,
         'max_impulsive_torque_ratio': 0.9, 'post_impact_force_mean_N': 57.0,
         'contact_maintained': True, 'post_impact_force_error_ratio': 0.0}
    s.update(kw)
    return s


@pytest.mark.parametrize('case,summary,scenario', [
    ('ok', _summary(), 'stabilization'),
    ('no_impact', _summary(impacts=[]), 'feasibility'),
    ('other_link_first', _summary(impacts=[{'tip_impact': False}, {'tip_impact': True}]),
     'feasibility'),
    # only another link struck: that crash, not "no impact", is what the run is judged by
    ('other_link_first', _summary(impacts=[{'tip_impact': False}]), 'stabilization'),
    ('qp_failure', _summary(qp_failures=1), 'feasibility'),
    ('bound_exceeded', _summary(max_impulsive_torque_ratio=BOUND_TOLERANCE + 1e-4),
     'max-impulse'),
    ('contact_lost', _summary(contact_maintained=False), 'stabilization'),
    ('force_off_target', _summary(post_impact_force_error_ratio=0.051), 'stabilization'),
    ('force_unmeasured', _summary(post_impact_force_mean_N=None), 'stabilization'),
])
def test_each_failure_has_its_outcome_and_a_non_zero_exit_code(case, summary, scenario):
    judge(summary, scenario)
    assert summary['outcome'] == case
    assert exit_code(summary) == OUTCOME_EXIT_CODES[case]
    assert (exit_code(summary) == 0) == (case == 'ok')
    assert len(set(OUTCOME_EXIT_CODES.values())) == len(OUTCOME_EXIT_CODES)


def test_every_failure_is_listed_and_the_first_is_the_outcome():
    s = _summary(qp_failures=3, max_impulsive_torque_ratio=1.21, contact_maintained=False,
                 post_impact_force_error_ratio=0.23)
    assert failures_of(s, 'stabilization') == ['qp_failure', 'bound_exceeded', 'contact_lost',
                                               'force_off_target']
    s = _summary(impacts=[{'tip_impact': False}], max_impulsive_torque_ratio=1.9)
    assert failures_of(s, 'stabilization') == ['other_link_first', 'no_impact',
                                               'bound_exceeded']
    # A bound exactly at the tolerance is kept; the feasibility task has no force to hold.
    assert failures_of(_summary(max_impulsive_torque_ratio=BOUND_TOLERANCE,
                                post_impact_force_mean_N=None), 'feasibility') == []


def test_the_outcome_thresholds_are_the_documented_ones():
    """docs/experiment.md: within 1.003 x the bound, the mean force of the last 0.5 s within
    5 % of f*."""
    assert BOUND_TOLERANCE == 1.003 and FORCE_TOLERANCE == 0.05
    cfg = ControllerConfig()
    t = np.arange(0.0, 3.0, 0.001) + 0.001
    summary = {}
    force_metrics(summary, t, np.where(t > 2.5, cfg.desired_force, 0.0), cfg)
    assert summary['post_impact_force_mean_N'] == pytest.approx(cfg.desired_force)
    force_metrics(summary, t, np.where(t > 2.49, cfg.desired_force, 0.0), cfg)
    assert summary['post_impact_force_mean_N'] == pytest.approx(cfg.desired_force)
    force_metrics(summary, t, np.where(t > 2.51, cfg.desired_force, 0.0), cfg)
    assert summary['post_impact_force_mean_N'] < cfg.desired_force


def test_a_certificate_needs_its_samples_without_failure():
    n = samples_to_certify(0.99)
    # docs/study.md: 368 samples are the fewest; 459 of 459 give a lower bound of 0.9920.
    assert n == 368 and round(clopper_pearson(459, 459)[0], 4) == 0.9920
    assert clopper_pearson(n, n)[0] >= 0.99 > clopper_pearson(n - 1, n - 1)[0]
    stats = {'p_success': {'successes': n, 'n': n}, 'failed_samples': []}
    assert certificate(stats, 0.99)['certified']
    stats = {'p_success': {'successes': n - 1, 'n': n},
             'failed_samples': [{'sample': 4, 'outcome': 'bound_exceeded'}]}
    cert = certificate(stats, 0.99)
    assert not cert['certified'] and cert['failed_samples'][0]['sample'] == 4


def test_certify_runs_the_samples_it_needs_and_exits_non_zero_when_it_fails(tmp_path):
    """`impact_qp study --certify P`: P = 0.5 needs 6 samples without failure; 0.4 s is too
    short to reach any wall, so every sample fails (no_impact) and the verdict says so."""
    import json
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'study', '--scenario',
                           'feasibility', '--mode', 'impact-aware', '--uncertainty',
                           str(root / 'config' / 'uncertainty.yaml'), '--certify', '0.5',
                           '--duration', '0.4', '--workers', '1', '--no-plots', '--out',
                           str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 1, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert samples_to_certify(0.5) == 6
    assert 'certificate feasibility impact-aware: NOT CERTIFIED' in proc.stdout
    assert '0/6 samples succeeded' in proc.stdout
    assert 'sample 0: no_impact (no_impact)' in proc.stdout
    cert = json.loads((tmp_path / 'study.json').read_text())['certificates']['impact-aware']
    assert cert['samples'] == 6 and cert['successes'] == 0 and not cert['certified']
    assert len(cert['failed_samples']) == 6


def test_the_hand_margin_is_not_safe_at_the_corner_the_robust_form_covers():
    """The study's hand-set fix before the robust form (a 15 % bound margin, a 5 N threshold,
    the delay known) kept the bound on 200 drawn worlds, but not on the set's corner: its
    15 % is less than c_max and the inertia error together (1.9/1.8 x 1.14)."""
    from impact_qp.study.samples import safety_ratio
    margin = run('feasibility', controller={'robust': False, 'impulsive_torque_max': [170.0],
                                            'contact_force_threshold': 5.0,
                                            'control_delay_steps': 1}, bridge=CORNER)
    robust = run('feasibility', bridge=CORNER)
    against_200 = safety_ratio(margin, [200.0] * 6)
    print(f'corner: hand margin {against_200:.4f} x 200 Nm at '
          f'{margin["first_contact_velocity_mps"]:.4f} m/s, robust '
          f'{safety_ratio(robust, [200.0] * 6):.4f} at {robust["first_contact_velocity_mps"]:.4f}')
    # Measured 1.0212 at 0.1592 m/s against the robust form's 0.9730 at 0.1517 m/s.
    assert against_200 > 1.01
    assert safety_ratio(robust, [200.0] * 6) <= 0.99
