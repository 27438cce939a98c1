# SPDX-License-Identifier: BSD-3-Clause
"""TSID's step on the same arm, the peer of bench/bench_controller.py (its own process and env).

TSID (the Pinocchio team's task-space inverse dynamics, C++) needs the Pinocchio its bindings
were built with, so this runs in the environment of bench/make_tsid_env.sh, never imports
impact_qp and talks to the bench over stdin/stdout, one line each way:
``run N`` runs N more steps of the closed loop and answers one JSON line
``{"step": [...], "data": [...], "solve": [...], "failed": k}`` (seconds per step: the whole
step, ``computeProblemData``, the solve); ``quit`` ends it. ``--check`` builds the problem,
runs 20 steps and prints one line.

The problem, TSID's own reading of the arm's task-space control: an SE3 equality task on the
tool frame, a joint posture task, joint position/velocity/acceleration bounds
(TaskJointPosVelAccBounds) and the actuation bounds (TaskActuationBounds), solved by
SolverHQuadProgFast (eiquadprog). The state follows the solution's q̈ (a closed loop), and the
tool's target moves back and forth by 0.1 m every 400 steps, as the bench's own loop restarts.
"""

import argparse
import json
import sys
import time
from importlib.metadata import version

import numpy as np
import pinocchio as pin

try:
    import tsid
    tsid.RobotWrapper
except AttributeError:         # tsid 1.7.1's wheel nests the package: tsid/tsid_pywrap
    from tsid import tsid_pywrap as tsid

EPISODE = 400        # steps between two target switches


class Peer:
    """TSID's formulation, tasks, trajectories and solver; the Python objects are kept alive
    here (the formulation does not own its tasks)."""

    def __init__(self, urdf: str, frame: str, q0: np.ndarray, dt: float,
                 ddq_max: float) -> None:
        model = pin.buildModelFromUrdf(urdf)
        # A fixed base (the two-argument form takes the model as floating: na = 0).
        self.robot = tsid.RobotWrapper(model, tsid.FIXED_BASE_SYSTEM, False)
        self.dt = dt
        self.q0 = np.asarray(q0, dtype=float)
        self.q, self.v = self.q0.copy(), np.zeros(model.nv)
        self.t = 0.0
        self.k = 0
        self.form = tsid.InverseDynamicsFormulationAccForce('tsid', self.robot, False)
        self.form.computeProblemData(0.0, self.q, self.v)
        data = self.form.data()

        self.ee = tsid.TaskSE3Equality('task-ee', self.robot, frame)
        self.ee.setKp(100.0 * np.ones(6))
        self.ee.setKd(20.0 * np.ones(6))
        self.form.addMotionTask(self.ee, 1.0, 1, 0.0)
        self.posture = tsid.TaskJointPosture('task-posture', self.robot)
        self.posture.setKp(10.0 * np.ones(model.nv))
        self.posture.setKd(2.0 * np.sqrt(10.0) * np.ones(model.nv))
        self.form.addMotionTask(self.posture, 1e-3, 1, 0.0)

        self.bounds = tsid.TaskJointPosVelAccBounds('task-joint-bounds', self.robot, dt, False)
        self.bounds.setPositionBounds(model.lowerPositionLimit, model.upperPositionLimit)
        self.bounds.setVelocityBounds(model.velocityLimit)
        self.bounds.setAccelerationBounds(ddq_max * np.ones(model.nv))
        self.form.addMotionTask(self.bounds, 1.0, 0, 0.0)
        self.actuation = tsid.TaskActuationBounds('task-actuation-bounds', self.robot)
        self.actuation.setBounds(-model.effortLimit, model.effortLimit)
        self.form.addActuationTask(self.actuation, 1.0, 0, 0.0)

        self.home = self.robot.framePosition(data, model.getFrameId(frame))
        self.posture_traj = tsid.TrajectoryEuclidianConstant('traj-posture', self.q0)
        self.posture.setReference(self.posture_traj.computeNext())
        self.offsets = (np.array([0.1, 0.0, -0.1]), np.array([-0.1, 0.1, 0.0]))
        self._target(0)

        self.solver = tsid.SolverHQuadProgFast('eiquadprog-fast')
        self.solver.resize(self.form.nVar, self.form.nEq, self.form.nIn)

    def _target(self, episode: int) -> None:
        target = self.home.copy()
        target.translation = self.home.translation + self.offsets[episode % 2]
        self.ee_traj = tsid.TrajectorySE3Constant('traj-ee', target)
        self.ee.setReference(self.ee_traj.computeNext())

    def run(self, steps: int) -> dict:
        """``steps`` closed-loop steps; per-step times [s] and the count of failed solves."""
        out = {'step': [], 'data': [], 'solve': [], 'failed': 0}
        clock = time.perf_counter
        form, solver = self.form, self.solver
        for _ in range(steps):
            t0 = clock()
            hqp = form.computeProblemData(self.t, self.q, self.v)
            t1 = clock()
            sol = solver.solve(hqp)
            t2 = clock()
            tau = form.getActuatorForces(sol)
            dv = form.getAccelerations(sol)
            t3 = clock()
            out['step'].append(t3 - t0)
            out['data'].append(t1 - t0)
            out['solve'].append(t2 - t1)
            if sol.status != 0 or not np.all(np.isfinite(tau)):
                out['failed'] += 1
                dv = np.zeros_like(self.v)
            self.v = self.v + dv * self.dt
            self.q = pin.integrate(self.robot.model(), self.q, self.v * self.dt)
            self.t += self.dt
            self.k += 1
            if self.k % EPISODE == 0:
                self.q, self.v = self.q0.copy(), np.zeros_like(self.v)
                self._target(self.k // EPISODE)
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--urdf', help='URDF of the arm (default: example-robot-data UR5)')
    parser.add_argument('--frame', default='tool0')
    parser.add_argument('--q0', default='', help='start configuration, comma-separated')
    parser.add_argument('--dt', type=float, default=0.005)
    parser.add_argument('--ddq-max', type=float, default=20.0, help='|q̈| bound [rad/s²]')
    parser.add_argument('--check', action='store_true')
    args = parser.parse_args()
    urdf = args.urdf
    if urdf is None:
        import glob
        found = glob.glob(sys.prefix + '/lib/python3*/site-packages/cmeel.prefix/share/'
                          'example-robot-data/robots/ur_description/urdf/ur5_robot.urdf')
        if not found:
            sys.exit('tsid_peer.py: give --urdf (example-robot-data is not in this env)')
        urdf = found[0]
    nq = pin.buildModelFromUrdf(urdf).nq
    q0 = (np.array([float(v) for v in args.q0.split(',')]) if args.q0
          else np.array([0.0, -1.0, 1.5, -0.5, 0.0, 0.0])[:nq])
    peer = Peer(urdf, args.frame, q0, args.dt, args.ddq_max)
    if args.check:
        res = peer.run(20)
        print(f'tsid peer ok: tsid {version("tsid")} on pin {pin.__version__}, '
              f'{peer.form.nVar} variables, {peer.form.nEq} equalities, '
              f'{peer.form.nIn} inequalities, {res["failed"]} of 20 steps failed')
        return
    print(json.dumps({'ready': True, 'tsid': version('tsid'), 'pin': pin.__version__,
                      'n_var': peer.form.nVar,
                      'n_eq': peer.form.nEq, 'n_in': peer.form.nIn}), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == 'quit':
            break
        if cmd[0] == 'run':
            print(json.dumps(peer.run(int(cmd[1]))), flush=True)


if __name__ == '__main__':
    main()
