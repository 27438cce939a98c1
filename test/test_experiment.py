# SPDX-License-Identifier: BSD-3-Clause
"""End to end: `impact_qp experiment` through real processes and DDS, summary numbers asserted.

Each run starts the recorder, the simulation bridge and the controller as separate processes in
their own ROS domain, records a bag and writes summary.json.
"""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from independent_impulse import impulsive_torques
import numpy as np
import pytest

from impact_qp.plot import plot_bag
from impact_qp.report import format_summary
from impact_qp.summary import BOUND_TOLERANCE, OUTCOME_EXIT_CODES, read_bag_topics

TOPIC_OF_BRIDGE_COUNT = {'/clock': '/clock', '/joint_states': '/joint_states',
                         '/force_torque_sensor_broadcaster/wrench': 'wrench',
                         '/sim_bridge/impacts': '/sim_bridge/impacts',
                         '/sim_bridge/status': '/sim_bridge/status'}


def test_the_results_table_does_not_round_a_ratio_to_its_threshold():
    # %g-style rounding printed 1.0004 (a broken bound) and 0.9996 alike as "1".
    rows = dict(line.strip().split('  ', 1) for line in format_summary({
        'scenario': 'stabilization', 'mode': 'impact-aware', 'robot': 'ur5', 'impact_count': 2,
        'max_impulsive_torque_ratio': 1.0004, 'max_impulsive_torque_ratio_tip': 0.99996,
        'max_torque_ratio': 0.9996,
        'post_impact_force_mean_N': 56.99951, 'post_impact_force_std_N': 0.000167,
        'real_time_factor': 1.996, 'controller_step_ms': {}}).splitlines())
    rows = {k.strip(): v.strip() for k, v in rows.items()}
    assert rows['max |impulsive torque| / bound'] == '1.0004 whole arm, 1.0000 tip'
    assert rows['max |torque| / limit'] == '0.9996'
    assert rows['force mean / std (last 0.5 s)'] == '57.000 N / 0.000167 N'
    assert rows['real-time factor'] == '2.00'
    assert rows['first contact velocity'] == '-'


def experiment(tmp_path_factory, scenario, mode, duration, seed, *extra, video=False,
               outcome='ok'):
    """One `impact_qp experiment` run; it must exit with the code of ``outcome``."""
    out = tmp_path_factory.mktemp(f'{scenario}_{mode}')
    extra = extra if video else extra + ('--no-video',)
    proc = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                           scenario, '--mode', mode, '--out', str(out), '--duration',
                           str(duration), '--seed', str(seed), '--quiet', *extra],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == OUTCOME_EXIT_CODES[outcome], \
        proc.stdout[-3000:] + proc.stderr[-3000:]
    assert 'first contact velocity' in proc.stdout       # the human-readable table
    if outcome != 'ok':
        assert 'task not done safely' in proc.stderr and f'outcome {outcome}' in proc.stderr
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['outcome'] == outcome
    return out, summary


STAMPED = ('/clock', '/joint_states', '/force_torque_sensor_broadcaster/wrench')


def _stamp_ns(msg):
    stamp = msg.clock if hasattr(msg, 'clock') else msg.header.stamp
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def _stepped(topic, messages, first_step_ns):
    """Split a bag topic into the republished start state and what followed the first step."""
    if topic in STAMPED:
        after = [m for _, m in messages if _stamp_ns(m) > first_step_ns]
    elif topic == '/sim_bridge/status':
        after = [m for _, m in messages
                 if json.loads(m.data)['mode'] != 'waiting_first_command']
    else:
        after = [m for _, m in messages]
    return len(messages) - len(after), after


