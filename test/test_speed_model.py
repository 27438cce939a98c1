# SPDX-License-Identifier: BSD-3-Clause
"""RobotModel.update in one computeAllTerms pass equals the separate calls it replaced.

The reference below is the update before it was reduced: computeAllTerms, every frame placed,
M⁻¹ by computeMinverse (a second pass over the tree), the frame quantities copied out; and
link clearance's joint Jacobians from their own computeJointJacobiansTimeVariation pass.
"""

import numpy as np
import pinocchio as pin
import pytest

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController
from impact_qp.core.robot_model import RobotModel

TOL = 1e-12
FIELDS = ('M', 'M_inv', 'N', 'g', 'p', 'R', 'J', 'J_ang', 'dJ_dq', 'dJ_ang_dq', 'v', 'omega')


def separate_calls(model: RobotModel, q, dq) -> dict:
    """Every term from its own Pinocchio call, as the update computed them before."""
    pm, data, fid = model.model, model.model.createData(), model.contact_frame_id
    pin.computeAllTerms(pm, data, q, dq)
    pin.updateFramePlacements(pm, data)
    lower = np.tril_indices(model.n, -1)
    M = data.M.copy()
    M[lower] = M.T[lower]
    M_inv = pin.computeMinverse(pm, data, q).copy()
    M_inv[lower] = M_inv.T[lower]
    J6 = pin.getFrameJacobian(pm, data, fid, pin.LOCAL_WORLD_ALIGNED)
    acc = pin.getFrameClassicalAcceleration(pm, data, fid, pin.LOCAL_WORLD_ALIGNED)
    vel = pin.getFrameVelocity(pm, data, fid, pin.LOCAL_WORLD_ALIGNED)
    oMf = data.oMf[fid]
    return {'M': M, 'M_inv': M_inv, 'N': data.nle.copy(), 'g': data.g.copy(),
            'p': oMf.translation.copy(), 'R': oMf.rotation.copy(), 'J': J6[:3].copy(),
            'J_ang': J6[3:].copy(), 'dJ_dq': acc.linear.copy(),
            'dJ_ang_dq': acc.angular.copy(), 'v': vel.linear.copy(),
            'omega': vel.angular.copy()}


def states(n, count=25, seed=3):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield rng.uniform(-2.5, 2.5, n), rng.uniform(-2.0, 2.0, n)


def relative_error(got, ref) -> float:
    return float(np.max(np.abs(got - ref))) / max(1.0, float(np.max(np.abs(ref))))


@pytest.mark.parametrize('robot', ['ur5', 'panda'])
def test_update_equals_the_separate_calls(robot):
    model = RobotModel.from_name(robot)
    worst = {}
    for q, dq in states(model.n):
        st = model.update(q, dq)
        ref = separate_calls(model, q, dq)
        for name in FIELDS:
            got = getattr(st, name)
            assert got.shape == ref[name].shape, name
            worst[name] = max(worst.get(name, 0.0), relative_error(got, ref[name]))
        assert np.array_equal(st.M, st.M.T) and np.array_equal(st.M_inv, st.M_inv.T)
    # Measured: M⁻¹ from the Cholesky factors differs from computeMinverse's by ≤ 1e-14
    # relative; the frame's velocity and acceleration, summed from the joint Jacobians in
    # frame_terms rather than from Pinocchio's body motions, by ≤ 2.2e-15; M, N, g, the
    # placement and the Jacobian are bit-equal.
    assert max(worst.values()) <= TOL, worst
    assert all(worst[name] == 0.0 for name in ('M', 'N', 'g', 'p', 'R', 'J', 'J_ang')), worst


def test_a_state_owns_its_arrays():
    """A kept state does not change with the next update (the controller keeps some)."""
    model = RobotModel.from_name('ur5')
    (q0, dq0), (q1, dq1) = list(states(model.n, 2))
    first = model.update(q0, dq0)
    kept = {name: getattr(first, name).copy() for name in FIELDS}
    model.update(q1, dq1)
    for name in FIELDS:
        assert np.array_equal(getattr(first, name), kept[name]), name


def test_link_clearance_reads_the_jacobians_of_the_update():
    """The joint Jacobians and their time variation computeAllTerms leaves in data are
    computeJointJacobiansTimeVariation's, bit for bit, so the support search skips that pass."""
    ctl = ImpactController(ControllerConfig(robot='ur5'))
    pm, data = ctl.model.model, ctl.model.data
    n = np.array([0.0, -1.0, 0.0])
    for q, dq in states(ctl.n, 10):
        ctl.model.update(q, dq)
        J, dJ = data.J.copy(), data.dJ.copy()
        got = ctl.link_geometry.support(pm, data, n, q, dq).copy()     # the next call reuses
        fresh = pm.createData()
        pin.computeJointJacobiansTimeVariation(pm, fresh, q, dq)
        assert np.array_equal(J, fresh.J) and np.array_equal(dJ, fresh.dJ)
        ref = ctl.link_geometry.support(pm, fresh, n, q, dq)
        for name in ('advance', 'rows', 'drift'):
            assert np.array_equal(getattr(got, name), getattr(ref, name)), name


@pytest.mark.parametrize('robot', ['ur5', 'panda'])
def test_link_clearance_places_the_joints_as_pinocchio_does(robot):
    """The joint placements of the support search, from q (link_geometry.joint_placements),
    against Pinocchio's forward kinematics; and the support points against those of the
    placements read from Pinocchio's data (the path of other joint types)."""
    ctl = ImpactController(ControllerConfig(robot=robot))
    geometry, pm, data = ctl.link_geometry, ctl.model.model, ctl.model.data
    worst = 0.0
    for q, dq in states(ctl.n, 20):
        ctl.model.update(q, dq)
        got = geometry.support(pm, data, ctl.normal, q, dq).copy()
        ref = np.array([data.oMi[j].homogeneous for j in geometry._joints])
        worst = max(worst, float(np.max(np.abs(geometry._placements - ref))))
        kinematics, geometry._kinematics = geometry._kinematics, None
        try:
            read = geometry.support(pm, data, ctl.normal, q, dq)
        finally:
            geometry._kinematics = kinematics
        for name in ('advance', 'rows', 'drift'):
            assert relative_error(getattr(got, name), getattr(read, name)) <= TOL, name
    # Measured: bit-equal on the UR5, 2.2e-16 on the Panda.
    assert kinematics is not None and worst <= 1e-14, worst
