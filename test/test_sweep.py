# SPDX-License-Identifier: BSD-3-Clause
"""`impact_qp sweep` counts outcomes: a run with no result is a counted outcome, not a crash."""

import csv
import json

from impact_qp.sweep import outcome_counts, run_sweep


def test_outcomes_are_counted_in_a_fixed_order():
    rows = [{'status': 'ok', 'outcome': 'no_impact'}, {'status': 'ok', 'outcome': 'ok'},
            {'status': 'failed (exit 1)'}, {'status': 'ok', 'outcome': 'ok'},
            {'status': 'ok', 'outcome': 'qp_failure'}]
    assert list(outcome_counts(rows).items()) == [('ok', 2), ('qp_failure', 1),
                                                  ('no_impact', 1), ('failed', 1)]


def _sweep(tmp_path, name, duration, capsys):
    out = tmp_path / name
    run_sweep('feasibility', ['impact-aware'], 1, str(out), jobs=1, duration=duration)
    printed = capsys.readouterr().out
    rows = list(csv.DictReader(open(out / 'sweep.csv')))
    log = out / 'impact-aware_seed0' / 'experiment.log'
    # A run that did not end with an outcome shows why (its status and its log's end).
    assert rows[0]['status'] == 'ok', (rows[0]['status'],
                                       log.read_text()[-3000:] if log.is_file() else '')
    aggregate = json.loads((out / 'sweep.json').read_text())['aggregate']['impact-aware']
    return rows, aggregate, printed


def test_a_sweep_counts_a_run_without_impact_and_a_good_one(tmp_path, capsys):
    # 0.3 s is too short to reach a wall 0.188 m away: exit 3, outcome no_impact.
    rows, agg, printed = _sweep(tmp_path, 'short', 0.3, capsys)
    assert rows[0]['status'] == 'ok' and rows[0]['outcome'] == 'no_impact'
    assert agg['outcomes'] == {'no_impact': 1}
    assert 'outcomes no_impact 1' in printed
    rows, agg, printed = _sweep(tmp_path, 'full', 1.6, capsys)
    assert rows[0]['outcome'] == 'ok' and agg['outcomes'] == {'ok': 1}
    assert float(rows[0]['max_impulsive_torque_ratio']) <= 1.02
    assert int(rows[0]['qp_failures']) == 0