def assert_nothing_lost(out):
    """Every message published from the first control step on is in the bag, in order.

    The start state the bridge republishes while DDS discovery finishes may reach the recorder
    before every topic is matched, so only an upper bound holds for those copies.
    """
    meta = (out / 'bag' / 'metadata.yaml').read_text()
    assert 'storage_identifier: mcap' in meta
    bridge = json.loads((out / 'bridge_report.json').read_text())
    ctl = json.loads((out / 'controller_report.json').read_text())
    topics = list(TOPIC_OF_BRIDGE_COUNT) + ['/effort_controller/commands',
                                            '/acceleration_controller/commands',
                                            '/impact_qp_controller/status',
                                            '/impact_qp_controller/step_status']
    data = read_bag_topics(out / 'bag', topics)
    before = bridge['published_before_first_step']
    after = bridge['published_after_first_step']
    first_ns = bridge['first_step_time_ns']
    period_ns = 1e9 / bridge['parameters']['control_rate_hz']
    for topic, key in TOPIC_OF_BRIDGE_COUNT.items():
        n_before, stepped = _stepped(topic, data[topic], first_ns)
        assert len(stepped) == after.get(key, 0), topic
        assert n_before <= before.get(key, 0), topic
        if topic in STAMPED:
            stamps = np.array([_stamp_ns(m) for m in stepped])
            # one message per control period: a lost one would leave a double gap
            assert stamps.size > 1 and np.all(np.abs(np.diff(stamps) - period_ns) <= 1), topic
    for topic in ('/effort_controller/commands', '/acceleration_controller/commands'):
        assert len(data[topic]) == ctl['published']['commands'], topic
    assert len(data['/impact_qp_controller/status']) == ctl['published']['status']
    assert len(data['/impact_qp_controller/step_status']) == ctl['published']['step_status']
    return data


@pytest.fixture(scope='module')
def generic(tmp_path_factory):
    # (10) crashes into the wall and becomes infeasible after it: exit 5, qp_failure
    return experiment(tmp_path_factory, 'feasibility', 'generic', 1.2, 3, outcome='qp_failure')


@pytest.fixture(scope='module')
def aware(tmp_path_factory):
    # The README's row of the paper's nominal form (a perfect model).
    return experiment(tmp_path_factory, 'feasibility', 'impact-aware', 1.6, 3, '-p',
                      'robust:=false')


@pytest.fixture(scope='module')
def stabilization(tmp_path_factory):
    return experiment(tmp_path_factory, 'stabilization', 'impact-aware', 3.0, 0,  # README
                      video=True)


def _ur5_urdf():
    """example-robot-data's UR5, found without impact_qp's code."""
    for entry in sys.path:
        path = (Path(entry) / 'cmeel.prefix' / 'share' / 'example-robot-data' / 'robots' /
                'ur_description' / 'urdf' / 'ur5_robot.urdf')
        if path.is_file():
            return path
    raise FileNotFoundError('ur5_robot.urdf')


def assert_bag_agrees_with_summary(out, s):
    """The summary's whole-arm figure against rosbags + Pinocchio on /joint_states alone."""
    _, torques = impulsive_torques(out / 'bag', _ur5_urdf(), 0.005)
    independent = float(np.max(np.abs(torques))) / 200.0
    summary = s['max_impulsive_torque_ratio']
    print(f'whole-arm ratio: summary {summary:.4f}, independent from the bag '
          f'{independent:.4f}, tip only {s["max_impulsive_torque_ratio_tip"]:.4f}')
    # The README and results.md state 0.3 %; measured 0.01-0.13 % (1.0022 against 1.0011).
    assert abs(summary - independent) <= 0.003 * independent
    return independent


def test_generic_qp_breaks_the_impulsive_torque_bounds(generic):
    out, s = generic
    assert s['first_contact_velocity_mps'] >= 0.5
    assert s['max_impulsive_torque_ratio'] > 2.0
    assert s['qp_failures'] >= 1 and s['outcome'] == 'qp_failure'
    assert s['failures'] == ['qp_failure', 'bound_exceeded']
    # results.md: 0.20 for the generic QP (its impacts with slip and other links on the wall).
    print(f'generic: jump prediction median {s["jump_prediction_error_median"]:.4f}')
    assert 0.15 <= s['jump_prediction_error_median'] <= 0.25
    assert_bag_agrees_with_summary(out, s)
    assert_nothing_lost(out)


