# SPDX-License-Identifier: BSD-3-Clause
"""SIGINT and SIGTERM end every node with exit 0 and no traceback, while messages flow.

Each node is started (forked from a process that imported it once, to keep 100 starts within
a few minutes) and stopped 100 times, alternately with SIGINT and SIGTERM, at a random moment
0.05-0.6 s after its main started (the child says so on a pipe): during construction,
discovery or the running loop.
"""

import collections
import json
import subprocess
import sys
from pathlib import Path

import pytest
from ros_helpers import isolate_domain, stop

isolate_domain()

HERE = Path(__file__).resolve().parent
STOPS = 100


@pytest.mark.parametrize('module,args', [
    ('impact_qp.nodes.controller', []),
    ('sim_bridge.node', ['--ros-args', '-p', 'command_timeout_s:=0.05']),
    ('impact_qp.nodes.recorder', None),
])
def test_hundred_stops_exit_zero_without_traceback(tmp_path, module, args):
    if args is None:   # the recorder: a fresh bag directory per start
        args = ['--ros-args', '-p', f'output:={tmp_path / "bag"}{{i}}', '-p',
                'topics:=[/joint_states]']
    report = tmp_path / 'stops.json'
    feeder = subprocess.Popen([sys.executable, str(HERE / 'fault_tools.py'), 'feed'],
                              start_new_session=True)
    try:
        subprocess.run([sys.executable, str(HERE / 'fault_tools.py'), 'stops', module,
                        str(STOPS), str(report)] + args, check=True, timeout=900,
                       cwd=str(tmp_path))
    finally:
        stop(feeder)
    results = json.loads(report.read_text())
    bad = [r for r in results if r['exit'] != 0 or r['traceback']]
    summary = collections.Counter((r['signal'], r['exit'], r['traceback']) for r in results)
    assert len(results) == STOPS
    assert not bad, (f'{len(bad)} of {STOPS} stops of {module} not clean: {dict(summary)}; '
                     f'first: {bad[0]}')
