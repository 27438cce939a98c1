# SPDX-License-Identifier: BSD-3-Clause
"""proxsuite's iterations on the controller's QPs: link clearance's rows cost none.

proxsuite's automatic dense backend takes its primal factorisation once the rows outnumber the
variables enough, which the UR5's link-clearance rows do (48 inequalities, 6 equalities, 16
variables); on these QPs that one takes 6 iterations where the primal-dual one takes 2-3,
whether the added rows bind or not. ProxQPSolver names the primal-dual one.
"""

import dataclasses

import numpy as np
import proxsuite

from impact_qp.core.config import ControllerConfig
from impact_qp.core.controller import ImpactController
from impact_qp.core.layout import INF
from impact_qp.core.qp import ProxQPSolver

DT = 0.005


def closed_loop(formulation, link_clearance, steps=300):
    """Iterations and problems of a closed loop on the controller's own q̈."""
    ctl = ImpactController(ControllerConfig(robot='ur5', formulation=formulation,
                                            link_clearance=link_clearance))
    problems = []
    solve = ctl.solver.solve

    def capture(prob):
        problems.append(prob.copy())
        return solve(prob)
    ctl.solver.solve = capture
    q, dq, iterations = ctl.model.neutral(), np.zeros(ctl.n), []
    for k in range(steps):
        out = ctl.step(k * DT, q, dq)
        assert out.ok, out.status
        iterations.append(out.iterations)
        dq = dq + out.ddq * DT
        q = q + dq * DT
    return ctl, np.array(iterations), problems


def test_the_solver_keeps_the_primal_dual_backend_with_link_clearance():
    ctl, _, problems = closed_loop('impact-aware', True, steps=2)
    # 6 n + N_c + 1 + 7 clearance rows, and the robust form's 3 n delay rows
    assert problems[0].C.shape == (66, 16)
    backend = proxsuite.proxqp.dense.DenseBackend
    assert ctl.solver._qp.which_dense_backend() == backend.PrimalDualLDLT
    # proxsuite's own choice for these dimensions (and from 48 rows on) is the primal one.
    for rows in (48, 66):
        assert proxsuite.proxqp.dense.QP(16, 6, rows).which_dense_backend() == \
            backend.PrimalLDLT


def test_link_clearance_rows_add_no_iterations():
    """The same loop with and without the clearance rows (bounded in every impact-aware step
    here, none binding; all ±INF in generic mode): the same iterations, step by step."""
    for formulation, typical in (('impact-aware', 1), ('generic', 3)):
        _, with_rows, _ = closed_loop(formulation, True)
        _, without, _ = closed_loop(formulation, False)
        np.testing.assert_array_equal(with_rows, without)
        # Measured: the robust default's impact-aware steps take 1 iteration once the arm
        # rides its impulsive-torque bound (2 in the paper's nominal form), 290 of 300 generic
        # ones 3 (the automatic backend took 6 at the median with the clearance rows, in both).
        assert np.median(with_rows) == typical, formulation


def test_inactive_rows_leave_the_solution_and_the_iterations_unchanged():
    """Seven zero rows with bounds ±INF appended to the generic QP without clearance."""
    ctl, _, problems = closed_loop('generic', False, steps=120)
    n_x, n_eq, n_in = ctl.solver.dims
    plain = ProxQPSolver(n_x, n_eq, n_in)
    padded = ProxQPSolver(n_x, n_eq, n_in + 7)
    for prob in problems:
        a = plain.solve(prob)
        wide = dataclasses.replace(prob, C=np.vstack([prob.C, np.zeros((7, 16))]),
                                   l=np.concatenate([prob.l, np.full(7, -INF)]),
                                   u=np.concatenate([prob.u, np.full(7, INF)]))
        b = padded.solve(wide)
        assert a.ok and b.ok
        assert a.iterations == b.iterations
        np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-9)
