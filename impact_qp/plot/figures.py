# SPDX-License-Identifier: BSD-3-Clause
"""Drawing the paper's figures from the series of a bag, and the ``impact_qp plot`` command.

Each ``_fig_*`` function draws one figure on its own :class:`~matplotlib.figure.Figure` (no
pyplot, no global figure state) and returns the PNG's path and the number of points of each
series; :func:`plot_bag` reads the bag (:mod:`impact_qp.plot.series`) and draws all four.
"""

import argparse
import math
import os
import pathlib
import sys
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import matplotlib
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import numpy as np

from impact_qp.core.errors import ConfigurationError
from impact_qp.plot.series import (
    _impact_scalar, _impact_times, _num, _reorder, _status_scalar, _status_vector, _vector3,
    BagData, read_bag, resolve_normal)

#: Figure names (file stems), in the order :func:`plot_bag` writes them.
FIGURES = ('contact_velocity', 'joint_torques', 'contact_force', 'impulsive_force')
#: Below this measured normal force [N] over the whole bag, the figures say "no contact".
CONTACT_FORCE_N = 1.0
#: Impact duration δt [s] assumed when an impact record does not carry one.
DEFAULT_IMPACT_DURATION_S = 0.005
#: Minimum width of an impact span, as a fraction of the plotted time range.
MIN_SPAN_FRACTION = 0.006
DPI = 110
IMPACT_COLOR = '#f4a6a6'  # light red, as in the paper
TIME_LABEL = 'time t [s] (sim time)'

Series = Dict[str, Dict[str, int]]


# --------------------------------------------------------------------------------------------
# Drawing helpers
# --------------------------------------------------------------------------------------------

def _time_range(data: BagData) -> Tuple[float, float]:
    times = [arr for arr in (data.js_t, data.wrench_t, _impact_times(data)) if arr.size]
    status_t = np.array([float(rec['t']) for rec in data.status])
    if status_t.size:
        times.append(status_t)
    if not times:
        return 0.0, 1.0
    joined = np.concatenate(times)
    joined = joined[np.isfinite(joined)]
    if not joined.size:
        return 0.0, 1.0
    low, high = float(joined.min()), float(joined.max())
    return (low, high) if high > low else (low - 0.5, high + 0.5)


def _shade_impacts(ax: Axes, data: BagData, span: Tuple[float, float]) -> int:
    """Shade each impact instant; return the number of spans drawn."""
    min_width = MIN_SPAN_FRACTION * (span[1] - span[0])
    for i, rec in enumerate(data.impacts):
        duration = _num(rec.get('impact_duration_s'))
        if not math.isfinite(duration) or duration <= 0:
            duration = DEFAULT_IMPACT_DURATION_S
        start = float(rec['t_s'])
        ax.axvspan(start, start + max(duration, min_width), color=IMPACT_COLOR, alpha=0.6,
                   lw=0, zorder=0, label='impact (sim)' if i == 0 else None)
    if not data.impacts:
        ax.axvspan(math.nan, math.nan, color=IMPACT_COLOR, alpha=0.6, lw=0,
                   label='impact (sim): none')
    return len(data.impacts)


def _notes(data: BagData, extra: Iterable[str] = ()) -> List[str]:
    """The title's notes. Fallbacks are counted as the summary counts them: the controller's
    ``fallback_steps`` (its last status's counter), and apart from those the node's fallback
    commands outside the control steps (its watchdog's stale_state once the last joint state
    is old, a rejected state, an exception), by reason."""
    notes = list(extra)
    if not data.impacts:
        notes.append('no impacts')
    steps = 0
    for rec in reversed(data.status):
        counters = rec.get('counters')
        if isinstance(counters, dict) and 'fallback_steps' in counters:
            value = _num(counters['fallback_steps'])
            steps = int(value) if math.isfinite(value) else 0
            break
    if steps:
        notes.append(f'{steps} fallback steps')
    fallbacks = getattr(data, 'fallbacks', None) or {}
    if fallbacks:
        notes.append(', '.join(f'{n} {reason}' for reason, n in sorted(fallbacks.items())) +
                     ' fallback commands (not control steps)')
    unreadable = data.status_reduced - sum(fallbacks.values())
    if unreadable > 0:
        notes.append(f'{unreadable} unreadable status msgs skipped')
    malformed = sum(data.skipped.values())
    if malformed:
        notes.append(f'{malformed} malformed msgs skipped')
    return notes


