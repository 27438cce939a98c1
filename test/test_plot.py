# SPDX-License-Identifier: BSD-3-Clause
"""Tests of impact_qp.plot on synthetic bags written with impact_qp.bag.BagWriter."""

import json
import math
import os
import pathlib
import shutil
import subprocess
import sys
from typing import Dict, List, Optional, Sequence

from builtin_interfaces.msg import Time
from geometry_msgs.msg import WrenchStamped
import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from impact_qp.bag import BagWriter, format_qos_profiles
from impact_qp.core.errors import ConfigurationError
from impact_qp.plot import FIGURES, main, plot_bag, read_bag, resolve_normal

REPO = pathlib.Path(__file__).resolve().parent.parent
PNG_MAGIC = b'\x89PNG\r\n\x1a\n'
QOS = format_qos_profiles([{
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile',
    'deadline': None, 'lifespan': None, 'liveliness': 'automatic',
    'liveliness_lease_duration': None, 'avoid_ros_namespace_conventions': False}])

DT = 0.005            # control period [s] (200 Hz)
STEPS = 300           # 1.5 s
T_IMPACT = 0.8        # [s]
F_DESIRED = 57.0      # [N]
JOINTS = ['j1', 'j2', 'j3', 'j4', 'j5', 'j6']      # controller (status) order
JS_ORDER = list(reversed(JOINTS))                  # /joint_states order
IMPACT_ORDER = JOINTS[2:] + JOINTS[:2]             # joint_names order of the impact record
FALLBACK_STEPS = (5, 6, 7)                         # steps whose status is the reduced form
NORMAL = np.array([-1.0, 0.0, 0.0])


def stamp(t: float) -> Time:
    """Return a builtin_interfaces Time of ``t`` seconds."""
    sec = int(math.floor(t))
    return Time(sec=sec, nanosec=int(round((t - sec) * 1e9)))


def effort_of(joint: str, t: float) -> float:
    """Return the synthetic applied torque of a joint [Nm]: joint k has offset 10 k."""
    return 10.0 * JOINTS.index(joint) + 5.0 * math.sin(2 * math.pi * t)


def normal_velocity(t: float) -> float:
    """Return the fake approach velocity [m/s]: ramp to 0.156, rebound, then rest."""
    if t < T_IMPACT:
        return 0.156 * t / T_IMPACT
    return -0.1 * math.exp(-(t - T_IMPACT) / 0.05)


def contact_force(t: float) -> float:
    """Return the normal contact force [N]: an impulsive peak, then settling to 57 N."""
    if t < T_IMPACT:
        return 0.0
    if t < T_IMPACT + DT:
        return 600.0
    return F_DESIRED * (1.0 - math.exp(-(t - T_IMPACT) / 0.1))


def status_record(t: float, wall_normal: Optional[Sequence[float]] = None) -> Dict:
    """Return a full controller status record at time ``t``."""
    contact = t >= T_IMPACT
    record = {
        't': t, 'status': 'ok', 'qp_status': 'solved',
        'phase': 'contact' if contact else 'approach', 'formulation': 'impact-aware',
        'task_set': 'stabilization', 'joints': JOINTS,
        'tau': [effort_of(j, t) for j in JOINTS], 'ddq': [0.0] * 6,
        'predicted_dq_jump': [0.0] * 6,
        'predicted_dtau': [-(k + 1) * 30.0 * normal_velocity(t) / 0.156 for k in range(6)],
        'dtau_bound': [200.0] * 6, 'tau_limit': [25.0] * 6,
        'f_qp': [-F_DESIRED if contact else 0.0, 0.0, 0.0], 'f_measured': [0.0, 0.0, 0.0],
        'f_desired': F_DESIRED, 'normal_velocity': normal_velocity(t),
        'impact_detected': abs(t - T_IMPACT) < DT / 2, 'impacts_detected': int(contact),
        'margins': {'tau': 1.0, 'dtau': None}, 'solve_time_ms': 0.3, 'step_time_ms': 0.5,
        'iterations': 4, 'tau_clipped': False, 'counters': {'states': 1},
    }
    if wall_normal is not None:
        record['wall_normal'] = list(wall_normal)
    return record


