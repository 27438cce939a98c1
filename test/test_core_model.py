# SPDX-License-Identifier: BSD-3-Clause
"""Robot model and impact model against finite differences and Pinocchio's impulse dynamics."""

import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from impact_qp.core.errors import UnknownFrameError, UnknownRobotError
from impact_qp.core.impact_model import (contact_velocity_jump_eq4, equivalent_mass_eq6,
                                         impulsive_torque_eq19, joint_velocity_jump_eq22,
                                         weighted_pseudo_inverse_eq19)
from impact_qp.core.robot_model import RobotModel

RNG = np.random.default_rng(7)


@pytest.fixture(scope='module', params=['ur5', 'panda'])
def model(request):
    return RobotModel.from_name(request.param)


def random_state(m, rng, v_scale=1.0):
    lo = np.maximum(m.limits.q_min, -np.pi)
    hi = np.minimum(m.limits.q_max, np.pi)
    q = lo + (hi - lo) * rng.uniform(0.05, 0.95, m.n)
    return q, rng.normal(0.0, v_scale, m.n)


def test_dJ_dq_matches_finite_difference_of_J_dq(model):
    """J̇q̇ equals d/dt (J(q) q̇) along q(t) = q + q̇ t at fixed q̇ (central difference)."""
    worst = 0.0
    for _ in range(20):
        q, dq = random_state(model, RNG)
        st = model.update(q, dq)
        h = 1e-6
        jp = model.update(q + dq * h, dq).J @ dq
        jm = model.update(q - dq * h, dq).J @ dq
        fd = (jp - jm) / (2 * h)
        worst = max(worst, np.linalg.norm(fd - st.dJ_dq) / max(np.linalg.norm(fd), 1e-3))
    assert worst < 1e-6


def test_jacobian_matches_finite_difference_of_position(model):
    q, _ = random_state(model, RNG)
    st = model.update(q, np.zeros(model.n))
    h = 1e-7
    fd = np.column_stack([(model.contact_position(q + h * e) - model.contact_position(q - h * e))
                          / (2 * h) for e in np.eye(model.n)])
    assert np.max(np.abs(fd - st.J)) < 1e-7


