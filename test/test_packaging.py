# SPDX-License-Identifier: BSD-3-Clause
"""The package installs the way ROS tools expect (colcon layout, ros2 run/launch lookups)."""

import ast
import importlib.util
import os
import re
import runpy
import shutil
import subprocess
import sys
import types
from pathlib import Path

import pytest

from ros_helpers import domain_env, isolate_domain, node_process, stop

ROOT = Path(__file__).resolve().parent.parent
EXECUTABLES = ('controller', 'sim_bridge', 'recorder', 'impact_qp')


@pytest.fixture(scope='module')
def colcon_install(tmp_path_factory):
    colcon = shutil.which('colcon') or str(Path(sys.executable).parent / 'colcon')
    if not Path(colcon).exists():
        pytest.skip('colcon is not installed (pip install colcon-common-extensions)')
    work = tmp_path_factory.mktemp('ws')
    src = work / 'src' / 'impact_qp'
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', 'out', '__pycache__', '*.egg-info'))
    env = dict(os.environ)
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    proc = subprocess.run([colcon, 'build', '--base-paths', str(work / 'src'),
                           '--build-base', str(work / 'build'),
                           '--install-base', str(work / 'install'), '--event-handlers',
                           'console_direct+'],
                          cwd=work, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return work / 'install' / 'impact_qp'


def test_colcon_test_runs_the_suite_in_a_workspace(colcon_install):
    """`colcon test` finds the package's pytest suite in test/ and runs it, as ROS users do
    (here one cheap file, `--pytest-args`, so the whole suite is not run twice)."""
    colcon = shutil.which('colcon') or str(Path(sys.executable).parent / 'colcon')
    work = colcon_install.parents[1]
    env = dict(os.environ)
    env['PATH'] = str(Path(sys.executable).parent) + os.pathsep + env.get('PATH', '')
    proc = subprocess.run([colcon, 'test', '--base-paths', str(work / 'src'),
                           '--build-base', str(work / 'build'),
                           '--install-base', str(work / 'install'),
                           '--event-handlers', 'console_direct+',
                           '--pytest-args', 'test/test_core_model.py', '-q'],
                          cwd=work, env=env, capture_output=True, text=True, timeout=900)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, out[-3000:]
    passed = re.search(r'(\d+) passed', out)
    assert passed and int(passed.group(1)) >= 5, out[-3000:]


def test_colcon_build_installs_the_ros_layout(colcon_install):
    prefix = colcon_install
    assert (prefix / 'share/ament_index/resource_index/packages/impact_qp').is_file()
    assert (prefix / 'share/impact_qp/package.xml').is_file()
    configs = sorted(p.name for p in (prefix / 'share/impact_qp/config').iterdir())
    assert configs == sorted(p.name for p in (ROOT / 'config').iterdir()) == [
        'feasibility.yaml', 'foxglove_layout.json', 'max_impulse.yaml', 'stabilization.yaml',
        'uncertainty.yaml']
    assert (prefix / 'share/impact_qp/launch/impact_qp.launch.py').is_file()
    for exe in EXECUTABLES:
        path = prefix / 'lib' / 'impact_qp' / exe
        assert path.is_file() and os.access(path, os.X_OK), f'lib/impact_qp/{exe} missing'


def test_setup_lists_every_python_package():
    """A subpackage missing from setup.py's ``packages`` would be missing from the install."""
    call = next(node for node in ast.walk(ast.parse((ROOT / 'setup.py').read_text()))
                if isinstance(node, ast.Call) and getattr(node.func, 'id', '') == 'setup')
    listed = next(ast.literal_eval(k.value) for k in call.keywords if k.arg == 'packages')
    on_disk = sorted('.'.join(init.parent.relative_to(ROOT).parts)
                     for top in ('impact_qp', 'sim_bridge')
                     for init in (ROOT / top).rglob('__init__.py'))
    assert sorted(listed) == on_disk


def test_installed_executable_starts_and_reports_bad_configuration(colcon_install):
    """lib/impact_qp/controller (what `ros2 run` execs) runs; a bad robot exits non-zero."""
    exe = colcon_install / 'lib' / 'impact_qp' / 'controller'
    env = domain_env()   # the run's leased domain (a fixed id could be another run's)
    site = next((colcon_install / 'lib').glob('python3*/site-packages'))
    env['PYTHONPATH'] = str(site) + os.pathsep + env.get('PYTHONPATH', '')
    proc = subprocess.run([sys.executable, str(exe), '--ros-args', '-p', 'robot:=kuka_kr5'],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "unknown robot 'kuka_kr5'" in proc.stderr
    assert 'Traceback' not in proc.stderr


def test_launch_file_parses_and_resolves_its_nodes():
    if importlib.util.find_spec('launch') is None or \
            importlib.util.find_spec('launch_ros') is None:
        pytest.skip('the ROS 2 launch and launch_ros packages are not installed here (they '
                    'are not on PyPI); a full Jazzy install runs this test')
    from launch.launch_description_sources import PythonLaunchDescriptionSource
    source = PythonLaunchDescriptionSource(str(ROOT / 'launch' / 'impact_qp.launch.py'))
    description = source.get_launch_description(None)
    names = [getattr(e, 'node_name', None) or getattr(e, '_Node__node_name', None)
             for e in description.entities]
    assert {'sim_bridge', 'impact_qp_controller', 'impact_qp_recorder'} <= set(names)


# ------------------------------------------------------------------ launch file without launch
class _Kept:
    """Stand-in for a launch action, condition or substitution: keeps its arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


class _LaunchDescription:
    def __init__(self, entities):
        self.entities = list(entities)


_STANDINS = {name: type(name, (_Kept,), {}) for name in (
    'DeclareLaunchArgument', 'IfCondition', 'UnlessCondition', 'PythonExpression', 'Node',
    'OpaqueFunction')}
# A launch configuration performs to its argument's text (the context here is the arguments).
_STANDINS['LaunchConfiguration'] = type('LaunchConfiguration', (_Kept,), {
    'perform': lambda self, context: context.get(self.args[0], '')})
# console_scripts of setup.py: what `ros2 run`/`ros2 launch` start for each executable
EXECUTABLE_MODULES = {'sim_bridge': 'sim_bridge.node', 'controller': 'impact_qp.nodes.controller',
                      'recorder': 'impact_qp.nodes.recorder'}


def _launch_description(monkeypatch):
    """The launch file's description, built with stand-ins for launch, launch_ros and ament."""
    def module(name, **attrs):
        mod = types.ModuleType(name)
        mod.__dict__.update(attrs)
        monkeypatch.setitem(sys.modules, name, mod)
    c = _STANDINS
    module('launch', LaunchDescription=_LaunchDescription)
    module('launch.actions', DeclareLaunchArgument=c['DeclareLaunchArgument'],
           OpaqueFunction=c['OpaqueFunction'])
    module('launch.conditions', IfCondition=c['IfCondition'],
           UnlessCondition=c['UnlessCondition'])
    module('launch.substitutions', LaunchConfiguration=c['LaunchConfiguration'],
           PythonExpression=c['PythonExpression'])
    module('launch_ros')
    module('launch_ros.actions', Node=c['Node'])
    module('ament_index_python')
    module('ament_index_python.packages', get_package_share_directory=lambda pkg: str(ROOT))
    namespace = runpy.run_path(str(ROOT / 'launch' / 'impact_qp.launch.py'))
    return namespace['generate_launch_description']()


def _resolve(value, args):
    if isinstance(value, _STANDINS['LaunchConfiguration']):
        return args[value.args[0]]
    if isinstance(value, dict):
        return {k: _resolve(v, args) for k, v in value.items()}
    if isinstance(value, list):
        return [_resolve(v, args) for v in value]
    return value


def _started_nodes(description, args):
    """{node name: (executable, parameters)} of the Node actions these arguments start."""
    out = {}
    entities = []
    for entity in description.entities:
        if isinstance(entity, _STANDINS['OpaqueFunction']):
            entities += entity.kwargs['function'](args)      # what launch does at run time
        else:
            entities.append(entity)
    for entity in entities:
        if not isinstance(entity, _STANDINS['Node']):
            continue
        condition = entity.kwargs.get('condition')
        if condition is not None:
            truth = str(_resolve(condition.args[0], args)).lower() == 'true'
            if isinstance(condition, _STANDINS['UnlessCondition']):
                truth = not truth
            if not truth:
                continue
        name = entity.kwargs['name']
        assert name not in out, f'{name} would start twice'
        out[name] = (entity.kwargs['executable'], _resolve(entity.kwargs['parameters'], args))
    return out


def _overrides(parameters):
    merged = {}
    for item in parameters:
        if isinstance(item, dict):
            merged.update(item)
    return merged


LAUNCH_ARGS = {'params_file': str(ROOT / 'config' / 'stabilization.yaml'),
               'formulation': 'impact-aware', 'bag': 'impact_qp_bag'}


def test_launch_with_a_recorder_makes_the_nodes_wait_for_it(monkeypatch):
    from impact_qp.core.config import CONTROLLER_PARAMS
    from sim_bridge.params import BRIDGE_PARAMS
    description = _launch_description(monkeypatch)
    with_bag = _started_nodes(description, dict(LAUNCH_ARGS, record='true'))
    without = _started_nodes(description, dict(LAUNCH_ARGS, record='false'))
    assert set(with_bag) == {'sim_bridge', 'impact_qp_controller', 'impact_qp_recorder'}
    assert set(without) == {'sim_bridge', 'impact_qp_controller'}
    declared = {'sim_bridge': {p.name for p in BRIDGE_PARAMS},
                'impact_qp_controller': {p.name for p in CONTROLLER_PARAMS}}
    for name in ('sim_bridge', 'impact_qp_controller'):
        waits = _overrides(with_bag[name][1])
        assert waits['wait_for_subscriber'] == 'impact_qp_recorder', name
        assert waits['min_subscribers'] == 1, name
        assert 'wait_for_subscriber' not in _overrides(without[name][1]), name
        unknown = set(waits) - declared[name] - {'use_sim_time'}
        assert not unknown, f'{name} has no parameter(s) {unknown}'
    assert _overrides(with_bag['impact_qp_controller'][1])['use_sim_time'] is True


def test_launch_gives_the_robot_description_once_for_both_nodes(monkeypatch):
    description = _launch_description(monkeypatch)
    declared = {e.args[0] for e in description.entities
                if isinstance(e, _STANDINS['DeclareLaunchArgument'])}
    given = {'robot': '/robots/lab_arm.urdf', 'contact_frame': 'tool0',
             'tool_axis': '[1, 0, 0]', 'gravity': '[0.0, -9.81, 0.0]',
             'torque_limit': '[150, 150, 150, 28, 28, 28]'}
    assert set(given) | {'contact_offset'} <= declared
    nodes = _started_nodes(description, dict(LAUNCH_ARGS, record='false', **given))
    bridge = _overrides(nodes['sim_bridge'][1])
    controller = _overrides(nodes['impact_qp_controller'][1])
    for name in given:
        assert bridge[name] == controller[name], name
    assert bridge['tool_axis'] == [1.0, 0.0, 0.0]           # doubles, as the parameter's type
    assert bridge['torque_limit'] == [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]
    assert 'contact_offset' not in bridge                  # not given: the params file's
    # Not given at all: nothing is added, the params file decides.
    plain = _overrides(_started_nodes(description, dict(LAUNCH_ARGS, record='false'))[
        'sim_bridge'][1])
    assert not set(given) & set(plain)


def _ros_args(name, parameters):
    from impact_qp.experiment import param_args
    args = ['--ros-args', '-r', f'__node:={name}']
    for item in parameters:
        args += param_args(item) if isinstance(item, dict) else ['--params-file', str(item)]
    return args


def test_launch_with_a_recorder_records_from_the_first_step(monkeypatch, tmp_path):
    """The node set of `ros2 launch ... record:=true`, started as launch would: a bag with
    every message from the first control step on (the recorder discovers the topics itself)."""
    from test_experiment import assert_nothing_lost
    isolate_domain()
    nodes = _started_nodes(_launch_description(monkeypatch),
                           dict(LAUNCH_ARGS, record='true', bag=str(tmp_path / 'bag')))
    extra = {'sim_bridge': {'duration_s': 1.0,
                            'report_path': str(tmp_path / 'bridge_report.json')},
             'impact_qp_controller': {'report_path': str(tmp_path / 'controller_report.json')},
             'impact_qp_recorder': {}}
    procs = {}
    with node_process(EXECUTABLE_MODULES[nodes['impact_qp_recorder'][0]],
                      _ros_args('impact_qp_recorder', nodes['impact_qp_recorder'][1]),
                      tmp_path / 'recorder.log') as procs['recorder'], \
            node_process(EXECUTABLE_MODULES[nodes['impact_qp_controller'][0]],
                         _ros_args('impact_qp_controller', nodes['impact_qp_controller'][1] +
                                   [extra['impact_qp_controller']]),
                         tmp_path / 'controller.log') as procs['controller'], \
            node_process(EXECUTABLE_MODULES[nodes['sim_bridge'][0]],
                         _ros_args('sim_bridge', nodes['sim_bridge'][1] + [extra['sim_bridge']]),
                         tmp_path / 'bridge.log') as procs['bridge']:
        assert procs['bridge'].wait(timeout=180) == 0, (tmp_path / 'bridge.log').read_text()
        assert stop(procs['controller']) in (0, -2), (tmp_path / 'controller.log').read_text()
        assert stop(procs['recorder']) in (0, -2), (tmp_path / 'recorder.log').read_text()
    data = assert_nothing_lost(tmp_path)
    assert len(data['/joint_states']) >= 200        # 1 s at 200 Hz
