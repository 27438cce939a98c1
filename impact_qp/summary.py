"""``summary.json`` of one experiment, from the nodes' reports and the recorded bag (SI units).

The prediction fields re-evaluate the core's impact model at the *measured* pre-impact state of
each impact (the bridge's ground truth), so they measure the model, not the controller's timing.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from impact_qp.config import ControllerConfig, PARAMS_BY_NAME
from impact_qp.experiment import BRIDGE, CONTROLLER, ExperimentError
from impact_qp.impact_model import joint_velocity_jump_eq22, unit_normal
from impact_qp.robot_model import RobotModel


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


def summarize(out_dir: Path, params: Dict[str, Dict[str, Any]], scenario: str, mode: str,
              wall_time_s: float, bag_dir: Optional[Path]) -> Dict[str, Any]:
    """Assemble the summary dict (documented field by field in the README)."""
    bridge = _read_json(out_dir / 'bridge_report.json', 'sim_bridge')
    ctl_report = _read_json(out_dir / 'controller_report.json', 'controller')
    cfg = controller_config(params[CONTROLLER])
    model = RobotModel.from_name(cfg.robot, cfg.contact_frame or None,
                                 cfg.contact_offset or None)
    from impact_qp.controller import ImpactController
    ctl = ImpactController(cfg, model)   # applies the limit overrides to `model`
    n = unit_normal(cfg.wall_normal)
    dtau_bound = ctl.dtau_max
    joint_names = model.joint_names

    impacts = []
    ratios, errors = [], []
    first_q = None          # configuration of the first impact, model joint order
    for ev in bridge.get('impacts', []):
        order = [ev['joint_names'].index(j) for j in joint_names] if 'joint_names' in ev \
            else list(range(model.n))
        q = np.asarray(ev['q'], float)[order]
        dq_pre = np.asarray(ev['dq_pre'], float)[order]
        if first_q is None:
            first_q = q
        st = model.update(q, dq_pre)
        pred_jump = joint_velocity_jump_eq22(st.J, st.M_inv, n, cfg.restitution_max, dq_pre,
                                             cfg.jump_model)
        pred_dtau = st.M @ pred_jump / cfg.impact_duration_s
        meas_jump = np.asarray(ev['measured_joint_velocity_jump'], float)[order]
        meas_dtau = np.asarray(ev['measured_impulsive_torque_Nm'], float)[order]
        ratios.append(float(np.max(np.abs(meas_dtau) / dtau_bound)))
        if np.linalg.norm(meas_jump) > 1e-9:
            errors.append(float(np.linalg.norm(meas_jump - pred_jump) / np.linalg.norm(meas_jump)))
        impacts.append({
            't_s': ev['t_s'],
            'normal_velocity_pre_mps': ev['normal_velocity_pre_mps'],
            'normal_velocity_post_mps': ev['normal_velocity_post_mps'],
            'impulse_Ns': ev['impulse_Ns'],
            'average_force_N': ev['average_force_N'],
            'measured_impulsive_torque_Nm': meas_dtau.tolist(),
            'predicted_impulsive_torque_Nm': pred_dtau.tolist(),
            'measured_joint_velocity_jump': meas_jump.tolist(),
            'predicted_joint_velocity_jump': pred_jump.tolist(),
            'impulsive_torque_ratio': ratios[-1],
            'restitution_ratio': ev.get('restitution_ratio'),
            'other_links_in_contact': ev.get('other_links_in_contact', False),
        })

    counters = ctl_report.get('counters', {})
    sim_duration = float(bridge.get('sim_time_s', 0.0))
    summary: Dict[str, Any] = {
        'scenario': scenario, 'mode': mode, 'robot': cfg.robot,
        'seed': params[BRIDGE].get('seed', 0),
        'wall_distance_m': bridge.get('wall_distance_m'),
        'control_rate_hz': cfg.control_rate_hz,
        'physics_rate_hz': params[BRIDGE].get('physics_rate_hz', 1000.0),
        'sim_duration_s': sim_duration, 'wall_time_s': wall_time_s,
        'first_contact_velocity_mps': impacts[0]['normal_velocity_pre_mps'] if impacts else None,
        'impact_count': len(impacts),
        'impacts': impacts,
        'impulsive_torque_bound_Nm': dtau_bound.tolist(),
        'max_impulsive_torque_ratio': max(ratios) if ratios else 0.0,
        'max_torque_ratio': ctl_report.get('max_torque_ratio'),
        'qp_failures': counters.get('qp_failures', 0),
        'fallback_steps': counters.get('fallback_steps', 0),
        'separation_gate_steps': counters.get('separation_gate_steps', 0),
        'qp_cold_retries': counters.get('qp_cold_retries', 0),
        'controller_steps': counters.get('steps', 0),
        'impacts_detected_by_controller': ctl_report.get('impacts_detected', 0),
        'jump_prediction_error_median': float(np.median(errors)) if errors else None,
        # The first impact is a free-flight one; later contacts include pushes and sub-threshold
        # (inelastic) re-contacts, which the rigid rebound model does not describe.
        'first_impact_jump_prediction_error': errors[0] if errors else None,
        'jump_model': cfg.jump_model,
        'controller_step_ms': ctl_report.get('controller_step_ms'),
        'real_time_factor': bridge.get('real_time_factor'),
        'bridge_missed_commands': bridge.get('missed_commands'),
        'bridge_rejected_commands': bridge.get('rejected_commands'),
    }
    closed_form = None
    if impacts:
        from impact_qp.impact_model import max_normal_velocity_closed_form
        st = model.update(first_q, np.zeros(model.n))
        closed_form = max_normal_velocity_closed_form(st.J, st.M_inv, n, cfg.restitution_max,
                                                      cfg.impact_duration_s, dtau_bound)
    summary['closed_form_max_normal_velocity_mps'] = closed_form

    if bag_dir is not None:
        _bag_metrics(summary, bag_dir, model, n, cfg, scenario)
    if scenario == 'max-impulse' and impacts:
        f_static = max_static_normal_force(model, first_q, n)
        summary['average_impulsive_force_N'] = impacts[0]['average_force_N']
        summary['max_static_normal_force_N'] = f_static
        summary['impulsive_to_static_force_ratio'] = impacts[0]['average_force_N'] / f_static
    return summary


def _bag_metrics(summary: Dict[str, Any], bag_dir: Path, model: RobotModel, n: np.ndarray,
                 cfg: ControllerConfig, scenario: str) -> None:
    topics = ['/joint_states', '/force_torque_sensor_broadcaster/wrench']
    data = read_bag_topics(bag_dir, topics)
    names = model.joint_names
    lim = model.limits
    v_viol = p_viol = 0
    v_ratio = 0.0
    for _, msg in data['/joint_states']:
        idx = [list(msg.name).index(j) for j in names]
        q = np.asarray(msg.position, float)[idx]
        dq = np.asarray(msg.velocity, float)[idx]
        v_viol += int(np.any(np.abs(dq) > lim.dq_max * (1 + 1e-9)))
        v_ratio = max(v_ratio, float(np.max(np.abs(dq) / lim.dq_max)))
        p_viol += int(np.any(q < lim.q_min) or np.any(q > lim.q_max))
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
    summary['desired_force_N'] = cfg.desired_force
    if t.size == 0:
        return
    end = t.max()
    last_half = f_n[t > end - 0.5]
    last_second = f_n[t > end - 1.0]
    summary['post_impact_force_mean_N'] = float(np.mean(last_half)) if last_half.size else None
    summary['post_impact_force_std_N'] = float(np.std(last_half)) if last_half.size else None
    summary['contact_maintained'] = bool(last_second.size and np.all(
        last_second > cfg.contact_force_threshold))
    summary['post_impact_force_error_ratio'] = (
        abs(summary['post_impact_force_mean_N'] - cfg.desired_force) / cfg.desired_force
        if last_half.size and cfg.desired_force > 0 else None)