def test_impact_aware_qp_keeps_them_at_the_fastest_safe_speed(aware):
    out, s = aware
    assert s['outcome'] == 'ok'
    # The README's 0.3 % (measured 1.0022 whole arm at this seed, 1.0011 from the bag).
    assert s['max_impulsive_torque_ratio'] <= 1.003
    assert s['other_link_impacts'] == 0 and s['other_link_contact_steps'] == 0
    assert assert_bag_agrees_with_summary(out, s) <= 1.003
    assert s['qp_failures'] == 0
    # Consistency check: the closed form uses the controller's own model and code (measured
    # 0.05 %: 0.1913 against 0.1912 m/s; 0.3 % allowed).
    v, v_max = s['first_contact_velocity_mps'], s['closed_form_max_normal_velocity_mps']
    assert abs(v - v_max) / v_max <= 0.003
    # The same limit from the simulator's M, J and restitution.
    v_sim = s['closed_form_max_normal_velocity_sim_mps']
    assert abs(v - v_sim) / v_sim <= 0.003
    assert s['max_joint_velocity_ratio'] <= 1.002
    assert s['joint_position_limit_violations'] == 0
    # results.md: (22) predicts the first impact's jump to 0.01-0.15 % (0.146 % at this seed),
    # the median over the impacts above Bullet's restitution threshold is at most 0.15 %, over
    # all 0.9-2.8 % (one impact here).
    print(f'jump prediction: first {s["first_impact_jump_prediction_error"]:.5f}, median '
          f'above threshold {s["jump_prediction_error_median_above_threshold"]:.5f}, all '
          f'{s["jump_prediction_error_median"]:.4f}')
    assert s['first_impact_jump_prediction_error'] <= 0.0015
    assert s['jump_prediction_error_median_above_threshold'] <= 0.0015
    assert s['jump_prediction_error_median'] <= 0.028
    assert_nothing_lost(out)


def test_stabilization_regulates_the_contact_force(stabilization):
    out, s = stabilization
    f_star = s['desired_force_N']
    # The README's 57.00 N: measured 57.001 N, std 0.0003 N; 0.01 N allowed for both.
    assert abs(s['post_impact_force_mean_N'] - f_star) <= 0.01
    assert s['post_impact_force_std_N'] <= 0.01
    assert s['contact_maintained'] is True
    # The robust default keeps 0.81 of the bound on a perfect model (1 / (1.9/1.8 x 1.17) =
    # 0.8097, and the 0.3 % of BOUND_TOLERANCE; the README's row: 0.8098, 0.8093 from the bag).
    assert s['max_impulsive_torque_ratio'] <= 0.8097 * BOUND_TOLERANCE
    assert assert_bag_agrees_with_summary(out, s) <= 0.8097 * BOUND_TOLERANCE
    print(f'robust default: jump prediction first {s["first_impact_jump_prediction_error"]:.5f}'
          f', all {s["jump_prediction_error_median"]:.4f}')
    assert s['first_impact_jump_prediction_error'] <= 0.0015     # measured 0.011 %
    assert s['qp_failures'] == 0
    # The robust default: first contact at the closed form of its own c_max and bound
    # (measured 0.15106 against 0.15104 m/s, 0.013 %; 0.3 % allowed).
    assert s['robust'] is True
    v, v_max = s['first_contact_velocity_mps'], s['closed_form_max_normal_velocity_controller_mps']
    assert abs(v - v_max) / v_max <= 0.003


