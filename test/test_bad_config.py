# SPDX-License-Identifier: BSD-3-Clause
"""Bad configuration at start-up: a clear one-line error naming the problem, exit code != 0."""

import subprocess
import sys

import pytest

NODES = ['impact_qp.nodes.controller', 'sim_bridge.node']


def run(module, *args, timeout=120):
    return subprocess.run([sys.executable, '-m', module, *args], capture_output=True, text=True,
                          timeout=timeout, env=_env())


def _env():
    from ros_helpers import domain_env
    return domain_env()   # the run's leased domain (a fixed id could be another run's)


@pytest.mark.parametrize('module', NODES)
@pytest.mark.parametrize('args,expected', [
    (['-p', 'robot:=/nowhere/arm.urdf'], 'URDF file not found: /nowhere/arm.urdf'),
    (['-p', 'robot:=kuka_kr5'], "unknown robot 'kuka_kr5'"),
    (['-p', 'contact_frame:=palm'], "'palm'"),
    (['-p', 'restitution:=abc'], 'restitution'),
])
def test_bad_start_up_parameters(module, args, expected):
    if module == 'impact_qp.nodes.controller' and args[1].startswith('restitution'):
        args = ['-p', 'restitution_max:=abc']
    proc = run(module, '--ros-args', *args)
    assert proc.returncode not in (0, None)
    assert expected.split(':=')[0] in proc.stderr + proc.stdout
    assert 'Traceback' not in proc.stderr


@pytest.mark.parametrize('module', NODES + ['impact_qp.nodes.recorder'])
def test_malformed_yaml_params_file(module, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('impact_qp_controller:\n  ros__parameters:\n    desired_force: [1, 2\n')
    proc = run(module, '--ros-args', '--params-file', str(bad))
    assert proc.returncode == 2
    assert "Couldn't parse params file" in proc.stderr
    assert 'Traceback' not in proc.stderr


def test_controller_rejects_out_of_range_and_wrong_type_at_start():
    proc = run('impact_qp.nodes.controller', '--ros-args', '-p', 'restitution_max:=1.5')
    assert proc.returncode == 2 and 'out of range' in proc.stderr
    proc = run('impact_qp.nodes.controller', '--ros-args', '-p', 'desired_force:=abc')
    assert proc.returncode == 2 and 'must be of type double' in proc.stderr


def test_experiment_command_reports_bad_files(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('sim_bridge: [unclosed\n')
    proc = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                           'feasibility', '--out', str(tmp_path / 'o'), '--params-file',
                           str(bad)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and 'not valid YAML' in proc.stderr
    assert 'Traceback' not in proc.stderr
    proc = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                           'feasibility', '--out', str(tmp_path / 'o'), '--params-file',
                           str(tmp_path / 'missing.yaml')], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 1 and 'parameter file not found' in proc.stderr
