# SPDX-License-Identifier: BSD-3-Clause
"""``summary.json`` of one experiment, from the nodes' reports and the recorded bag (SI units).

The prediction fields re-evaluate the core's impact model at the *measured* pre-impact state of
each impact (the bridge's ground truth), so they measure the model, not the controller's timing.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from impact_qp.core.config import ControllerConfig, PARAMS_BY_NAME
from impact_qp.core.impact_model import (joint_velocity_jump_eq22,
                                         max_normal_velocity_closed_form,
                                         max_normal_velocity_from_lever, restitution_for_speed,
                                         unit_normal)
from impact_qp.core.robot_model import RobotModel
from impact_qp.names import BRIDGE, CONTROLLER, ExperimentError


def _read_json(path: Path, what: str) -> Dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise ExperimentError(f'{what} wrote no report ({path} missing)') from None
    except json.JSONDecodeError as exc:
        raise ExperimentError(f'{what} report {path} is not valid JSON: {exc}') from None


def read_bag_topics(bag_dir: Path, topics: List[str]) -> Dict[str, list]:
    """Decoded messages per topic, in log-time order: {topic: [(log_time_ns, msg), ...]}."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    files = sorted(Path(bag_dir).glob('*.mcap'))
    if not files:
        raise ExperimentError(f'no .mcap file in {bag_dir}')
    out: Dict[str, list] = {t: [] for t in topics}
    with open(files[0], 'rb') as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(topics=topics):
            out[channel.topic].append((message.log_time, decoded))
    return out


def controller_config(params: Dict[str, Any]) -> ControllerConfig:
    known = {k: v for k, v in params.items() if k in PARAMS_BY_NAME}
    return ControllerConfig(**known)


def max_static_normal_force(model: RobotModel, q: np.ndarray, n: np.ndarray) -> float:
    """Largest steady push f ≥ 0 [N] with τ = g(q) − Jᵀ n f inside the torque limits."""
    st = model.update(q, np.zeros(model.n))
    a = st.J.T @ n
    lim = model.limits.tau_max
    caps = []
    for a_i, g_i, t_i in zip(a, st.g, lim):
        if a_i > 1e-12:
            caps.append((g_i + t_i) / a_i)
        elif a_i < -1e-12:
            caps.append((t_i - g_i) / -a_i)
    return float(min(caps)) if caps else float('inf')


# Contacts that start slower than this are touch-downs: Bullet closes a contact's remaining gap
# within the step (a speculative contact), so it neither stops nor reflects such a slow approach
# and no rigid impact law describes them. They are counted but (22) is not scored on them.
TOUCHDOWN_SPEED_MPS = 0.01


