# SPDX-License-Identifier: BSD-3-Clause
"""impact_qp study without a cluster: the confidence intervals against known values, the
distributions file (its draws and its one-line errors), the statistics of a set of rows."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from impact_qp.core.errors import ConfigurationError
from impact_qp.study import distributions as dists
from impact_qp.study.stats import clopper_pearson, mode_statistics, proportion, wilson

ROOT = Path(__file__).resolve().parents[1]


def test_clopper_pearson_matches_its_closed_forms():
    # x = 0 and x = n have closed forms: (0, 1 - (α/2)^(1/n)) and ((α/2)^(1/n), 1).
    assert clopper_pearson(0, 10) == (0.0, pytest.approx(1 - 0.025 ** 0.1, abs=1e-12))
    assert clopper_pearson(10, 10) == (pytest.approx(0.025 ** 0.1, abs=1e-12), 1.0)
    assert clopper_pearson(0, 200)[1] == pytest.approx(0.0182753, abs=1e-7)   # "rule of 3.7"
    # the textbook value for 5 of 10
    lo, hi = clopper_pearson(5, 10)
    assert lo == pytest.approx(0.187086, abs=1e-6) and hi == pytest.approx(0.812914, abs=1e-6)


def test_wilson_matches_its_formula_and_the_textbook():
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.236593, abs=1e-6) and hi == pytest.approx(0.763407, abs=1e-6)
    lo, hi = wilson(81, 263)        # Wilson (1927) as in Newcombe (1998), example (b)
    assert lo == pytest.approx(0.2553, abs=1e-4) and hi == pytest.approx(0.3662, abs=1e-4)
    assert wilson(0, 20)[0] == 0.0 and proportion(3, 4)['p'] == 0.75


def test_the_intervals_cover_at_their_level():
    # The exact interval is conservative: at least 95 % coverage for every p.
    rng = np.random.default_rng(1)
    n, p = 30, 0.9
    hits = [clopper_pearson(int(k), n) for k in rng.binomial(n, p, 4000)]
    coverage = np.mean([lo <= p <= hi for lo, hi in hits])
    assert coverage >= 0.95


def _write(tmp_path, text):
    path = tmp_path / 'u.yaml'
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize('text, message', [
    ('parameters: [a, b', 'not valid YAML at line'),
    ('link_mass_error: 1', 'expected a mapping with a "parameters" key'),
    ('parameters: {link_mas_error: {dist: fixed, value: 0.1}}', "did you mean 'link_mass_error'"),
    ('parameters: {robot: {dist: fixed, value: 1}}', 'a study does not draw'),
    ('parameters: {restitution: {dist: beta, a: 1}}', 'dist must be one of'),
    ('parameters: {restitution: {dist: uniform, low: 0.5}}', "missing ['high']"),
    ('parameters: {restitution: {dist: uniform, low: 0.5, high: 1.5}}',
     "high 1.5 is outside the parameter's range [0, 1]"),
    ('parameters: {restitution: {dist: uniform, low: 0.9, high: 0.5}}', 'low 0.9 > high 0.5'),
    ('parameters: {restitution: {dist: normal, mean: 0.8, std: -1}}', 'std must be >= 0'),
    ('parameters: {control_delay_steps: {dist: fixed, value: 0.5}}', 'must be an integer'),
    ('parameters: {friction: {dist: fixed, value: abc}}', 'must be a finite number'),
    ('parameters: {friction: {dist: fixed, value: 1}}\nextra: 1', 'unknown top-level key'),
])
def test_a_bad_distributions_file_is_one_clear_line(tmp_path, text, message):
    with pytest.raises(ConfigurationError, match=None) as err:
        dists.load(_write(tmp_path, text))
    assert message in str(err.value) and '\n' not in str(err.value)


def test_the_cli_reports_a_bad_file_in_one_line_and_exits_1(tmp_path):
    out = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'study', '--scenario',
                          'feasibility', '--samples', '2', '--uncertainty',
                          _write(tmp_path, 'parameters: {masss: {dist: fixed, value: 1}}'),
                          '--out', str(tmp_path / 'o')], capture_output=True, text=True,
                         timeout=120, cwd=str(ROOT))
    assert out.returncode == 1
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and 'no such bridge parameter' in lines[0], out.stderr


def test_draws_are_reproducible_per_sample_and_parameter(tmp_path):
    a = dists.load(_write(tmp_path, (
        'parameters:\n'
        '  link_mass_error: {dist: uniform, low: -0.1, high: 0.1}\n'
        '  control_delay_steps: {dist: uniform, low: 0, high: 2}\n'
        '  restitution: {dist: normal, mean: 0.9, std: 0.5}\n'
        '  friction: {dist: fixed, value: 0.5}\n')))
    b = dists.parse({'parameters': {'link_mass_error': {'dist': 'uniform', 'low': -0.1,
                                                        'high': 0.1}}})
    draws = [dists.draw(a, 3, i) for i in range(300)]
    assert draws[7] == dists.draw(a, 3, 7)
    # a parameter's draws do not depend on the other entries of the file
    assert draws[7]['link_mass_error'] == dists.draw(b, 3, 7)['link_mass_error']
    assert draws[7] != dists.draw(a, 4, 7)
    mass = np.array([d['link_mass_error'] for d in draws])
    assert mass.min() >= -0.1 and mass.max() <= 0.1 and abs(mass.mean()) < 0.02
    assert {d['control_delay_steps'] for d in draws} == {0, 1, 2}
    restitution = np.array([d['restitution'] for d in draws])
    assert restitution.max() == 1.0 and restitution.min() >= 0.0    # clipped to the range
    assert all(d['friction'] == 0.5 for d in draws)
    assert len({d['noise_seed'] for d in draws}) == 300


def test_statistics_of_rows():
    rows = [{'mode': 'impact-aware', 'sample': i, 'status': 'ok', 'safety_ratio': r,
             'qp_failures': f, 'outcome': 'ok', 'x': x}
            for i, (r, f, x) in enumerate([(0.9, 0, 1.0), (1.0, 0, 2.0), (1.04, 0, 3.0),
                                           (1.2, 2, 4.0)])]
    rows.append({'mode': 'impact-aware', 'sample': 4, 'status': 'error: boom'})
    s = mode_statistics(rows, ['x'], 'feasibility')
    assert s['samples'] == 5 and s['samples_ok'] == 4 and s['samples_failed'] == 1
    assert s['p_ratio_le_1']['successes'] == 2 and s['p_ratio_le_1.05']['successes'] == 3
    assert s['p_ratio_le_1.003']['successes'] == 2     # docs/study.md: 1.0, 1.003 and 1.05
    assert s['p_ratio_le_1']['ci95'] == list(clopper_pearson(2, 4))
    assert s['p_qp_failure']['p'] == 0.25
    assert s['worst'] == {'sample': 3, 'safety_ratio': 1.2, 'parameters': {'x': 4.0}}
    assert s['spearman_safety_ratio']['x'] == pytest.approx(1.0)