def _title(ax_or_fig: Any, title: str, data: BagData, notes: Sequence[str]) -> None:
    context = []
    for rec in data.status:
        if 'formulation' in rec:
            context.append(f"{rec['formulation']} QP")
            if rec.get('task_set'):
                context.append(f"tasks: {rec['task_set']}")
            break
    if context:
        title = f'{title} - {", ".join(context)}'
    if notes:
        title += '\n(' + '; '.join(notes) + ')'
    if isinstance(ax_or_fig, Figure):
        ax_or_fig.suptitle(title)
    else:
        ax_or_fig.set_title(title)


def _new_figure(size: Tuple[float, float]) -> Figure:
    fig = Figure(figsize=size, dpi=DPI, layout='constrained')
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, out_dir: pathlib.Path, name: str) -> pathlib.Path:
    path = out_dir / f'{name}.png'
    fig.savefig(path, format='png')
    return path


def _normal_force(data: BagData, normal: np.ndarray) -> np.ndarray:
    return data.wrench_force @ normal


def _contact_note(data: BagData, force_n: np.ndarray) -> List[str]:
    if not force_n.size:
        return ['no contact force messages']
    finite = force_n[np.isfinite(force_n)]
    if not finite.size or float(np.max(finite)) < CONTACT_FORCE_N:
        return [f'no contact: nᵀf < {CONTACT_FORCE_N:g} N']
    return []


def _normal_text(normal: np.ndarray) -> str:
    return 'n = (' + ', '.join(f'{v:.3g}' for v in normal) + ')'


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

def _fig_contact_velocity(data: BagData, out_dir: pathlib.Path,
                          span: Tuple[float, float]) -> Tuple[pathlib.Path, Dict[str, int]]:
    """Figs. 3 and 5: contact normal velocity over time, impacts shaded."""
    fig = _new_figure((9.0, 4.8))
    ax = fig.add_subplot()
    t, v_n = _status_scalar(data, 'normal_velocity')
    t_imp = _impact_times(data)
    v_pre = _impact_scalar(data, 'normal_velocity_pre_mps')
    v_post = _impact_scalar(data, 'normal_velocity_post_mps')
    impacts = _shade_impacts(ax, data, span)
    ax.axhline(0.0, color='0.6', lw=0.8, zorder=1)
    ax.plot(t, v_n, color='tab:blue', lw=1.6, label=r'$v_n$ (controller status)')
    ax.plot(t_imp, v_pre, 'v', color='tab:red', ms=7, ls='none',
            label=r'$v_n^-$ before impact (sim)')
    ax.plot(t_imp, v_post, '^', color='tab:purple', ms=7, ls='none',
            label=r'$v_n^+$ after impact (sim)')
    for t_i, v_i in zip(t_imp, v_pre):
        if math.isfinite(v_i):
            ax.annotate(f'{v_i:.3f} m/s', (t_i, v_i), xytext=(6, 6),
                        textcoords='offset points', fontsize=8, color='tab:red')
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(r'contact normal velocity $v_n$ [m/s] ($>0$ approaching)')
    ax.margins(y=0.12)
    ax.set_xlim(*span)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=9)
    notes = _notes(data, [] if t.size else ['no controller status'])
    _title(ax, 'Contact velocity (paper Figs. 3, 5)', data, notes)
    path = _save(fig, out_dir, 'contact_velocity')
    return path, {'normal_velocity': int(t.size), 'impact_velocity_pre': int(t_imp.size),
                  'impact_velocity_post': int(t_imp.size), 'impacts': impacts}


def _column(t: np.ndarray, values: np.ndarray, i: int) -> Tuple[np.ndarray, np.ndarray]:
    """Return (t, values[:, i]), or two empty arrays when there is no joint column i."""
    if i >= values.shape[1]:
        return np.empty(0), np.empty(0)
    return t, values[:, i]


