# SPDX-License-Identifier: BSD-3-Clause
"""The figures of a study: the safety figure against each drawn parameter, and its
distribution for each formulation."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

FLOOR = 0.01     # where a run without impact (ratio 0) is drawn on the log axes
STYLE = {'generic': dict(marker='x', color='tab:red'),
         'impact-aware': dict(marker='o', color='tab:blue')}


def _ok(rows, mode):
    return [r for r in rows if r['mode'] == mode and r.get('status') == 'ok']


def plot_study(out: Path, rows: List[Dict[str, Any]], params: Sequence[str],
               inputs: Dict[str, Any]) -> Dict[str, str]:
    """Write the figures into ``out``; {what: file name}."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    scenario, modes = inputs['scenario'], inputs['modes']
    files = {}
    varied = [p for p in params if len({r.get(p) for r in rows if r.get('status') == 'ok'}) > 1]
    if varied:
        cols = min(3, len(varied))
        nrows = int(math.ceil(len(varied) / cols))
        fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False,
                                 sharey=True)
        for ax, name in zip(axes.flat, varied):
            for mode in modes:
                sel = _ok(rows, mode)
                ax.plot([r[name] for r in sel], [max(r['safety_ratio'], FLOOR) for r in sel],
                        linestyle='none', markersize=3, alpha=0.6, label=mode,
                        **STYLE.get(mode, {}))
            ax.axhline(1.0, color='k', linestyle=':', linewidth=1)
            ax.set_xlabel(name)
            ax.set_yscale('log')
            ax.grid(True, alpha=0.3)
        for ax in axes[:, 0]:
            ax.set_ylabel('whole-arm |δτ| / bound')
        for ax in list(axes.flat)[len(varied):]:
            ax.set_visible(False)
        axes.flat[0].legend(fontsize=8)
        fig.suptitle(f'{scenario}: safety figure against each drawn parameter')
        fig.tight_layout()
        fig.savefig(out / 'safety_vs_parameters.png', dpi=100)
        plt.close(fig)
        files['safety_vs_parameters'] = 'safety_vs_parameters.png'
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    every = [max(r['safety_ratio'], FLOOR) for r in rows if r.get('status') == 'ok']
    bins = np.logspace(np.log10(min(every, default=FLOOR) * 0.95),
                       np.log10(max(every, default=1.0) * 1.05), 50)
    for mode in modes:
        # A run without impact (ratio 0) is drawn at FLOOR.
        ratios = np.sort([max(r['safety_ratio'], FLOOR) for r in _ok(rows, mode)])
        if not ratios.size:
            continue
        style = STYLE.get(mode, {})
        ax1.hist(ratios, bins=bins, alpha=0.6, color=style.get('color'),
                 label=f'{mode} (N = {ratios.size})')
        ax2.step(ratios, np.arange(1, ratios.size + 1) / ratios.size, where='post',
                 color=style.get('color'), label=mode)
    for ax in (ax1, ax2):
        ax.axvline(1.0, color='k', linestyle=':', linewidth=1, label='bound')
        ax.axvline(1.05, color='grey', linestyle='--', linewidth=1, label='1.05')
        ax.set_xscale('log')
        ax.set_xlabel(f'whole-arm impulsive-torque ratio |δτ| / bound (no impact: {FLOOR:g})')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    ax1.set_ylabel('samples')
    ax2.set_ylabel('fraction of samples ≤ ratio')
    fig.suptitle(f'{scenario}: distribution of the safety figure')
    fig.tight_layout()
    fig.savefig(out / 'ratio_distribution.png', dpi=100)
    plt.close(fig)
    files['ratio_distribution'] = 'ratio_distribution.png'
    return files
