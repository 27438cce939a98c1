# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp check-robot``: one test per check that fails, with its message and exit code, and
the registered arms and a foreign URDF passing with the values they print."""

import math

import foreign_urdf as F
import pytest

from impact_qp import cli
from impact_qp.check_robot import (CHECK_EXIT_CODES, RobotCheckError, auto_contact_offset,
                                   check_robot)

REGISTRY_OFFSETS = {'ur3': (0.0, 0.0, 0.02), 'ur5': (0.0, 0.0, 0.02), 'ur10': (0.0, 0.0, 0.02),
                    'panda': (0.0, 0.0, 0.03)}
# A UR5 start where the tool faces the wall (3 deg) and the forearm is 41.6 mm ahead of the
# contact point towards it; a wall 0.05 m away is reachable from there.
LEADING_Q0 = [1.026, -0.748, 0.616, 0.181, 2.642, 0.262]
# A UR5 start with the tool facing the wall and wrist 2 at 0: wrist 1 and wrist 3 parallel to
# the shoulder and elbow, the contact Jacobian singular.
SINGULAR_Q0 = [-math.pi / 2, -1.9, 2.0, -0.1, 0.0, 0.0]


@pytest.fixture(scope='module')
def urdf(tmp_path_factory):
    return str(F.write_foreign_ur5(tmp_path_factory.mktemp('lab_arm')))


def _run(robot, q0=None, wall_distance=None, **description):
    """check_robot on both nodes' parameters, as build_parameters shares them."""
    ctl = dict(robot=robot, task_set='stabilization', **description)
    brg = dict(robot=robot, **description)
    if q0 is not None:
        brg['q0'] = list(q0)
    if wall_distance is not None:
        brg['wall_distance'] = wall_distance
    return check_robot(ctl, brg)


def _foreign(urdf, **changes):
    description = dict(contact_frame=F.TOOL_FRAME, contact_offset=F.CONTACT_OFFSET,
                       tool_axis=F.TOOL_AXIS, gravity=F.Y_UP_GRAVITY,
                       torque_limit=F.UR5_TORQUE)
    description.update(changes)
    return {k: v for k, v in description.items() if v is not None}


def _finding(result, check):
    found = [f for f in result.findings if f.check == check]
    assert len(found) == 1, [f.text for f in result.findings]
    return found[0]


def _only_failure(result, check):
    assert [f.check for f in result.failures] == [check], result.lines()
    assert result.exit_code == CHECK_EXIT_CODES[check]
    return _finding(result, check)


@pytest.mark.parametrize('robot', sorted(REGISTRY_OFFSETS))
def test_registered_arms_pass_and_auto_gives_their_offsets(robot):
    result = _run(robot)
    assert result.exit_code == 0, result.lines()
    assert [f.status for f in result.findings] == ['ok'] * 8, result.lines()
    # The foremost point of the tool's collision geometry along the tool axis: the UR flange
    # face at tool0, the Panda's fingertips 9.5 mm past panda_hand_tcp; auto puts the contact
    # point 20 mm ahead of it, rounded up to the mm: the registry's offsets.
    foremost = 0.0095 if robot == 'panda' else 0.0
    assert result.data['foremost'] == pytest.approx(foremost, abs=1.5e-3)
    along = REGISTRY_OFFSETS[robot][2]
    assert result.data['gap'] == pytest.approx(along - result.data['foremost'], abs=1e-9)
    assert result.data['gap'] >= 0.0185
    expected = (0.0, 0.0, 0.019) if robot == 'ur3' else REGISTRY_OFFSETS[robot]
    assert auto_contact_offset({'robot': robot}) == pytest.approx(list(expected), abs=1e-9)
    assert result.values['--contact-offset'] == ' '.join(
        '0' if v == 0 else f'{v:g}' for v in REGISTRY_OFFSETS[robot])
    assert result.data['reach']['max_distance'] > 0.25
    assert result.data['sigma_min'] > 0.08 and result.data['axes_in_line'] == []
    assert min(result.data['link_margins'].values()) > 0.0185
    assert 'a run can start' in result.lines()[-1]


def test_the_foreign_urdf_passes_with_the_values_it_prints(urdf):
    result = _run(urdf, F.UR5_Q0, **_foreign(urdf))
    assert result.exit_code == 0, result.lines()
    assert [f.status for f in result.findings] == ['ok'] * 8, result.lines()
    assert result.values['--contact-offset'] == '0.02 0 0'
    assert result.values['--tool-axis'] == '1 0 0'
    assert result.values['--gravity'] == '0 -9.81 0'
    assert result.values['--torque-limit'] == '150 150 150 28 28 28'
    assert result.values['--q0'] == '0 -1.9 2 -0.1 1.5707963 0'
    # The same arm as the UR5: the same figures.
    ur5 = _run('ur5')
    for key in ('foremost', 'gap', 'sigma_min'):
        assert result.data[key] == pytest.approx(ur5.data[key], abs=1e-6)
    assert result.data['reach']['max_distance'] == pytest.approx(
        ur5.data['reach']['max_distance'], abs=2e-3)
    # With --contact-offset auto along +x of tool0:
    assert auto_contact_offset({'robot': urdf, 'contact_frame': F.TOOL_FRAME,
                                'tool_axis': F.TOOL_AXIS}) == pytest.approx([0.02, 0.0, 0.0])