def _fig_joint_torques(data: BagData, out_dir: pathlib.Path,
                       span: Tuple[float, float]) -> Tuple[pathlib.Path, Dict[str, int]]:
    """Figs. 4 and 6: applied, predicted impulsive, bound and measured impulsive torques."""
    joints = data.joints
    n = len(joints)
    cols = 1 if n <= 1 else 2
    rows = max(1, math.ceil(n / cols))
    fig = _new_figure((11.0, 1.2 + 2.3 * rows))
    axes = fig.subplots(rows, cols, sharex=True, squeeze=False).reshape(-1)
    t_pred, pred = _status_vector(data, 'predicted_dtau')
    t_bound, bound = _status_vector(data, 'dtau_bound')
    t_imp = _impact_times(data)
    # The whole arm's impulsive torque (every contacting link); the tip's alone from a bridge
    # that does not report it.
    measured = np.array(
        [_reorder(rec.get('whole_arm_impulsive_torque_Nm',
                          rec.get('measured_impulsive_torque_Nm')), rec.get('joint_names'),
                  joints)
         for rec in data.impacts], dtype=float).reshape(len(data.impacts), n)
    impacts = 0
    for i, ax in enumerate(axes):
        if i >= max(n, 1):
            ax.set_axis_off()
            continue
        impacts = _shade_impacts(ax, data, span)
        effort = _column(data.js_t, data.js_effort, i)
        predicted = _column(t_pred, pred, i)
        bounds = _column(t_bound, bound, i)
        ax.plot(*effort, color='tab:blue', lw=1.4, ls='-',
                label=r'$\tau$ applied (/joint_states effort)')
        ax.plot(*predicted, color='tab:orange', lw=1.4, ls='--',
                label=r'$\delta\tau$ predicted (status)')
        ax.plot(*bounds, color='tab:red', lw=1.1, ls=':', label=r'$\pm\delta\tau_{max}$ bound')
        ax.plot(bounds[0], -bounds[1], color='tab:red', lw=1.1, ls=':')
        ax.plot(*_column(t_imp, measured, i), 'o', color='tab:green', ms=6, ls='none',
                label=r'$\delta\tau$ measured at impact, whole arm (sim)')
        ax.set_ylabel(f'{joints[i]} [Nm]' if n else 'torque [Nm]')
        ax.grid(True, alpha=0.3)
        ax.set_xlim(*span)
    for ax in axes[-cols:]:
        if ax.axison:
            ax.set_xlabel(TIME_LABEL)
    if n and rows * cols > n:  # an odd joint count: label the last axis of the other column
        axes[n - 1 - (cols - 1)].tick_params(labelbottom=True)
        axes[n - 1 - (cols - 1)].set_xlabel(TIME_LABEL)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc='outside lower center', ncols=min(len(labels), 3),
               fontsize=9)
    notes = []
    if not data.js_t.size:
        notes.append('no /joint_states')
    if not t_pred.size:
        notes.append('no controller status')
    if not n:
        notes.append('no joint names')
    _title(fig, 'Joint torques and impulsive torques (paper Figs. 4, 6)', data,
           _notes(data, notes))
    path = _save(fig, out_dir, 'joint_torques')
    return path, {'effort': int(data.js_t.size), 'predicted_dtau': int(t_pred.size),
                  'dtau_bound': int(t_bound.size),
                  'measured_impulsive_torque': int(t_imp.size), 'impacts': impacts}