def _impact_record(ev: Dict[str, Any], order: List[int], model: RobotModel, n: np.ndarray,
                   cfg: ControllerConfig, dtau_bound: np.ndarray) -> Dict[str, Any]:
    """One impact of the bridge's report, in model joint order, with its ratios and the
    prediction of (22) (tip impacts only: the model has one contact point)."""
    def vec(key):
        value = ev.get(key)
        return None if value is None else np.asarray(value, float)[order]

    q, dq_pre = vec('q'), vec('dq_pre')
    tip_dtau = vec('measured_impulsive_torque_Nm')
    whole = vec('whole_arm_impulsive_torque_Nm')
    if whole is None:                      # a record of a bridge without whole-arm sums
        whole = tip_dtau
    from_jump = vec('impulsive_torque_from_jump_Nm')
    meas_jump = vec('measured_joint_velocity_jump')
    tip = bool(ev.get('tip_impact', True))
    v_n = float(ev['normal_velocity_pre_mps'])
    rec = {
        't_s': ev['t_s'], 'links': ev.get('links', ['tip']), 'tip_impact': tip,
        'normal_velocity_pre_mps': v_n,
        'normal_velocity_post_mps': ev['normal_velocity_post_mps'],
        'impulse_Ns': ev['impulse_Ns'], 'average_force_N': ev['average_force_N'],
        'whole_arm_impulsive_torque_Nm': whole.tolist(),
        'measured_impulsive_torque_Nm': tip_dtau.tolist(),
        'impulsive_torque_from_jump_Nm': None if from_jump is None else from_jump.tolist(),
        'impulsive_torque_ratio': float(np.max(np.abs(whole) / dtau_bound)),
        'impulsive_torque_ratio_tip': float(np.max(np.abs(tip_dtau) / dtau_bound)),
        'impulsive_torque_ratio_from_jump': (float(np.max(np.abs(from_jump) / dtau_bound))
                                             if from_jump is not None else None),
        'measured_joint_velocity_jump': meas_jump.tolist(),
        'restitution_ratio': ev.get('restitution_ratio'),
        'other_links_in_contact': ev.get('other_links_in_contact', False),
        'closed_form_max_normal_velocity_mps': None,
        'predicted_joint_velocity_jump': None, 'predicted_impulsive_torque_Nm': None,
        'jump_prediction_error': None, 'touchdown': False,
    }
    if not tip:
        return rec
    st = model.update(q, dq_pre)
    c = restitution_for_speed(v_n, cfg.restitution_max, cfg.restitution_velocity_threshold)
    pred_jump = joint_velocity_jump_eq22(st.J, st.M_inv, n, c, dq_pre, cfg.jump_model)
    rec['predicted_joint_velocity_jump'] = pred_jump.tolist()
    rec['predicted_impulsive_torque_Nm'] = (st.M @ pred_jump / cfg.impact_duration_s).tolist()
    rec['closed_form_max_normal_velocity_mps'] = max_normal_velocity_closed_form(
        st.J, st.M_inv, n, cfg.restitution_max, cfg.impact_duration_s, dtau_bound)
    rec['touchdown'] = v_n < TOUCHDOWN_SPEED_MPS
    norm = float(np.linalg.norm(meas_jump))
    if norm > 1e-9 and not rec['other_links_in_contact'] and not rec['touchdown']:
        rec['jump_prediction_error'] = float(np.linalg.norm(meas_jump - pred_jump) / norm)
    return rec


# A run keeps its bound when every impact of every link stays within this multiple of it: the
# 0.3 % the README states for the nominal runs.
BOUND_TOLERANCE = 1.003
# Stabilization holds its force when the mean over the last 0.5 s is within this of f*.
FORCE_TOLERANCE = 0.05

# What a run failed at, in the order it is judged, and the exit code of each
# (``impact_qp experiment`` exits with the code of its outcome; 0 for ok).
OUTCOME_EXIT_CODES = {'ok': 0, 'other_link_first': 4, 'no_impact': 3, 'qp_failure': 5,
                      'bound_exceeded': 6, 'contact_lost': 7, 'force_off_target': 8,
                      'force_unmeasured': 9}
OUTCOME_MEANINGS = {
    'ok': 'the task was done, and done safely',
    'other_link_first': 'a link other than the tip struck the wall first',
    'no_impact': 'the tip never touched the wall',
    'qp_failure': "the controller's QP failed (a fallback torque was commanded)",
    'bound_exceeded': f'an impact took more than {BOUND_TOLERANCE} x the impulsive-torque bound',
    'contact_lost': 'stabilization: the measured force fell below the contact threshold in '
                    'the last second',
    'force_off_target': f'stabilization: the mean force of the last 0.5 s is more than '
                        f'{FORCE_TOLERANCE:.0%} off f*',
    'force_unmeasured': 'stabilization: no force record to judge the task by (--no-record)',
}


def failures_of(summary: Dict[str, Any], scenario: str) -> List[str]:
    """Every way the run failed its task, in the order of :data:`OUTCOME_EXIT_CODES`.

    The task: the tip reaches the wall and strikes it before any other link (a run in which
    only other links struck is other_link_first, then no_impact: a crash is not hidden behind
    a tip that never arrived); every impact of
    every link stays within :data:`BOUND_TOLERANCE` of the bound (the whole-arm ratio); no QP
    fails; for stabilization, contact is kept over the last second and the mean force of the
    last 0.5 s is within :data:`FORCE_TOLERANCE` of f*.
    """
    out = []
    impacts = summary['impacts']
    if impacts and not impacts[0]['tip_impact']:
        out.append('other_link_first')
    if not any(r['tip_impact'] for r in impacts):
        out.append('no_impact')
    if summary['qp_failures']:
        out.append('qp_failure')
    if summary['max_impulsive_torque_ratio'] > BOUND_TOLERANCE:
        out.append('bound_exceeded')
    if scenario == 'stabilization' and 'no_impact' not in out:
        if summary.get('post_impact_force_mean_N') is None:
            out.append('force_unmeasured')
        else:
            if not summary.get('contact_maintained'):
                out.append('contact_lost')
            error = summary.get('post_impact_force_error_ratio')
            if error is None or error > FORCE_TOLERANCE:
                out.append('force_off_target')
    return out


