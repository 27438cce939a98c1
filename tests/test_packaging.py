"""The package installs the way ROS tools expect (colcon layout, ros2 run/launch lookups)."""

import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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


def test_colcon_build_installs_the_ros_layout(colcon_install):
    prefix = colcon_install
    assert (prefix / 'share/ament_index/resource_index/packages/impact_qp').is_file()
    assert (prefix / 'share/impact_qp/package.xml').is_file()
    configs = sorted(p.name for p in (prefix / 'share/impact_qp/config').glob('*.yaml'))
    assert configs == ['feasibility.yaml', 'max_impulse.yaml', 'stabilization.yaml']
    assert (prefix / 'share/impact_qp/launch/impact_qp.launch.py').is_file()
    for exe in EXECUTABLES:
        path = prefix / 'lib' / 'impact_qp' / exe
        assert path.is_file() and os.access(path, os.X_OK), f'lib/impact_qp/{exe} missing'


def test_installed_executable_starts_and_reports_bad_configuration(colcon_install):
    """lib/impact_qp/controller (what `ros2 run` execs) runs; a bad robot exits non-zero."""
    exe = colcon_install / 'lib' / 'impact_qp' / 'controller'
    env = dict(os.environ, ROS_DOMAIN_ID='97', ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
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