def _fig_contact_force(data: BagData, normal: np.ndarray, out_dir: pathlib.Path,
                       span: Tuple[float, float]) -> Tuple[pathlib.Path, Dict[str, int]]:
    """Fig. 7: measured normal force, desired force f* and the QP's force nᵀf_QP."""
    fig = _new_figure((9.0, 4.8))
    ax = fig.add_subplot()
    force_n = _normal_force(data, normal)
    t_des, f_des = _status_scalar(data, 'f_desired')
    qp = [(float(rec['t']), rec['f_qp']) for rec in data.status if 'f_qp' in rec]
    t_qp = np.array([t for t, _ in qp], dtype=float)
    f_qp = np.array([float(normal @ v) if (v := _vector3(f)) is not None else math.nan
                     for _, f in qp], dtype=float)
    impacts = _shade_impacts(ax, data, span)
    ax.plot(data.wrench_t, force_n, color='tab:green', lw=1.5,
            label=r'$n^T f$ measured (wrench)')
    ax.plot(t_des, f_des, color='tab:blue', lw=1.5, label=r'$f^*$ desired (status)')
    ax.plot(t_qp, f_qp, color='tab:red', lw=1.3, ls='--', label=r'$n^T f_{QP}$ (status)')
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(f'normal contact force [N], {_normal_text(normal)}')
    ax.set_xlim(*span)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=9)
    notes = _contact_note(data, force_n)
    if not t_des.size:
        notes.append('no controller status')
    _title(ax, 'Contact force regulation (paper Fig. 7)', data, _notes(data, notes))
    path = _save(fig, out_dir, 'contact_force')
    return path, {'force_normal': int(force_n.size), 'f_desired': int(t_des.size),
                  'f_qp_normal': int(t_qp.size), 'impacts': impacts}


def _draw_impulsive(ax: Axes, data: BagData, force_n: np.ndarray, rate: str,
                    span: Tuple[float, float]) -> int:
    """Draw the measured normal force and the annotated average impulsive forces on ``ax``."""
    t_imp = _impact_times(data)
    average = _impact_scalar(data, 'average_force_N')
    impulse = _impact_scalar(data, 'impulse_Ns')
    impacts = _shade_impacts(ax, data, span)
    ax.axhline(0.0, color='0.6', lw=0.8, zorder=1)
    ax.plot(data.wrench_t, force_n, color='tab:green', lw=1.2, marker='.', ms=3,
            drawstyle='steps-post', label=rf'$n^T f$ measured (wrench{rate})')
    finite = np.isfinite(average)
    ax.vlines(t_imp[finite], 0.0, average[finite], color='tab:red', lw=2.0)
    ax.plot(t_imp, average, 'D', color='tab:red', ms=7, ls='none',
            label=r'$\bar f = n^T\Pi/\delta t$ average impulsive force (sim)')
    for t_i, f_i, p_i in zip(t_imp, average, impulse):
        if math.isfinite(f_i) and span[0] <= t_i <= span[1]:
            text = f'{f_i:.1f} N'
            if math.isfinite(p_i):
                text += f'\n(Π = {p_i:.3g} N s)'
            ax.annotate(text, (t_i, f_i), xytext=(8, -4), textcoords='offset points',
                        fontsize=9, color='tab:red', va='top')
    ax.set_ylabel('normal force [N]')
    ax.set_xlim(*span)
    top = [arr[np.isfinite(arr)] for arr in (force_n, average)]
    top = [float(arr.max()) for arr in top if arr.size]
    if top and max(top) > 0:
        ax.set_ylim(top=1.15 * max(top))
    ax.grid(True, alpha=0.3)
    return impacts


