# SPDX-License-Identifier: BSD-3-Clause
"""The status in two parts (step_status every step, the full JSON when due) reads back as one
record per step, and the figures and the summary of a run do not change with it."""

import json
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest

from impact_qp.plot import read_bag
from impact_qp.plot.series import _status_scalar, _status_vector
from impact_qp.status import StatusRecords, step_label


def _step(t, v, n=2):
    data = [t, v, 0.0, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0] + [0.1] * n + [t * 10] * n
    return SimpleNamespace(layout=SimpleNamespace(dim=[SimpleNamespace(label=step_label(n))]),
                           data=data)


def test_records_hold_the_last_full_status_fields_and_take_the_step_fields():
    acc = StatusRecords()
    full = {'formulation': 'impact-aware', 'phase': 'approach', 'status': 'ok',
            'dtau_bound': [200.0, 200.0], 'margins': {'eq7': 1.0}, 'tau': [1.0, 2.0]}
    # arrival order does not matter
    for k in (3, 0, 1, 4, 2):
        acc.add_step(_step(0.005 * k, -0.1 * k))
    acc.add_full(json.dumps({**full, 't': 0.015, 'phase': 'contact', 'normal_velocity': -0.3}))
    acc.add_full(json.dumps({**full, 't': 0.0, 'normal_velocity': 0.0}))
    acc.add_full(json.dumps({'status': 'fallback:stale_state', 'counters': {}}))
    acc.add_step(SimpleNamespace(layout=SimpleNamespace(dim=[]), data=[1.0]))
    records = acc.records()
    assert [r['t'] for r in records] == [0.005 * k for k in range(5)]
    assert acc.reduced == 1 and acc.malformed_steps == 1
    assert [r['phase'] for r in records] == ['approach'] * 3 + ['contact'] * 2
    assert records[1]['dtau_bound'] == [200.0, 200.0] and 'margins' not in records[1]
    assert records[3]['margins'] == {'eq7': 1.0}          # the full message of that step
    assert records[4]['normal_velocity'] == pytest.approx(-0.4)
    assert records[4]['predicted_dtau'] == [0.2, 0.2] and records[4]['f_qp'] == [1.0, 2.0, 3.0]


def _run(tmp_path, name, *extra):
    out = tmp_path / name
    proc = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                           'stabilization', '--out', str(out), '--duration', '3.0', '--seed',
                           '4', '--quiet', '--no-plots', *extra],   # the robust approach: 1.6 s
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, json.loads((out / 'summary.json').read_text())


# What one run may differ from another in: the host's timing, and the /joint_states copies the
# bridge republishes while it waits (every 50 ms of wall time) that the bag holds too.
_TIMING = ('wall_time_s', 'real_time_factor', 'controller_step_ms', 'joint_state_samples')


def _same(a, b):
    """Equal, numbers to 1e-9 relative: two runs of one seed differ in the last bits."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        try:
            return a == pytest.approx(b, rel=1e-9, abs=1e-12, nan_ok=True)
        except TypeError:
            return False
    return a == b


def test_figures_and_summary_are_those_of_the_full_status_at_every_step(tmp_path):
    every, summary_every = _run(tmp_path, 'every_step', '-p', 'status_period_s:=0')
    compact, summary_compact = _run(tmp_path, 'compact')
    diff = {key: (summary_every.get(key), summary_compact.get(key))
            for key in set(summary_every) | set(summary_compact)
            if key not in _TIMING and not _same(summary_every.get(key), summary_compact.get(key))}
    print(diff)
    assert not diff
    a, b = read_bag(every / 'bag'), read_bag(compact / 'bag')
    assert len(a.status) == len(b.status) > 250
    full_a = a.counts['/impact_qp_controller/status']
    full_b = b.counts['/impact_qp_controller/status']
    print(f'full status messages: {full_a} every step, {full_b} compact')
    assert full_b < full_a / 5
    assert a.joints == b.joints and np.array_equal(a.wall_normal, b.wall_normal)
    # Two runs of one seed differ in the solver's last bits: measured 8.6e-12 m/s at a step
    # where v_n was 9.2e-5 m/s (9.4e-8 relative), so near zero the bound is absolute, 1e-9.
    for key in ('normal_velocity', 'f_desired'):
        (ta, va), (tb, vb) = _status_scalar(a, key), _status_scalar(b, key)
        assert np.array_equal(ta, tb), key
        np.testing.assert_allclose(vb, va, rtol=1e-8, atol=1e-9, err_msg=key)
    # The same for the vectors: at the impact step the two runs' predicted δτ differed by up to
    # 9.9e-9 Nm (4.8e-7 relative, within the QP's tolerance): 1e-6 Nm, and as much for f_QP.
    for key in ('predicted_dtau', 'dtau_bound'):
        (ta, va), (tb, vb) = _status_vector(a, key), _status_vector(b, key)
        assert np.array_equal(ta, tb), key
        np.testing.assert_allclose(vb, va, rtol=1e-8, atol=1e-6, err_msg=key)
    qa = np.array([r['f_qp'] for r in a.status])
    qb = np.array([r['f_qp'] for r in b.status])
    np.testing.assert_allclose(qb, qa, rtol=1e-8, atol=1e-6)
    assert [r.get('phase') for r in a.status] == [r.get('phase') for r in b.status]
    assert [r.get('formulation') for r in a.status] == [r.get('formulation') for r in b.status]