def impact_record(t: float) -> Dict:
    """Return a /sim_bridge/impacts record at time ``t``."""
    torque = {j: -40.0 * (k + 1) for k, j in enumerate(JOINTS)}
    return {
        't_s': t, 'normal_velocity_pre_mps': 0.156, 'normal_velocity_post_mps': -0.1,
        'tangential_velocity_pre_mps': 0.0, 'impulse_Ns': 3.0, 'impulse_vector_Ns': [-3, 0, 0],
        'average_force_N': 600.0, 'impact_duration_s': DT, 'window_steps': 1,
        'q': [0.0] * 6, 'dq_pre': [0.0] * 6, 'dq_post': [0.0] * 6,
        'measured_joint_velocity_jump': [0.0] * 6,
        'measured_impulsive_torque_Nm': [torque[j] for j in IMPACT_ORDER],
        'impulsive_torque_from_jump_Nm': [0.0] * 6, 'contact_point': [0.5, 0.0, 0.3],
        'other_links_in_contact': False, 'restitution_ratio': None, 'episode': 0,
        'index': 0, 'joint_names': IMPACT_ORDER,
    }


def write_bag(bag_dir: pathlib.Path, impacts: Sequence[float] = (T_IMPACT,), contact=True,
              wall_normal: Optional[Sequence[float]] = None,
              topics: Optional[Sequence[str]] = None) -> Dict[str, int]:
    """Write a synthetic run; return the number of messages written per topic."""
    types = {
        '/clock': 'rosgraph_msgs/msg/Clock',
        '/joint_states': 'sensor_msgs/msg/JointState',
        '/force_torque_sensor_broadcaster/wrench': 'geometry_msgs/msg/WrenchStamped',
        '/impact_qp_controller/status': 'std_msgs/msg/String',
        '/sim_bridge/impacts': 'std_msgs/msg/String',
        '/sim_bridge/status': 'std_msgs/msg/String',
    }
    wanted = list(types) if topics is None else list(topics)
    if not impacts and '/sim_bridge/impacts' in wanted:
        wanted.remove('/sim_bridge/impacts')
    writer = BagWriter(str(bag_dir))
    for name in wanted:
        writer.add_topic(name, types[name], QOS)
    counts = dict.fromkeys(wanted, 0)
    t0_ns = 1_700_000_000 * 10 ** 9  # log time: wall clock, deliberately not the sim time

    def put(topic: str, msg, step: int) -> None:
        if topic in counts:
            log_ns = t0_ns + step * 5_000_000 + counts[topic]
            writer.write(topic, serialize_message(msg), log_ns, log_ns)
            counts[topic] += 1

    pending = sorted(impacts)
    for step in range(STEPS):
        t = step * DT
        put('/clock', Clock(clock=stamp(t)), step)
        wrench = WrenchStamped()
        wrench.header.stamp = stamp(t)
        wrench.header.frame_id = 'world'
        wrench.wrench.force.x = float(NORMAL[0] * (contact_force(t) if contact else 0.0))
        wrench.wrench.force.z = 0.5  # a small tangential component, not in nᵀf
        put('/force_torque_sensor_broadcaster/wrench', wrench, step)
        js = JointState(name=JS_ORDER, position=[0.0] * 6, velocity=[0.0] * 6,
                        effort=[effort_of(j, t) for j in JS_ORDER])
        js.header.stamp = stamp(t)
        put('/joint_states', js, step)
        if step in FALLBACK_STEPS:
            record = {'status': 'fallback:stale_state', 'counters': {'stale_commands': 1}}
        else:
            record = status_record(t, wall_normal)
        put('/impact_qp_controller/status', String(data=json.dumps(record)), step)
        while pending and pending[0] <= t + 1e-9:
            put('/sim_bridge/impacts', String(data=json.dumps(impact_record(pending.pop(0)))),
                step)
        if step % 100 == 0:
            put('/sim_bridge/status', String(data=json.dumps({'time_s': t})), step)
    writer.close()
    return counts


def assert_png(path: pathlib.Path) -> None:
    """Assert that ``path`` is a non-trivial PNG file."""
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, path
    assert len(data) > 10_000, (path, len(data))


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    """Give (bag_dir, counts, paths, series) of the standard synthetic run."""
    root = tmp_path_factory.mktemp('plot')
    bag_dir = root / 'bag'
    counts = write_bag(bag_dir)
    paths, series = plot_bag(bag_dir, root / 'plots', return_series=True)
    return bag_dir, counts, paths, series


def test_all_figures_written(run):
    """Every figure is written as a PNG, in FIGURES order, into out_dir."""
    bag_dir, _, paths, series = run
    assert [p.name for p in paths] == [f'{name}.png' for name in FIGURES]
    assert list(series) == list(FIGURES)
    for path in paths:
        assert path.parent == bag_dir.parent / 'plots'
        assert_png(path)