def test_a_leading_link_is_named_with_its_margin():
    result = _run('ur5', LEADING_Q0, wall_distance=0.05)
    finding = _only_failure(result, 'leading_links')
    assert result.exit_code == 14
    assert "the controller's model: forearm_link 41.6 mm ahead of it" in finding.text
    assert 'the simulator: forearm_link cross the wall' in finding.text
    assert 'each must stay 5.0 mm behind it' in finding.text
    assert result.data['link_margins']['forearm_link'] == pytest.approx(-0.0416, abs=2e-4)


def test_a_wrong_tool_axis_gives_the_axis_that_faces_the_wall(urdf):
    # The foreign URDF's tool faces +x of tool0; left at the default +z, it points 90 deg away,
    # and the wrist then leads the contact point (named too, after the tool axis).
    result = _run(urdf, F.UR5_Q0, **_foreign(urdf, tool_axis=None, contact_offset=[0, 0, 0.02]))
    finding = _finding(result, 'tool_axis')
    assert finding.status == 'fail' and result.exit_code == 12
    assert '[0, 0, 1] in tool0 points 90 deg from the wall at q0' in finding.text
    assert 'the axis of tool0 that faces the wall is [1, 0, 0]: set --tool-axis 1 0 0' \
        in finding.text
    assert result.data['tool_axis_angle_deg'] == pytest.approx(90.0, abs=0.5)
    assert result.values['--tool-axis'] == '1 0 0'
    # The offset to set with the new axis: 20 mm past the flange along it.
    assert result.values['--contact-offset'] == '0.02 0 0'


def test_a_missing_limit_gives_the_torque_each_joint_needs_at_q0(urdf):
    result = _run(urdf, F.UR5_Q0, **_foreign(urdf, torque_limit=None))
    finding = _only_failure(result, 'limits')
    assert result.exit_code == 11
    assert finding.text.startswith('no torque limit for joint(s) shoulder_pan_joint, '
                                   'shoulder_lift_joint, elbow_joint, wrist_1_joint, '
                                   'wrist_2_joint, wrist_3_joint (URDF effort 0 or missing): '
                                   'give --torque-limit with 6 values')
    assert 'at q0 gravity needs 0 1.5 15.6 0 0 0 Nm' in finding.text
    assert 'with the push of 57 N 6.2 13.8 23.2 5.4 0 0 Nm' in finding.text
    assert result.data['gravity_torque_q0'][2] == pytest.approx(-15.6, abs=0.05)


def test_an_unreachable_wall_gives_the_largest_distance_that_can_be_touched():
    result = _run('ur5', wall_distance=0.6)
    finding = _only_failure(result, 'reach')
    assert result.exit_code == 15
    d_max = result.data['reach']['max_distance']
    assert 0.45 < d_max < 0.5
    assert f'the contact point reaches {d_max:.3f} m towards the wall' in finding.text
    assert 'the wall at 0.6 m is out of reach' in finding.text
    assert f'--wall-distance {d_max:.3f} or less' in finding.text
    # Under a torque limit the shoulder cannot hold the stretched arm: the reach ends earlier,
    # and the line names the joint.
    weak = _run('ur5', wall_distance=0.4, torque_limit=[150, 20, 150, 28, 28, 28])
    finding = _only_failure(weak, 'reach')
    assert weak.data['reach']['max_distance'] == pytest.approx(0.331, abs=2e-3)
    assert '(beyond: shoulder_lift_joint needs 20.0' in finding.text
    assert 'Nm > 20 Nm)' in finding.text


def test_a_singular_q0_names_the_joints_and_a_posture_that_is_not():
    result = _run('ur5', SINGULAR_Q0)
    finding = _only_failure(result, 'singularity')
    assert result.exit_code == 16
    assert result.data['sigma_min'] < 1e-6
    assert 'smallest singular value of the contact Jacobian at q0 0.000' in finding.text
    assert 'joints wrist_1_joint, wrist_3_joint can counter-rotate' in finding.text
    assert result.data['nearby_sigma'] >= 0.1
    shown = finding.text.split('--q0 ')[1].split(' (smallest singular value')[0]
    assert [float(v) for v in shown.split()] == pytest.approx(
        [float(v) for v in result.values['--q0'].split()], abs=1e-4)
    # The posture it gives passes.
    again = _run('ur5', [float(v) for v in result.values['--q0'].split()])
    assert again.exit_code == 0, again.lines()
    assert again.data['sigma_min'] >= 0.1
    assert again.data['tool_axis_angle_deg'] == pytest.approx(
        result.data['tool_axis_angle_deg'], abs=0.1)