def test_one_state_per_sim_time_and_no_fallback_at_the_normal_end(stabilization):
    """The bag holds /joint_states once per stamp, the start state included (the bridge sends
    it once the controller has marked its inputs matched and its outputs' handshake done:
    without the mark it was lost and sent again a second later in 5 of 14 loaded runs; with a
    mark on the readers alone, it waited once for the recorder past that second), and the
    controller is stopped when the bridge ends, before its stale-state watchdog commands a
    fallback."""
    import collections
    out, s = stabilization
    states = read_bag_topics(out / 'bag', ['/joint_states'])['/joint_states']
    copies = collections.Counter(_stamp_ns(m) for _, m in states)
    first = min(copies)
    print(f'/joint_states: {len(states)} messages, {copies[first]} at t = 0')
    report = json.loads((out / 'bridge_report.json').read_text())
    assert 'marked its inputs matched' in report['start_state_for'], report['start_state_for']
    # What a second copy came from: the net's timeout (a lost or unanswered state) or a reader
    # matched after the first; the controller's counters say whether it waited.
    counters = json.loads((out / 'controller_report.json').read_text())['counters']
    why = {'republished': report['republished'], **{k: counters[k] for k in (
        'waiting_for_subscribers', 'waiting_for_wrench', 'duplicate_states', 'reanswered',
        'intake_rebuilds', 'stalls')}}
    assert max(copies.values()) == 1, why
    log = (out / 'logs' / 'controller.log').read_text()
    assert 'no joint state' not in log and 'fallback' not in log
    assert s['fallback_steps'] == 0


def test_plots_read_from_the_bag_alone(stabilization):
    out, _ = stabilization
    data = assert_nothing_lost(out)
    paths = sorted(p.name for p in (out / 'plots').glob('*.png'))
    assert paths == ['contact_force.png', 'contact_velocity.png', 'impulsive_force.png',
                     'joint_torques.png']
    _, series = plot_bag(out / 'bag', out / 'replot', return_series=True)
    n_states = len(data['/joint_states'])
    n_wrench = len(data['/force_torque_sensor_broadcaster/wrench'])
    # one status record per step: step_status every step, the full JSON merged in where due
    n_steps = len(data['/impact_qp_controller/step_status'])
    n_full_status = sum(1 for _, m in data['/impact_qp_controller/status']
                        if 'normal_velocity' in json.loads(m.data))
    assert 0 < n_full_status < n_steps
    assert series['joint_torques']['effort'] == n_states
    assert series['contact_velocity']['normal_velocity'] == n_steps
    assert series['contact_force']['force_normal'] == n_wrench
    assert series['contact_force']['f_qp_normal'] == n_steps
    assert series['contact_velocity']['impacts'] == len(data['/sim_bridge/impacts'])


def test_the_default_run_can_be_watched(stabilization):
    """The bag holds what RViz2 and Foxglove need, and impact.mp4 shows the arm reach the
    wall (docs/visualize.md)."""
    import imageio_ffmpeg
    from rosbags.highlevel import AnyReader
    out, s = stabilization
    counts = {}
    impulse_arrows = []          # (sim time, length) of each predicted-impulse arrow drawn
    with AnyReader([out / 'bag']) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for connection, _t, raw in reader.messages():
            if connection.topic in ('/robot_description', '/tf', '/tf_static',
                                    '/impact_qp/markers'):
                msg = reader.deserialize(raw, connection.msgtype)
                if connection.topic == '/impact_qp/markers':
                    for m in msg.markers:
                        if m.ns == 'predicted_impulse' and m.action == 0 and \
                                len(m.points) == 2:
                            a, b = m.points
                            impulse_arrows.append((m.header.stamp.sec + 1e-9 *
                                                   m.header.stamp.nanosec,
                                                   np.hypot(b.x - a.x, np.hypot(b.y - a.y,
                                                                                b.z - a.z))))
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
    # The controller's predicted impulse is drawn through the approach (from the per-step
    # status), and not after the impact.
    t_impact = s['impacts'][0]['t_s']
    before = [length for t, length in impulse_arrows if t < t_impact - 0.05]
    assert len(before) >= 0.8 * 30 * (t_impact - 0.05) and min(before) > 0.0
    assert not [t for t, _ in impulse_arrows if t > t_impact + 0.1]
    assert types['/tf'] == types['/tf_static'] == 'tf2_msgs/msg/TFMessage'
    assert types['/impact_qp/markers'] == 'visualization_msgs/msg/MarkerArray'
    assert counts['/robot_description'] == 1 and counts['/tf_static'] == 1
    assert counts['/tf'] == 1 + round(3.0 * 200)         # one per stamp: start + every step
    assert abs(counts['/impact_qp/markers'] - 3.0 * 30) <= 2
    reader = imageio_ffmpeg.read_frames(str(out / 'impact.mp4'))
    next(reader)
    frames = sum(1 for _ in reader)
    assert s['tip_impacts'] >= 1
    # 30 frames per s of sim time, 5 times as many in the 0.3 s around an impact
    assert frames >= 3.0 * 30 + 0.3 * 30 * 4, frames