def _fig_impulsive_force(data: BagData, normal: np.ndarray, out_dir: pathlib.Path,
                         span: Tuple[float, float]) -> Tuple[pathlib.Path, Dict[str, int]]:
    """Fig. 8: measured normal force with the average impulsive force of each impact.

    With impacts, a second panel zooms on the one of largest average force (from 10 samples
    before to 30 after) so that the sampling resolution of the measured force is visible.
    """
    force_n = _normal_force(data, normal)
    t_imp = _impact_times(data)
    period = 0.0
    if data.wrench_t.size > 1:
        steps = np.diff(data.wrench_t)
        steps = steps[steps > 0]
        period = float(np.median(steps)) if steps.size else 0.0
    rate = f' at {1.0 / period:.0f} Hz' if period > 0 else ''
    if t_imp.size:
        fig = _new_figure((9.0, 7.2))
        ax, zoom = fig.subplots(2, 1, height_ratios=(3, 2))
    else:
        fig = _new_figure((9.0, 4.8))
        ax, zoom = fig.add_subplot(), None
    impacts = _draw_impulsive(ax, data, force_n, rate, span)
    ax.set_xlabel(TIME_LABEL)
    ax.set_ylabel(f'normal force [N], {_normal_text(normal)}')
    ax.legend(loc='best', fontsize=9)
    if zoom is not None:
        step = period if period > 0 else DEFAULT_IMPACT_DURATION_S
        average = _impact_scalar(data, 'average_force_N')
        index = int(np.nanargmax(average)) if np.any(np.isfinite(average)) else 0
        t_zoom = float(t_imp[index])
        window = (t_zoom - 10 * step, t_zoom + 30 * step)
        _draw_impulsive(zoom, data, force_n, rate, window)
        zoom.set_xlabel(TIME_LABEL)
        zoom.set_title(f'zoom on the impact of largest average force (t = {t_zoom:.3f} s)',
                       fontsize=10)
    _title(ax, 'Impulsive force (paper Fig. 8)', data,
           _notes(data, _contact_note(data, force_n)))
    path = _save(fig, out_dir, 'impulsive_force')
    return path, {'force_normal': int(force_n.size), 'average_force': int(t_imp.size),
                  'impacts': impacts}


# --------------------------------------------------------------------------------------------
# Entry points
# --------------------------------------------------------------------------------------------

def plot_bag(bag_dir: Union[str, os.PathLike], out_dir: Union[str, os.PathLike], *,
             normal: Optional[Sequence[float]] = None, return_series: bool = False
             ) -> Union[List[pathlib.Path], Tuple[List[pathlib.Path], Series]]:
    """Write the paper's figures of one bag as PNG files; return their paths.

    :param bag_dir: rosbag2 MCAP bag directory (``metadata.yaml``, ``<name>_0.mcap``).
    :param out_dir: output directory (created when missing).
    :param normal: outward wall normal n (towards the robot) for the normal forces; ``None``
        (default) takes the status ``wall_normal`` when the bag has one, else (-1, 0, 0).
    :param return_series: also return, per figure name, the number of points of each series
        (``{'contact_velocity': {'normal_velocity': 300, ...}, ...}``).
    :returns: the paths of ``contact_velocity.png``, ``joint_torques.png``,
        ``contact_force.png`` and ``impulsive_force.png``, or ``(paths, series)``.
    :raises ConfigurationError: when the bag directory or its MCAP file is missing or
        unreadable, or ``normal`` is not a nonzero 3-vector.
    """
    data = read_bag(bag_dir)
    n_vec = resolve_normal(data, normal)
    out = pathlib.Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigurationError(f'cannot create output directory {out}: {err}') from err
    span = _time_range(data)
    with matplotlib.rc_context({'font.size': 10, 'axes.titlesize': 11}):
        results = [
            _fig_contact_velocity(data, out, span),
            _fig_joint_torques(data, out, span),
            _fig_contact_force(data, n_vec, out, span),
            _fig_impulsive_force(data, n_vec, out, span),
        ]
    paths = [path for path, _ in results]
    if return_series:
        return paths, {name: counts for name, (_, counts) in zip(FIGURES, results)}
    return paths


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Command line: ``impact_qp plot BAG --out DIR``; print the written paths."""
    parser = argparse.ArgumentParser(
        prog='impact_qp plot',
        description="Plot the paper's figures (contact velocity, joint torques, contact and "
                    'impulsive force) from a recorded bag as PNG files.')
    parser.add_argument('bag', metavar='BAG', help='rosbag2 MCAP bag directory')
    parser.add_argument('--out', metavar='DIR', required=True, help='output directory')
    parser.add_argument('--normal', metavar=('NX', 'NY', 'NZ'), type=float, nargs=3,
                        help='outward wall normal (default: from the status, else -1 0 0)')
    args = parser.parse_args(None if argv is None else list(argv))
    try:
        paths = plot_bag(args.bag, args.out, normal=args.normal)
    except ConfigurationError as err:
        print(f'impact_qp plot: error: {err}', file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0