TWO_IN_LINE = """<robot name="in_line">
  <link name="base_link"/>
  <link name="l1"/><link name="l2"/>
  <link name="l3"><collision><origin xyz="0 0 0.05"/><geometry><box size="0.04 0.04 0.1"/>
  </geometry></collision></link>
  <joint name="j1" type="revolute"><parent link="base_link"/><child link="l1"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
  <joint name="j3" type="revolute"><parent link="l2"/><child link="l3"/>
    <origin xyz="0 0 0.2"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
</robot>
"""


def test_joint_axes_in_line_are_named(tmp_path):
    import numpy as np
    from impact_qp.check_robot import axes_in_line
    from impact_qp.core.robot_model import RobotModel
    path = tmp_path / 'in_line.urdf'
    path.write_text(TWO_IN_LINE)
    model = RobotModel.from_name(str(path), contact_frame='l3', contact_offset=[0, 0, 0.1])
    # j2 at 0: j1 and j3 turn about the same vertical line.
    assert axes_in_line(model, np.zeros(3)) == [('j1', 'j3')]
    assert axes_in_line(model, np.array([0.0, 0.3, 0.0])) == []
    # The UR5's wrist 2 at 0 makes wrist 1 and wrist 3 parallel but 94.65 mm apart: singular
    # (with the shoulder and the elbow), not in line.
    ur5 = RobotModel.from_name('ur5')
    assert axes_in_line(ur5, np.array(SINGULAR_Q0)) == []


def test_a_tip_face_on_the_clearance_margin_fails_and_auto_moves_it():
    result = _run('ur5', contact_offset=[0.0, 0.0, 0.005])
    finding = _only_failure(result, 'contact_offset')
    assert result.exit_code == 13
    assert 'wrist_3_link at -0.0005 m in tool0; the contact point (0.005 m) is 5.5 mm ahead' \
        in finding.text
    assert 'the tool face sits on the clearance margin (5.0 mm)' in finding.text
    assert 'it needs at least 10.0 mm' in finding.text
    assert 'set --contact-offset 0 0 0.02' in finding.text
    # Behind the tool face: the wrist strikes first (the simulator sees it lead too).
    behind = _run('ur5', contact_offset=[0.0, 0.0, -0.01])
    finding = _finding(behind, 'contact_offset')
    assert finding.status == 'fail' and behind.exit_code == 13
    assert 'wrist_3_link reaches 9.5 mm past the contact point and strikes the wall first' \
        in finding.text
    # 1 cm ahead: a run starts, with a warning.
    near = _run('ur5', contact_offset=[0.0, 0.0, 0.0105])
    assert near.exit_code == 0
    assert _finding(near, 'contact_offset').status == 'warn'


def test_default_gravity_under_a_rotated_base_warns_with_the_value(urdf):
    result = _run(urdf, F.UR5_Q0, **_foreign(urdf, gravity=None))
    finding = _finding(result, 'gravity')
    assert finding.status == 'warn' and result.exit_code == 0
    assert "the 'base_link' link's z axis is along [0, 1, 0]" in finding.text
    assert 'an upright arm needs --gravity 0 -9.81 0' in finding.text
    assert result.values['--gravity'] == '0 -9.81 0'


def test_the_command_prints_the_values_and_exits_with_the_check_code(capsys, urdf):
    code = cli.main(['check-robot', '--robot', urdf, '--contact-frame', 'tool0',
                     '--contact-offset', 'auto', '--tool-axis', '1', '0', '0', '--gravity',
                     '0', '-9.81', '0', '--q0'] + [str(v) for v in F.UR5_Q0])
    out = capsys.readouterr()
    assert code == 11, out.out
    assert 'fail limits: no torque limit for joint(s) shoulder_pan_joint' in out.out
    assert 'impact_qp check-robot: a run would fail (limits): exit 11' in out.err
    code = cli.main(['check-robot', '--robot', urdf, '--contact-frame', 'tool0',
                     '--contact-offset', 'auto', '--tool-axis', '1', '0', '0', '--gravity',
                     '0', '-9.81', '0', '--torque-limit'] +
                    [str(v) for v in F.UR5_TORQUE] + ['--q0'] + [str(v) for v in F.UR5_Q0])
    out = capsys.readouterr()
    assert code == 0, out.out
    assert '--contact-offset 0.02 0 0' in out.out and 'a run can start' in out.out
    with pytest.raises(SystemExit):
        cli.main(['check-robot', '--contact-offset', '0', '0'])
    assert '--contact-offset: give 3 numbers X Y Z [m] or auto' in capsys.readouterr().err


