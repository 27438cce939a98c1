# SPDX-License-Identifier: BSD-3-Clause
"""Human-readable table of a summary (the last thing ``impact_qp experiment`` prints)."""

from __future__ import annotations

from typing import Any, Dict, List


def _fmt(value: Any, unit: str = '', digits: int = 3) -> str:
    if value is None:
        return '-'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, float):
        return f'{value:.{digits}g}{unit}'
    return f'{value}{unit}'


def _fixed(value: Any, decimals: int = 4, unit: str = '') -> str:
    """Fixed decimals, for figures judged against a threshold near 1 (ratios, factors)."""
    if value is None or isinstance(value, bool) or not isinstance(value, (int, float)):
        return _fmt(value, unit)
    return f'{value:.{decimals}f}{unit}'


def format_summary(s: Dict[str, Any]) -> str:
    """A two-column table of the figures that matter for the scenario."""
    rows: List[tuple] = [
        ('scenario / mode', f"{s['scenario']} / {s['mode']}"),
        ('outcome', _fmt(s.get('outcome'))),
        ('robot, wall distance', f"{s['robot']}, {_fmt(s.get('wall_distance_m'), ' m')}"),
        ('physics engine', s.get('engine', 'pybullet')),
        ('first contact velocity', _fmt(s.get('first_contact_velocity_mps'), ' m/s')),
        ('closed-form max velocity', _fmt(s.get('closed_form_max_normal_velocity_mps'),
                                          ' m/s')),
        ('impacts (bridge / detected)', f"{s['impact_count']} / "
                                        f"{s.get('impacts_detected_by_controller')}"),
        ('impacts of other links / steps', f"{s.get('other_link_impacts')} / "
                                           f"{s.get('other_link_contact_steps')}"),
        ('max |impulsive torque| / bound', f"{_fixed(s.get('max_impulsive_torque_ratio'))} "
                                           'whole arm, '
                                           f"{_fixed(s.get('max_impulsive_torque_ratio_tip'))} "
                                           'tip'),
        ('max |torque| / limit', _fixed(s.get('max_torque_ratio'))),
        ('QP failures / fallback steps', f"{s.get('qp_failures')} / {s.get('fallback_steps')}"),
        ('joint vel / pos limit violations', f"{s.get('joint_velocity_limit_violations')} / "
                                             f"{s.get('joint_position_limit_violations')}"),
        ('jump prediction error (median / 1st)',
         f"{_fmt(s.get('jump_prediction_error_median'))} / "
         f"{_fmt(s.get('first_impact_jump_prediction_error'))}"),
    ]
    if s['scenario'] == 'stabilization':
        rows += [
            ('desired force f*', _fmt(s.get('desired_force_N'), ' N')),
            ('force mean / std (last 0.5 s)',
             f"{_fixed(s.get('post_impact_force_mean_N'), 3, ' N')} / "
             f"{_fmt(s.get('post_impact_force_std_N'), ' N')}"),
            ('contact kept (last 1 s)', _fmt(s.get('contact_maintained'))),
        ]
    if s['scenario'] == 'max-impulse':
        rows += [
            ('average impulsive force', _fmt(s.get('average_impulsive_force_N'), ' N')),
            ('max static normal force', _fmt(s.get('max_static_normal_force_N'), ' N')),
            ('impulsive / static', _fixed(s.get('impulsive_to_static_force_ratio'), 2)),
        ]
    step = s.get('controller_step_ms') or {}
    rows += [
        ('controller step p50 / p99 / max', f"{_fmt(step.get('p50'), ' ms')} / "
                                            f"{_fmt(step.get('p99'), ' ms')} / "
                                            f"{_fmt(step.get('max'), ' ms')}"),
        ('sim time / wall time', f"{_fmt(s.get('sim_duration_s'), ' s')} / "
                                 f"{_fmt(s.get('wall_time_s'), ' s')}"),
        ('real-time factor', _fixed(s.get('real_time_factor'), 2)),
    ]
    width = max(len(r[0]) for r in rows)
    return '\n'.join(f'  {name:<{width}}  {value}' for name, value in rows)