def judge(summary: Dict[str, Any], scenario: str) -> None:
    """Set ``failures`` (every failure) and ``outcome`` (the first, or ok) of a summary."""
    summary['failures'] = failures_of(summary, scenario)
    summary['outcome'] = summary['failures'][0] if summary['failures'] else 'ok'


def exit_code(summary: Dict[str, Any]) -> int:
    """The exit code of a run's outcome (0 only for ok)."""
    return OUTCOME_EXIT_CODES.get(summary.get('outcome'), 1)


def summarize(out_dir: Path, params: Dict[str, Dict[str, Any]], scenario: str, mode: str,
              wall_time_s: float, bag_dir: Optional[Path]) -> Dict[str, Any]:
    """Assemble the summary dict (documented field by field in the README)."""
    bridge = _read_json(out_dir / 'bridge_report.json', 'sim_bridge')
    ctl_report = _read_json(out_dir / 'controller_report.json', 'controller')
    cfg = controller_config(params[CONTROLLER])
    model = RobotModel.from_name(cfg.robot, cfg.contact_frame or None,
                                 cfg.contact_offset or None, cfg.tool_axis, cfg.gravity)
    from impact_qp.core.controller import ImpactController
    ctl = ImpactController(cfg, model)   # applies the limit overrides to `model`
    n = unit_normal(cfg.wall_normal)
    dtau_bound = ctl.dtau_max
    joint_names = model.joint_names

    impacts = []
    first_q = None          # configuration of the first tip impact, model joint order
    first_sim = None        # the simulator's closed form at that impact
    for ev in bridge.get('impacts', []):
        order = [ev['joint_names'].index(j) for j in joint_names] if 'joint_names' in ev \
            else list(range(model.n))
        rec = _impact_record(ev, order, model, n, cfg, dtau_bound)
        if rec['tip_impact'] and first_q is None:
            first_q = np.asarray(ev['q'], float)[order]
            lever = ev.get('normal_lever')
            if lever is not None:
                c_sim = float(params[BRIDGE].get('restitution', cfg.restitution_max))
                first_sim = max_normal_velocity_from_lever(
                    np.asarray(lever, float)[order], c_sim, cfg.impact_duration_s, dtau_bound)
        impacts.append(rec)
    tip_impacts = [r for r in impacts if r['tip_impact']]
    errors = [r['jump_prediction_error'] for r in tip_impacts
              if r['jump_prediction_error'] is not None]
    errors_fast = [r['jump_prediction_error'] for r in tip_impacts
                   if r['jump_prediction_error'] is not None and
                   r['normal_velocity_pre_mps'] >= cfg.restitution_velocity_threshold]

    counters = ctl_report.get('counters', {})
    if ctl_report.get('desired_force') is not None:
        # f* in force at the end of the run: a live change sets the task it is judged by.
        cfg.update({'desired_force': float(ctl_report['desired_force'])})
    sim_duration = float(bridge.get('sim_time_s', 0.0))
    summary: Dict[str, Any] = {
        'scenario': scenario, 'mode': mode, 'robot': cfg.robot,
        'engine': params[BRIDGE].get('engine', 'pybullet'),
        'seed': params[BRIDGE].get('seed', 0),
        'wall_distance_m': bridge.get('wall_distance_m'),
        'control_rate_hz': cfg.control_rate_hz,
        'physics_rate_hz': params[BRIDGE].get('physics_rate_hz', 1000.0),
        'sim_duration_s': sim_duration, 'wall_time_s': wall_time_s,
        'first_contact_velocity_mps': (tip_impacts[0]['normal_velocity_pre_mps']
                                       if tip_impacts else None),
        'first_contact_link': impacts[0]['links'] if impacts else None,
        'impact_count': len(impacts),
        'tip_impacts': len(tip_impacts),
        'other_link_impacts': len(impacts) - len(tip_impacts),
        'other_link_contact_steps': bridge.get('other_link_contact_steps'),
        'impacts': impacts,
        'impulsive_torque_bound_Nm': dtau_bound.tolist(),
        # Whole arm: every link's contact impulse, Σ_l J_lᵀ Π_l / δt, over every impact.
        'max_impulsive_torque_ratio': max((r['impulsive_torque_ratio'] for r in impacts),
                                          default=0.0),
        'max_impulsive_torque_ratio_from_jump': max(
            (r['impulsive_torque_ratio_from_jump'] for r in impacts
             if r['impulsive_torque_ratio_from_jump'] is not None), default=0.0),
        # The tip's contact impulse alone, J_tipᵀ Π_tip / δt (what the paper's model bounds).
        'max_impulsive_torque_ratio_tip': max((r['impulsive_torque_ratio_tip'] for r in impacts),
                                              default=0.0),
        'max_torque_ratio': ctl_report.get('max_torque_ratio'),
        'qp_failures': counters.get('qp_failures', 0),
        'fallback_steps': counters.get('fallback_steps', 0),
        'separation_gate_steps': counters.get('separation_gate_steps', 0),
        'qp_cold_retries': counters.get('qp_cold_retries', 0),
        # The robust form's identified extra delay (core.delay.DelayIdentifier; None: open).
        'delay_identified': counters.get('delay_identified'),
        'controller_steps': counters.get('steps', 0),
        'impacts_detected_by_controller': ctl_report.get('impacts_detected', 0),
        # (22) at each tip impact's measured pre-impact state, with the restitution the
        # simulator applies at that speed (restitution_for_speed): over all tip impacts, and
        # over those fast enough to rebound.
        'jump_prediction_error_median': float(np.median(errors)) if errors else None,
        'jump_prediction_error_median_above_threshold': (float(np.median(errors_fast))
                                                         if errors_fast else None),
        'restitution_velocity_threshold_mps': cfg.restitution_velocity_threshold,
        'touchdowns': sum(1 for r in tip_impacts if r['touchdown']),
        'first_impact_jump_prediction_error': errors[0] if errors else None,
        'jump_model': cfg.jump_model,
        'controller_step_ms': ctl_report.get('controller_step_ms'),
        'real_time_factor': bridge.get('real_time_factor'),
        'bridge_missed_commands': bridge.get('missed_commands'),
        'bridge_rejected_commands': bridge.get('rejected_commands'),
    }
    # Consistency check (the controller's model and code, at the first tip impact's
    # configuration), and the same limit from the simulator's own M, J and restitution.
    summary['closed_form_max_normal_velocity_mps'] = (
        tip_impacts[0]['closed_form_max_normal_velocity_mps'] if tip_impacts else None)
    summary['closed_form_max_normal_velocity_sim_mps'] = first_sim
    # The same closed form with the restitution and bound the controller's constraints use:
    # the robust form's c_max and δτ_max / (1 + ρ) (core/robust.py), or the nominal ones.
    summary['robust'] = bool(cfg.robust)
    summary['closed_form_max_normal_velocity_controller_mps'] = None
    if tip_impacts:
        imp = ctl.impact_parameters()
        st0 = model.update(first_q, np.zeros(model.n))
        summary['closed_form_max_normal_velocity_controller_mps'] = \
            max_normal_velocity_closed_form(st0.J, st0.M_inv, n, imp.restitution_max,
                                            cfg.impact_duration_s, imp.dtau_max)
    if bag_dir is not None:
        _bag_metrics(summary, bag_dir, model, n, cfg, scenario)
    judge(summary, scenario)
    if scenario == 'max-impulse' and tip_impacts:
        f_static = max_static_normal_force(model, first_q, n)
        summary['average_impulsive_force_N'] = tip_impacts[0]['average_force_N']
        summary['max_static_normal_force_N'] = f_static
        summary['impulsive_to_static_force_ratio'] = tip_impacts[0]['average_force_N'] / f_static
    return summary