def test_series_lengths_match_the_bag(run):
    """Each plotted series has one point per message of its topic in the bag."""
    _, counts, _, series = run
    full_status = counts['/impact_qp_controller/status'] - len(FALLBACK_STEPS)
    n_js = counts['/joint_states']
    n_wrench = counts['/force_torque_sensor_broadcaster/wrench']
    n_impacts = counts['/sim_bridge/impacts']
    assert (full_status, n_js, n_wrench, n_impacts) == (STEPS - 3, STEPS, STEPS, 1)
    assert series['contact_velocity'] == {
        'normal_velocity': full_status, 'impact_velocity_pre': n_impacts,
        'impact_velocity_post': n_impacts, 'impacts': n_impacts}
    assert series['joint_torques'] == {
        'effort': n_js, 'predicted_dtau': full_status, 'dtau_bound': full_status,
        'measured_impulsive_torque': n_impacts, 'impacts': n_impacts}
    assert series['contact_force'] == {
        'force_normal': n_wrench, 'f_desired': full_status, 'f_qp_normal': full_status,
        'impacts': n_impacts}
    assert series['impulsive_force'] == {
        'force_normal': n_wrench, 'average_force': n_impacts, 'impacts': n_impacts}


def test_values_mapped_by_joint_name_on_sim_time(run):
    """Values are mapped to the status joint order by name, on the sim-time axis."""
    bag_dir, counts, _, _ = run
    data = read_bag(bag_dir)
    assert data.joints == JOINTS
    assert data.status_reduced == len(FALLBACK_STEPS)
    assert data.counts['/impact_qp_controller/status'] == counts['/impact_qp_controller/status']
    t = np.arange(STEPS) * DT
    np.testing.assert_allclose(data.js_t, t, atol=1e-9)  # sim time, not the log time
    expected = [[effort_of(j, ti) for j in JOINTS] for ti in t]
    np.testing.assert_allclose(data.js_effort, expected, atol=1e-12)
    np.testing.assert_allclose(data.wrench_force @ NORMAL, [contact_force(ti) for ti in t])
    impact = data.impacts[0]
    assert impact['t_s'] == pytest.approx(T_IMPACT)
    from impact_qp.plot import _reorder
    torque = _reorder(impact['measured_impulsive_torque_Nm'], impact['joint_names'], JOINTS)
    np.testing.assert_allclose(torque, [-40.0 * (k + 1) for k in range(6)])
    assert data.wall_normal is None


def test_no_impacts_no_contact_still_all_figures(tmp_path):
    """A run without impact and without contact still gives every figure."""
    counts = write_bag(tmp_path / 'bag', impacts=(), contact=False)
    assert '/sim_bridge/impacts' not in counts
    paths, series = plot_bag(tmp_path / 'bag', tmp_path / 'out', return_series=True)
    assert [p.name for p in paths] == [f'{name}.png' for name in FIGURES]
    for path in paths:
        assert_png(path)
    for name in FIGURES:
        assert series[name]['impacts'] == 0
    assert series['impulsive_force']['average_force'] == 0
    assert series['joint_torques']['measured_impulsive_torque'] == 0
    assert series['contact_force']['force_normal'] == STEPS


def test_wall_normal_from_status_or_argument(tmp_path):
    """The status wall_normal is used unless a normal is given; (-1, 0, 0) is the default."""
    write_bag(tmp_path / 'bag', wall_normal=(-2.0, 0.0, 0.0),
              topics=['/impact_qp_controller/status'])
    data = read_bag(tmp_path / 'bag')
    np.testing.assert_allclose(data.wall_normal, NORMAL)
    np.testing.assert_allclose(resolve_normal(data), NORMAL)
    np.testing.assert_allclose(resolve_normal(data, (0.0, 0.0, 2.0)), [0.0, 0.0, 1.0])
    data.wall_normal = None
    np.testing.assert_allclose(resolve_normal(data), NORMAL)
    with pytest.raises(ConfigurationError, match='normal'):
        plot_bag(tmp_path / 'bag', tmp_path / 'out', normal=(0.0, 0.0, 0.0))
    assert not (tmp_path / 'out').exists()