def test_max_impulse_beats_statics(tmp_path_factory):
    out, s = experiment(tmp_path_factory, 'max-impulse', 'impact-aware', 2.0, 0, '--no-plots')
    assert s['average_impulsive_force_N'] > s['max_static_normal_force_N']
    assert s['impulsive_to_static_force_ratio'] > 1.0
    # The README's max-impulse row: 0.8098 (robust default, 424 N vs 296 N).
    print(f'max-impulse: ratio {s["max_impulsive_torque_ratio"]:.4f}, '
          f'{s["average_impulsive_force_N"]:.1f} N vs {s["max_static_normal_force_N"]:.1f} N')
    assert s['max_impulsive_torque_ratio'] <= BOUND_TOLERANCE
    assert assert_bag_agrees_with_summary(out, s) <= BOUND_TOLERANCE


def test_a_wrist_that_strikes_before_the_tip_is_other_link_first(tmp_path_factory):
    """The tool axis turned back into the wrist (past the robot check with --force, link
    clearance off): the wrist's far side strikes the wall 0.75 s in and the tip never does.
    Judged other_link_first (exit 4), not no_impact, from the bridge's own records."""
    out, s = experiment(tmp_path_factory, 'feasibility', 'impact-aware', 1.0, 0, '--no-plots',
                        '--tool-axis', '0', '0', '-1', '--contact-offset', '0', '0', '-0.05',
                        '--force', '-p', 'link_clearance:=false', outcome='other_link_first')
    assert 'fail leading links' in (out / 'robot_check.txt').read_text()
    assert s['failures'][:2] == ['other_link_first', 'no_impact']
    impacts = json.loads((out / 'bridge_report.json').read_text())['impacts']
    assert impacts and not any(r['tip_impact'] for r in impacts)
    assert impacts[0]['other_links_in_contact'] and impacts[0]['links'], impacts[0]


def test_a_dead_node_fails_the_experiment_with_a_message(tmp_path):
    proc = subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                           'feasibility', '--out', str(tmp_path), '--duration', '1', '--quiet',
                           '-p', 'velocity_limit:=[1e9, 1e9, 1e9, 1e9, 1e9, 1e9]',
                           '--no-record', '--force'],     # past the start-up robot check
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    # the controller refuses limits looser than the URDF's at start-up (velocity_limit is the
    # controller's alone; torque_limit would reach the bridge too); the bridge is fine
    assert 'controller' in proc.stderr and 'URDF limit' in proc.stderr, proc.stderr[-2000:]