def test_contact_offset_auto_reaches_both_nodes(urdf):
    from impact_qp.experiment import build_parameters
    params = build_parameters('stabilization', 'impact-aware', robot=urdf,
                              robot_description=dict(contact_frame='tool0',
                                                     contact_offset='auto',
                                                     tool_axis=F.TOOL_AXIS))
    assert params['impact_qp_controller']['contact_offset'] == pytest.approx([0.02, 0, 0])
    assert params['sim_bridge']['contact_offset'] == pytest.approx([0.02, 0, 0])
    params = build_parameters('stabilization', 'impact-aware', robot='panda',
                              bridge={'contact_offset': 'auto'})
    assert params['impact_qp_controller']['contact_offset'] == pytest.approx([0, 0, 0.03])


def test_an_experiment_stops_before_any_process_unless_forced(tmp_path, monkeypatch, capsys):
    from impact_qp import experiment
    for name in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        monkeypatch.delenv(name, raising=False)     # run_experiment sets them

    class Started(Exception):
        pass

    def no_monitor():
        raise Started()
    monkeypatch.setattr(experiment, '_Monitor', no_monitor)
    with pytest.raises(RobotCheckError) as error:
        experiment.run_experiment('stabilization', 'impact-aware', str(tmp_path), robot='ur5',
                                  wall_distance=0.6)
    assert error.value.exit_code == 15
    assert 'the robot check predicts a failed run (exit 15): reach:' in str(error.value)
    assert 'give --force to run anyway' in str(error.value)
    out = capsys.readouterr().out
    assert 'fail reach:' in out and 'robot check of ur5:' in out
    assert 'fail reach:' in (tmp_path / 'robot_check.txt').read_text()
    assert not (tmp_path / 'params.yaml').exists()
    # The run's wall is the seed's draw: seed 0 draws 0.188 m, which the UR5 reaches.
    with pytest.raises(Started):
        experiment.run_experiment('stabilization', 'impact-aware', str(tmp_path), robot='ur5',
                                  seed=0, quiet=True)
    assert capsys.readouterr().out == ''
    assert "the run's wall is at 0.188 m (seed 0)" in ' '.join(
        (tmp_path / 'robot_check.txt').read_text().split())
    with pytest.raises(Started):
        experiment.run_experiment('stabilization', 'impact-aware', str(tmp_path), robot='ur5',
                                  wall_distance=0.6, force=True)
    assert '--force: running although' in capsys.readouterr().out


def test_a_light_arm_whose_impulse_task_cannot_start_gets_the_weight_that_does():
    """max-impulse on the UR3: at w_impulse 1 the push of (24) loses to the posture task and
    the dry run never reaches the wall (the run ends no_impact); the check names the weight
    with which it strikes, and passes with it."""
    ctl = dict(robot='ur3', task_set='max-impulse', approach_tasks=[
        'orientation', 'plane', 'impulse', 'posture'])
    brg = dict(robot='ur3', wall_distance=0.188, duration_s=4.0)
    result = check_robot(ctl, brg)
    found = _only_failure(result, 'impulse_start')
    assert 'loses to the posture task' in found.text and 'w_impulse:=' in found.text
    suggested = result.data['impulse_start']['suggested_w_impulse']
    assert suggested > 1.0 and result.values['-p'] == f'w_impulse:={suggested:g}'
    assert result.data['impulse_start']['peak_speed_mps'] < 0.05
    again = check_robot(dict(ctl, w_impulse=suggested), brg)
    assert again.exit_code == 0, again.lines()
    assert _finding(again, 'impulse_start').status == 'ok'


def test_a_contact_point_behind_the_whole_tip_link_is_a_finding_not_a_crash():
    # 3 cm behind tool0: every collision point of wrist 3 lies ahead of the contact point, so
    # the link geometry keeps no point of it (it raised ValueError building that empty body).
    result = _run('ur5', contact_offset=[0.0, 0.0, -0.03])
    assert [f.check for f in result.failures] == ['contact_offset', 'leading_links'], \
        result.lines()
    assert result.exit_code == CHECK_EXIT_CODES['contact_offset']
    finding = _finding(result, 'leading_links')
    assert 'the simulator: wrist_3_link, ee_link cross the wall at the contact point' in \
        finding.text
    # the controller's model has no wrist 3 body left; wrist 2 is the closest, 4.8 mm behind
    assert 'wrist_3_link' not in result.data['link_margins']
    assert result.data['link_margins']['wrist_2_link'] == pytest.approx(0.0048, abs=2e-4)
