# SPDX-License-Identifier: BSD-3-Clause
"""The statistics of a study: proportions with their confidence intervals, the worst sample,
and which drawn parameter the safety figure depends on most."""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from impact_qp.summary import BOUND_TOLERANCE, FORCE_TOLERANCE

# The safety figure's thresholds of a study: the bound, the 0.3 % a run is judged by, 5 %.
SAFE_THRESHOLDS = (1.0, BOUND_TOLERANCE, 1.05)
CONFIDENCE = 0.95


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
    # Success: the task done, and done safely (summary.failures_of: the tip struck first,
    # every impact within 1.003 x the bound, no QP failure, for stabilization the force).
    out['p_success'] = out['p_outcome_ok'] = proportion(outcomes.get('ok', 0), n, method)
    reached = [r for r in ok if r.get('outcome') != 'no_impact']
    out[f'p_ratio_le_{BOUND_TOLERANCE:g}_reached'] = proportion(
        sum(1 for r in reached if float(r['safety_ratio']) <= BOUND_TOLERANCE), len(reached),
        method)
    failed = sorted((r for r in ok if r.get('outcome') != 'ok'),
                    key=lambda r: -float(r['safety_ratio']))
    out['failed_samples'] = [{'sample': r['sample'], 'outcome': r.get('outcome'),
                              'failures': r.get('failures'),
                              'safety_ratio': r['safety_ratio'],
                              'parameters': {p: r.get(p) for p in params}}
                             for r in failed[:10]]
    if scenario == 'stabilization':
        errors = [r.get('post_impact_force_error_ratio') for r in ok]
        held = sum(1 for e in errors if e is not None and e <= FORCE_TOLERANCE)
        out['p_force_within_5pct'] = proportion(held, n, method)
    if 'control_delay_steps' in params:
        # The robust form's delay identification against the drawn delay.
        named = [r for r in ok if r.get('delay_identified') is not None]
        out['delay_identification'] = {
            'identified': len(named), 'open': n - len(named),
            'wrong': sum(1 for r in named if r['delay_identified'] !=
                         r.get('control_delay_steps'))}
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


def samples_to_certify(target: float, confidence: float = CONFIDENCE) -> int:
    """Fewest samples, all successes, whose two-sided Clopper-Pearson interval at
    ``confidence`` has its lower end at ``target`` or above: (1 − c)/2 ^ (1/N) ≥ target."""
    if not 0.0 < target < 1.0:
        raise ValueError(f'a certificate target is a probability in (0, 1), got {target}')
    return int(math.ceil(math.log((1.0 - confidence) / 2.0) / math.log(target)))


def certificate(stats: Dict[str, Any], target: float) -> Dict[str, Any]:
    """Whether a mode's P(success) has its 95 % Clopper-Pearson lower end at ``target`` or
    above, with the samples it took and the worst failed samples."""
    p = stats['p_success']
    lower = clopper_pearson(p['successes'], p['n'], CONFIDENCE)[0] if p['n'] else 0.0
    return {'target': target, 'confidence': CONFIDENCE, 'certified': bool(lower >= target),
            'samples': p['n'], 'successes': p['successes'], 'lower_bound': lower,
            'samples_needed_without_failure': samples_to_certify(target),
            'failed_samples': stats.get('failed_samples', [])}