def generalized_impulse_between(model: RobotModel, q0: np.ndarray, dq0: np.ndarray,
                                dq1: np.ndarray, tau: np.ndarray, dt: float) -> np.ndarray:
    """Generalised impulse the arm received from anything but its motors between two samples
    Δt apart, p = M(q⁻)(q̇⁺ − q̇⁻) − Δt (τ − N(q⁻, q̇⁻)), τ the torque applied in between
    [N m s per joint]. It is ~0 in free flight and Σ_l J_lᵀ Π_l across an impact."""
    st = model.update(q0, dq0)
    return st.M @ (dq1 - dq0) - dt * (tau - st.N)


def _bag_impulse_ratio(model: RobotModel, samples, delta_t: float,
                       bound: np.ndarray) -> Optional[float]:
    """Largest |p_i| / δt / bound_i over consecutive joint-state samples (the whole-arm figure
    from the bag alone; each sample's effort is the torque applied since the previous one)."""
    worst = None
    for (t0, q0, dq0, _), (t1, _q1, dq1, tau) in zip(samples, samples[1:]):
        if tau is None or not t1 > t0:
            continue
        p = generalized_impulse_between(model, q0, dq0, dq1, tau, t1 - t0)
        ratio = float(np.max(np.abs(p) / delta_t / bound))
        worst = ratio if worst is None else max(worst, ratio)
    return worst