def test_malformed_messages_are_skipped_and_counted(tmp_path):
    """Unreadable status or impact messages and odd joint states never raise."""
    bag_dir = tmp_path / 'bag'
    writer = BagWriter(str(bag_dir))
    for name, type_name in (('/impact_qp_controller/status', 'std_msgs/msg/String'),
                            ('/sim_bridge/impacts', 'std_msgs/msg/String'),
                            ('/joint_states', 'sensor_msgs/msg/JointState')):
        writer.add_topic(name, type_name, QOS)
    texts = ['not json', '[1, 2]', json.dumps({'status': 'fallback:x', 'counters': {}}),
             json.dumps(status_record(0.1)), json.dumps({'t': 0.2, 'status': 'ok'})]
    for i, text in enumerate(texts):
        writer.write('/impact_qp_controller/status', serialize_message(String(data=text)),
                     i + 1, i + 1)
    broken = impact_record(0.15)
    broken['average_force_N'] = None
    broken['measured_impulsive_torque_Nm'] = [1.0, 2.0]  # wrong length: NaN, not an error
    for i, record in enumerate([broken, {'impulse_Ns': 1.0}]):
        writer.write('/sim_bridge/impacts', serialize_message(String(data=json.dumps(record))),
                     10 + i, 10 + i)
    js = JointState(name=JOINTS, position=[0.0] * 6)  # no effort at all
    js.header.stamp = stamp(0.1)
    writer.write('/joint_states', serialize_message(js), 20, 20)
    writer.close()
    paths, series = plot_bag(bag_dir, tmp_path / 'out', return_series=True)
    for path in paths:
        assert_png(path)
    data = read_bag(bag_dir)
    assert data.status_reduced == 3
    assert data.skipped['/sim_bridge/impacts'] == 1
    assert series['contact_velocity']['normal_velocity'] == 1  # only one carries v_n
    assert series['joint_torques']['effort'] == 1
    assert np.all(np.isnan(data.js_effort))
    assert series['impulsive_force']['average_force'] == 1
    assert series['joint_torques']['measured_impulsive_torque'] == 1


def test_missing_bag_or_mcap_is_a_configuration_error(tmp_path):
    """A missing bag directory or MCAP file raises ConfigurationError."""
    with pytest.raises(ConfigurationError, match='does not exist'):
        plot_bag(tmp_path / 'nope', tmp_path / 'out')
    (tmp_path / 'empty').mkdir()
    with pytest.raises(ConfigurationError, match='no .mcap'):
        plot_bag(tmp_path / 'empty', tmp_path / 'out')
    assert not (tmp_path / 'out').exists()
    assert main([str(tmp_path / 'nope'), '--out', str(tmp_path / 'out')]) == 1


def test_truncated_mcap_is_a_configuration_error(run, tmp_path):
    """A truncated MCAP file raises ConfigurationError naming bag-recover."""
    bag_dir = tmp_path / 'bag'
    shutil.copytree(run[0], bag_dir)
    mcap_file = next(bag_dir.glob('*.mcap'))
    data = mcap_file.read_bytes()
    mcap_file.write_bytes(data[:len(data) // 2])
    with pytest.raises(ConfigurationError, match='bag-recover'):
        plot_bag(bag_dir, tmp_path / 'out')


def test_main_on_a_bag_without_plotted_topics(tmp_path, capsys):
    """The command line prints the paths; a bag with only /clock still gives every figure."""
    write_bag(tmp_path / 'bag', topics=['/clock'])
    assert main([str(tmp_path / 'bag'), '--out', str(tmp_path / 'cli')]) == 0
    printed: List[str] = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / 'cli' / f'{name}.png') for name in FIGURES]
    for path in printed:
        assert_png(pathlib.Path(path))
    data = read_bag(tmp_path / 'bag')
    assert not data.status and not data.impacts and not data.js_t.size
    assert not data.wrench_t.size and data.joints == []


def test_several_impacts_in_a_process_without_rclpy(tmp_path):
    """Three impacts give three markers; reading and plotting import neither rclpy nor pyplot."""
    write_bag(tmp_path / 'bag', impacts=(0.3, 0.8, 1.2))
    code = (
        'import json, sys\n'
        'from impact_qp.plot import plot_bag\n'
        f'_, series = plot_bag({str(tmp_path / "bag")!r}, {str(tmp_path / "out")!r}, '
        'return_series=True)\n'
        'bad = sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "rosidl_parser"))\n'
        'assert not bad, bad\n'
        'assert "matplotlib.pyplot" not in sys.modules  # no global figure state\n'
        'print(json.dumps(series))\n'
    )
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join(filter(None, [str(REPO), env.get('PYTHONPATH')]))
    proc = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    series = json.loads(proc.stdout.strip().splitlines()[-1])
    for name in FIGURES:
        assert series[name]['impacts'] == 3
    assert series['joint_torques']['measured_impulsive_torque'] == 3
    assert series['impulsive_force']['average_force'] == 3
    assert series['contact_velocity']['impact_velocity_pre'] == 3
    for name in FIGURES:
        assert_png(tmp_path / 'out' / f'{name}.png')