def test_eq22_with_c0_and_normal_velocity_matches_pinocchio_impulse_dynamics(model):
    """c = 0 and ṗ⁻ along n: (22) is a sticking point contact, which Pinocchio solves itself."""
    frame = model.model.frames[model.contact_frame_id]
    cmodel = pin.RigidConstraintModel(pin.ContactType.CONTACT_3D, model.model,
                                      frame.parentJoint, frame.placement,
                                      pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    cmodels = pin.StdVec_RigidConstraintModel()
    cmodels.append(cmodel)
    cdatas = pin.StdVec_RigidConstraintData()
    cdatas.append(cmodel.createData())
    worst = 0.0
    for _ in range(20):
        q, _ = random_state(model, RNG)
        n = RNG.normal(size=3)
        n /= np.linalg.norm(n)
        st0 = model.update(q, np.zeros(model.n))
        # Joint velocity whose contact-point velocity is -0.3 n (approaching the surface).
        dq = np.linalg.pinv(st0.J) @ (-0.3 * n)
        st = model.update(q, dq)
        data = model.model.createData()
        pin.initConstraintDynamics(model.model, data, cmodels, cdatas)
        dq_after = pin.impulseDynamics(model.model, data, q, dq, cmodels, cdatas, 0.0,
                                       pin.ProximalSettings(1e-14, 1e-14, 0, 1))
        ref = dq_after - dq
        ours = joint_velocity_jump_eq22(st.J, st.M_inv, n, 0.0, dq, 'paper')
        worst = max(worst, np.linalg.norm(ours - ref) / np.linalg.norm(ref))
    assert worst <= 1e-6, worst


@pytest.mark.parametrize('jump_model', ['paper', 'sticking', 'frictionless'])
def test_contact_velocity_jump_is_eq4_for_any_velocity(model, jump_model):
    """J δq̇ = −(1+c) P_n ṗ⁻ (paper); the other models reverse the normal part the same way."""
    worst = 0.0
    for _ in range(50):
        q, dq = random_state(model, RNG)
        st = model.update(q, dq)
        n = RNG.normal(size=3)
        n /= np.linalg.norm(n)
        c = RNG.uniform(0, 1)
        jump = joint_velocity_jump_eq22(st.J, st.M_inv, n, c, dq, jump_model)
        dp = st.J @ jump
        expected = contact_velocity_jump_eq4(n, c, st.J @ dq)
        if jump_model == 'paper':
            err = np.linalg.norm(dp - expected)
        else:   # normal component identical to (4)
            err = abs(n @ dp - n @ expected)
        if jump_model == 'sticking':  # and the tangential contact velocity vanishes
            post = st.J @ (dq + jump)
            err = max(err, np.linalg.norm(post - (n @ post) * n))
        worst = max(worst, err / max(np.linalg.norm(st.J @ dq), 1e-9))
    assert worst < 1e-9


def test_impulsive_torque_eq19_is_M_jump_over_dt(model):
    q, dq = random_state(model, RNG)
    st = model.update(q, dq)
    n = np.array([-1.0, 0.0, 0.0])
    dtau = impulsive_torque_eq19(st.J, st.M_inv, n, 0.8, 0.005, dq)
    jump = joint_velocity_jump_eq22(st.J, st.M_inv, n, 0.8, dq)
    assert np.allclose(dtau, st.M @ jump / 0.005, rtol=1e-9, atol=1e-9)
    # Definition of J_M† and M_eq (6).
    M_eq = equivalent_mass_eq6(st.J, st.M_inv)
    assert np.allclose(weighted_pseudo_inverse_eq19(st.J, st.M_inv), st.J.T @ M_eq)
    assert np.allclose(M_eq, st.M_eq)


def test_unknown_robot_and_frame_name_the_choices(tmp_path):
    with pytest.raises(UnknownRobotError, match='ur5'):
        RobotModel.from_name('kuka_kr5')
    with pytest.raises(UnknownRobotError, match='not found'):
        RobotModel.from_name(str(tmp_path / 'missing.urdf'))
    with pytest.raises(UnknownFrameError, match='tool0'):
        RobotModel.from_name('ur5', contact_frame='palm')


def test_limits_come_from_urdf_and_can_be_overridden():
    m = RobotModel.from_name('ur5')
    assert np.allclose(m.limits.tau_max, [150, 150, 150, 28, 28, 28])
    assert np.allclose(m.limits.dq_max, [3.15, 3.15, 3.15, 3.2, 3.2, 3.2])
    m2 = RobotModel.from_name('ur5', tau_max=[25.0] * 6)
    assert np.allclose(m2.limits.tau_max, 25.0)
    with pytest.raises(ValueError, match='6 values'):
        RobotModel.from_name('ur5', tau_max=[25.0] * 5)


def test_core_does_not_import_rclpy():
    code = ('import sys, impact_qp.core.controller, impact_qp.core.qp, impact_qp.core.config, '
            'impact_qp.core.robots, impact_qp.core.impact_model, sim_bridge.world; '
            'bad = [m for m in sys.modules if m.startswith(("rclpy", "rosidl", "std_msgs"))]; '
            'print(bad); sys.exit(1 if bad else 0)')
    proc = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_urdf_without_limits_names_the_joint_and_takes_the_override(tmp_path):
    """A URDF with effort="0" on every joint (a user's arm): the error names the joints and
    the parameter to set, and the override is applied before anything rejects the model."""
    import re

    from impact_qp.core.config import ControllerConfig
    from impact_qp.core.controller import ImpactController
    from impact_qp.core.errors import ConfigurationError
    from impact_qp.core.robots import prepared_urdf_text, resolve_robot
    text = prepared_urdf_text(resolve_robot('ur5'))
    path = tmp_path / 'arm.urdf'
    path.write_text(re.sub(r'effort="[^"]*"', 'effort="0"', text))
    with pytest.raises(ConfigurationError) as err:
        ImpactController(ControllerConfig(robot=str(path), contact_frame='tool0'))
    msg = str(err.value)
    assert 'no torque limit in the URDF' in msg and 'shoulder_pan_joint' in msg
    assert 'give torque_limit' in msg
    ctl = ImpactController(ControllerConfig(robot=str(path), contact_frame='tool0',
                                            torque_limit=[25.0] * 6))
    np.testing.assert_allclose(ctl.model.limits.tau_max, 25.0)
    out = ctl.step(0.0, [0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0], np.zeros(6))
    assert out.ok and np.all(np.abs(out.tau) <= 25.0 + 1e-9)


def test_relative_mesh_paths_resolve_from_the_urdf_folder(tmp_path, monkeypatch):
    """A user's URDF with meshes beside it (relative paths), run from another folder: the
    controller's collision model and the simulator both load it; a missing mesh is an error
    naming it."""
    import os
    import re
    import shutil

    from impact_qp.core.config import ControllerConfig
    from impact_qp.core.controller import ImpactController
    from impact_qp.core.robots import prepared_urdf_text, resolve_robot
    from sim_bridge.world import SimWorld, WorldConfig
    text = prepared_urdf_text(resolve_robot('ur5'))
    arm = tmp_path / 'arm'
    (arm / 'meshes').mkdir(parents=True)

    def local(match):
        src = match.group(2)
        dst = arm / 'meshes' / (str(abs(hash(src))) + os.path.splitext(src)[1])
        shutil.copyfile(src, dst)
        return f'{match.group(1)}meshes/{dst.name}"'
    text = re.sub(r'(<mesh\s+filename=")([^"]+)"', local, text)
    assert 'filename="meshes/' in text
    (arm / 'arm.urdf').write_text(text)
    elsewhere = tmp_path / 'elsewhere'
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    ctl = ImpactController(ControllerConfig(robot=str(arm / 'arm.urdf'), contact_frame='tool0'))
    assert ctl.link_geometry is not None and len(ctl.link_geometry.bodies) >= 5
    with SimWorld(WorldConfig(robot=str(arm / 'arm.urdf'), contact_frame='tool0')) as world:
        q, _ = world.state()
        assert len(q) == 6
    first = re.search(r'filename="(meshes/[^"]+)"', text).group(1)
    (arm / first).unlink()
    from impact_qp.core.errors import ImpactQPError
    with pytest.raises(ImpactQPError, match=f'mesh .{re.escape(first)}. not found'):
        ImpactController(ControllerConfig(robot=str(arm / 'arm.urdf'), contact_frame='tool0'))