def _bag_metrics(summary: Dict[str, Any], bag_dir: Path, model: RobotModel, n: np.ndarray,
                 cfg: ControllerConfig, scenario: str) -> None:
    topics = ['/joint_states', '/force_torque_sensor_broadcaster/wrench']
    data = read_bag_topics(bag_dir, topics)
    names = model.joint_names
    lim = model.limits
    v_viol = p_viol = 0
    v_ratio = 0.0
    samples = []
    for _, msg in data['/joint_states']:
        idx = [list(msg.name).index(j) for j in names]
        q = np.asarray(msg.position, float)[idx]
        dq = np.asarray(msg.velocity, float)[idx]
        effort = np.asarray(msg.effort, float)[idx] if len(msg.effort) == len(msg.name) \
            else None
        samples.append((msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec, q, dq, effort))
        v_viol += int(np.any(np.abs(dq) > lim.dq_max * (1 + 1e-9)))
        v_ratio = max(v_ratio, float(np.max(np.abs(dq) / lim.dq_max)))
        p_viol += int(np.any(q < lim.q_min) or np.any(q > lim.q_max))
    summary['max_impulsive_torque_ratio_bag'] = _bag_impulse_ratio(
        model, samples, cfg.impact_duration_s, np.asarray(summary['impulsive_torque_bound_Nm']))
    summary['joint_velocity_limit_violations'] = v_viol
    summary['max_joint_velocity_ratio'] = v_ratio
    summary['joint_position_limit_violations'] = p_viol
    summary['joint_state_samples'] = len(data['/joint_states'])
    if scenario != 'stabilization':
        return
    wrench = data['/force_torque_sensor_broadcaster/wrench']
    t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec for _, m in wrench])
    f_n = np.array([n @ np.array([m.wrench.force.x, m.wrench.force.y, m.wrench.force.z])
                    for _, m in wrench])
    force_metrics(summary, t, f_n, cfg)


def force_metrics(summary: Dict[str, Any], t: np.ndarray, f_n: np.ndarray,
                  cfg: ControllerConfig) -> None:
    """The stabilization fields of ``summary`` from the measured normal force ``f_n`` [N]
    at the times ``t`` [s] (the wrench messages of the bag, or a direct run's series)."""
    summary['desired_force_N'] = cfg.desired_force
    if t.size == 0:
        return
    end = t.max()
    last_half = f_n[t > end - 0.5]
    last_second = f_n[t > end - 1.0]
    summary['post_impact_force_mean_N'] = float(np.mean(last_half)) if last_half.size else None
    summary['post_impact_force_std_N'] = float(np.std(last_half)) if last_half.size else None
    from impact_qp.core.robust import UncertaintySet, contact_force_threshold
    threshold = contact_force_threshold(cfg.contact_force_threshold, UncertaintySet.of(cfg))
    summary['contact_threshold_N'] = threshold
    summary['contact_maintained'] = bool(last_second.size and np.all(last_second > threshold))
    summary['post_impact_force_error_ratio'] = (
        abs(summary['post_impact_force_mean_N'] - cfg.desired_force) / cfg.desired_force
        if last_half.size and cfg.desired_force > 0 else None)
