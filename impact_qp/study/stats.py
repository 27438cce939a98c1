# SPDX-License-Identifier: BSD-3-Clause
"""The statistics of a study: proportions with their confidence intervals, the worst sample,
and which drawn parameter the safety figure depends on most."""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

# The safety figure's thresholds of a study: the bound itself and 5 % above it.
SAFE_THRESHOLDS = (1.0, 1.05)
FORCE_TOLERANCE = 0.05     # stabilization: |f - f*| <= 5 % of f*


def clopper_pearson(successes: int, n: int, confidence: float = 0.95) -> Tuple[float, float]:
    """Exact (Clopper-Pearson) interval of a binomial proportion."""
    from scipy.stats import beta
    if n <= 0:
        return (0.0, 1.0)
    alpha = 1.0 - confidence
    lo = 0.0 if successes == 0 else float(beta.ppf(alpha / 2, successes, n - successes + 1))
    hi = 1.0 if successes == n else float(beta.ppf(1 - alpha / 2, successes + 1, n - successes))
    return (lo, hi)


def wilson(successes: int, n: int, confidence: float = 0.95) -> Tuple[float, float]:
    """Wilson score interval of a binomial proportion."""
    from scipy.stats import norm
    if n <= 0:
        return (0.0, 1.0)
    z = float(norm.ppf(1 - (1 - confidence) / 2))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


INTERVALS = {'clopper-pearson': clopper_pearson, 'wilson': wilson}


def proportion(successes: int, n: int, method: str = 'clopper-pearson') -> Dict[str, Any]:
    """{'p', 'successes', 'n', 'ci95': [lo, hi], 'method'}."""
    lo, hi = INTERVALS[method](successes, n)
    return {'p': successes / n if n else None, 'successes': int(successes), 'n': int(n),
            'ci95': [lo, hi], 'method': method}


def spearman(x: Sequence[float], y: Sequence[float]) -> Optional[float]:
    """Spearman rank correlation (None when a variable is constant or too few points)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    from scipy.stats import spearmanr
    return float(spearmanr(x, y).statistic)


def mode_statistics(rows: List[Dict[str, Any]], params: Sequence[str], scenario: str,
                    method: str = 'clopper-pearson') -> Dict[str, Any]:
    """The statistics of one mode's rows (finished samples; failed runs are counted apart)."""
    ok = [r for r in rows if r.get('status') == 'ok']
    n = len(ok)
    ratios = np.array([float(r['safety_ratio']) for r in ok])
    out: Dict[str, Any] = {'samples': len(rows), 'samples_ok': n,
                           'samples_failed': len(rows) - n}
    for limit in SAFE_THRESHOLDS:
        out[f'p_ratio_le_{limit:g}'] = proportion(int(np.sum(ratios <= limit)), n, method)
    failures = sum(1 for r in ok if int(r.get('qp_failures') or 0) > 0)
    out['p_qp_failure'] = proportion(failures, n, method)
    if n:
        worst = ok[int(np.argmax(ratios))]
        out['worst'] = {'sample': worst['sample'], 'safety_ratio': worst['safety_ratio'],
                        'parameters': {p: worst.get(p) for p in params}}
        out['safety_ratio_quantiles'] = {f'q{int(q * 100):02d}': float(np.quantile(ratios, q))
                                         for q in (0.05, 0.5, 0.95)}
        out['safety_ratio_mean'] = float(np.mean(ratios))
    outcomes: Dict[str, int] = {}
    for r in ok:
        outcomes[str(r.get('outcome'))] = outcomes.get(str(r.get('outcome')), 0) + 1
    out['outcomes'] = outcomes
    # The task done as well: the tip struck first, no QP failure (summary 'outcome' ok).
    out['p_outcome_ok'] = proportion(outcomes.get('ok', 0), n, method)
    if scenario == 'stabilization':
        errors = [r.get('post_impact_force_error_ratio') for r in ok]
        held = sum(1 for e in errors if e is not None and e <= FORCE_TOLERANCE)
        out['p_force_within_5pct'] = proportion(held, n, method)
    # Parameters drawn from a few values (a delay of 0 or 1 period): the figures per value.
    by_value: Dict[str, Dict[str, Any]] = {}
    for p in params:
        values = sorted({r.get(p) for r in ok if r.get(p) is not None})
        if 1 < len(values) <= 5:
            by_value[p] = {}
            for v in values:
                sel = np.array([float(r['safety_ratio']) for r in ok if r.get(p) == v])
                by_value[p][str(v)] = {
                    'p_ratio_le_1.05': proportion(int(np.sum(sel <= 1.05)), sel.size, method),
                    'worst_safety_ratio': float(sel.max()),
                    'p_outcome_ok': proportion(sum(1 for r in ok if r.get(p) == v
                                                   and r.get('outcome') == 'ok'), sel.size,
                                               method)}
    out['by_value'] = by_value
    out['spearman_safety_ratio'] = {
        p: spearman([r[p] for r in ok if r.get(p) is not None],
                    [r['safety_ratio'] for r in ok if r.get(p) is not None]) for p in params}
    return out