def test_desired_force_set_live_moves_the_regulated_force(tmp_path):
    """`ros2 param set impact_qp_controller desired_force 80` during a run, over the service."""
    from ros_helpers import isolate_domain
    domain = isolate_domain()           # this pytest run's leased domain
    out = tmp_path / 'live'
    # The run must outlast this node's DDS discovery: on a quick host 4.5 s of sim time ended
    # (in 1.7 s of stepping) before the first status reached it. Any moment after t = 1.5 s
    # with 1.5 s left does for the change.
    run = subprocess.Popen([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                            'stabilization', '--out', str(out), '--duration', '12', '--seed',
                            '1', '--quiet', '--no-plots', '--domain-id', str(domain)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    env_before = dict(os.environ)
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    from std_msgs.msg import String
    rclpy.init()
    node = rclpy.create_node('live_tuner')
    status = []
    node.create_subscription(String, '/impact_qp_controller/status',
                             lambda m: status.append(json.loads(m.data)), 100)
    try:
        end = time.monotonic() + 120
        t_contact = None
        while time.monotonic() < end and run.poll() is None:
            rclpy.spin_once(node, timeout_sec=0.05)
            if status and status[-1].get('phase') == 'contact' and t_contact is None:
                t_contact = status[-1]['t']
            # pressing f* for 1 s before the change (the robust default touches at ~1.4 s)
            if t_contact is not None and status[-1]['t'] > max(1.5, t_contact + 1.0):
                break
        assert run.poll() is None, (
            f'the run ended before a contact status past t = 1.5 s reached this node '
            f'({len(status)} seen, the first at t = {status[0]["t"] if status else None})',
            run.communicate())
        client = node.create_client(SetParameters, '/impact_qp_controller/set_parameters')
        assert client.wait_for_service(10.0)
        bad = client.call_async(SetParameters.Request(parameters=[
            Parameter('restitution_max', value=2.0).to_parameter_msg()]))
        rclpy.spin_until_future_complete(node, bad, timeout_sec=10)
        assert not bad.result().results[0].successful
        fut = client.call_async(SetParameters.Request(parameters=[
            Parameter('desired_force', value=80.0).to_parameter_msg()]))
        rclpy.spin_until_future_complete(node, fut, timeout_sec=10)
        assert fut.result().results[0].successful
        t_set = status[-1]['t']
    finally:
        node.destroy_node()
        rclpy.shutdown()
        os.environ.clear()
        os.environ.update(env_before)
    stdout, stderr = run.communicate(timeout=300)
    assert run.returncode == 0, stderr[-3000:]
    wrench = read_bag_topics(out / 'bag', ['/force_torque_sensor_broadcaster/wrench'])
    t = np.array([m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                  for _, m in wrench['/force_torque_sensor_broadcaster/wrench']])
    f = np.array([-m.wrench.force.x for _, m in wrench['/force_torque_sensor_broadcaster/wrench']])
    assert t[-1] - t_set > 1.5, 'the change came too late in the run to settle'
    last = t > t[-1] - 0.5
    before = (t > t_set - 0.5) & (t < t_set)
    print(f'live f*: {f[before].mean():.4f} N before the set, {f[last].mean():.4f} N '
          f'(std {f[last].std():.4f} N) over the last 0.5 s')
    # The new f* held to the README's 0.01 N once settled (1.5 s after the set at least;
    # measured 80.0000 N). The window before the set starts 0.5 s after the contact, still
    # settling (measured 57.0045 N): 0.05 N.
    assert abs(f[last].mean() - 80.0) <= 0.01
    assert abs(f[before].mean() - 57.0) <= 0.05


def test_nothing_lost_at_1khz_control(tmp_path_factory):
    out, s = experiment(tmp_path_factory, 'stabilization', 'impact-aware', 3.0, 1,
                        '--control-rate', '1000', '--no-plots')
    data = assert_nothing_lost(out)
    assert len(data['/joint_states']) >= 1500
    print(f'1 kHz: ratio {s["max_impulsive_torque_ratio"]:.4f}, '
          f'{s["post_impact_force_mean_N"]:.4f} N')
    assert s['max_impulsive_torque_ratio'] <= BOUND_TOLERANCE and s['qp_failures'] == 0
    assert s['other_link_contact_steps'] == 0


def test_acceleration_interface_regulates_force_and_keeps_the_bounds(tmp_path_factory):
    """The paper's acceleration command: the bridge converts q̈ by inverse dynamics with the
    tip sensor's measured wrench (docs/sim_bridge.md)."""
    out, s = experiment(tmp_path_factory, 'stabilization', 'impact-aware', 3.0, 1, '--no-plots',
                        '-b', 'command_interface:=acceleration')
    f_star = s['desired_force_N']
    print(f'acceleration interface: {s["post_impact_force_mean_N"]:.3f} N, whole-arm ratio '
          f'{s["max_impulsive_torque_ratio"]:.4f}')
    # results.md: 57.000 N, std 0.0000 N; 0.01 N as for the first command.
    assert abs(s['post_impact_force_mean_N'] - f_star) <= 0.01
    assert s['contact_maintained'] is True
    assert s['max_impulsive_torque_ratio'] <= BOUND_TOLERANCE and s['qp_failures'] == 0
