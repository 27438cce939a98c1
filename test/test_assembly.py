# SPDX-License-Identifier: BSD-3-Clause
"""The in-place assembly (QPAssembly, support points, clearance rows) against the reference.

A closed loop with the simulator (bumpless start, impact, contact phase, link clearance, a live
reconfigure, a switch to the generic QP and back, the paper's printed (16)-(17) for a while)
checks every step: the support points against a per-body computation in the joint frames, the
clearance rows written in place against the allocating form, and H, g, A, b, C, l, u of
QPAssembly.assemble against assemble_problem, which builds the same QP from scratch. Then the
compiled step against its own source run as Python (NUMBA_DISABLE_JIT=1, in a subprocess): the
same inputs give the same QPs and commands.
"""

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
from test_closed_loop import scenario_config

from impact_qp.core import controller as controller_module
from impact_qp.core import qp as qp_module
from impact_qp.core.controller import ImpactController
from impact_qp.core.layout import INF

TOL = 1e-12
ROOT = Path(__file__).resolve().parent.parent
RECORDED = tuple('HgAbClu') + ('tau', 'ddq')


def close(name, got, ref, checked):
    """|got − ref| ≤ TOL relative to the largest finite |ref|, and the same ±inf pattern."""
    got, ref = np.asarray(got, dtype=float), np.asarray(ref, dtype=float)
    assert got.shape == ref.shape, (name, got.shape, ref.shape)
    inf = np.abs(ref) >= 0.5 * INF
    assert np.array_equal(inf, np.abs(got) >= 0.5 * INF), name
    assert np.array_equal(np.sign(ref[inf]), np.sign(got[inf])), name
    finite = ~inf
    if finite.any():
        scale = max(1.0, float(np.max(np.abs(ref[finite]))))
        err = float(np.max(np.abs(got[finite] - ref[finite]))) / scale
        assert err <= TOL, (name, err)
        checked[name] = max(checked.get(name, 0.0), err)


def reference_support(geometry, model, data, n, q, dq):
    """Support points per body, in each joint's frame from Pinocchio's local motions."""
    pin.computeAllTerms(model, data, q, dq)
    d = -np.asarray(n, dtype=float)
    adv, rows, drift = [], [], []
    for body in geometry.bodies:
        oMi = data.oMi[body.joint]
        local = oMi.rotation.T @ d
        reach = body.points @ local + body.radius
        k = int(np.argmax(reach))
        p = body.points[k]
        adv.append(float(oMi.translation @ d + reach[k]))
        v, a = data.v[body.joint], data.a[body.joint]
        acc = a.linear + np.cross(a.angular, p) + np.cross(
            v.angular, v.linear + np.cross(v.angular, p))
        drift.append(float(acc @ local))
        J = pin.getJointJacobian(model, data, body.joint, pin.LOCAL_WORLD_ALIGNED)
        r = oMi.rotation @ p                       # point from the joint origin, world axes
        rows.append(d @ J[:3] + np.cross(r, d) @ J[3:])
    return np.array(adv), np.array(rows), np.array(drift)


def test_in_place_assembly_matches_the_reference_in_a_closed_loop(monkeypatch):
    from sim_bridge.world import SimWorld, WorldConfig
    cfg = scenario_config('stabilization.yaml')
    world = SimWorld(WorldConfig(robot=cfg.robot, wall_normal=tuple(cfg.wall_normal),
                                 physics_rate_hz=1000.0, seed=1))
    ctl = ImpactController(cfg)
    ctl.start_bumpless(np.zeros(ctl.n))
    checked, calls = {}, {'assemble': 0, 'support': 0, 'rows': 0}
    geometry = ctl.link_geometry
    support = geometry.support

    def checked_support(model, data, n, q, dq):
        out = support(model, data, n, q, dq)
        adv, rows, drift = reference_support(geometry, model, data, n, q, dq)
        close('support advance', out.advance, adv, checked)
        close('support rows', out.rows, rows, checked)
        close('support drift', out.drift, drift, checked)
        calls['support'] += 1
        return out

    damper = controller_module.link_clearance_velocity_damper

    def checked_damper(*args, **kwargs):
        ref = damper(*args, **{**kwargs, 'out': None})
        out = damper(*args, **kwargs)
        for name in ('C', 'lb', 'ub'):
            close('clearance ' + name, getattr(out, name), getattr(ref, name), checked)
        calls['rows'] += 1
        return out

    assembly = ctl._assembly
    assemble = assembly.assemble

    def compare(args, kwargs):
        prob = assemble(*args, **kwargs)
        clearance = kwargs['clearance']
        ref_rows = type(clearance)(clearance.name, clearance.C.copy(), clearance.lb.copy(),
                                   clearance.ub.copy())
        ref = qp_module.assemble_problem(*args, **{**kwargs, 'clearance': ref_rows})
        for name in 'HgAbClu':
            close(name, getattr(prob, name), getattr(ref, name), checked)
        assert [r.name for r in prob.inequalities] == [r.name for r in ref.inequalities]
        starts = np.cumsum([0] + [r.C.shape[0] for r in ref.inequalities[:-1]])
        assert np.array_equal(prob.group_starts, starts)
        return prob

    def checked_assemble(*args, **kwargs):
        calls['assemble'] += 1
        if calls['assemble'] % 7 == 0:        # the separation gate's row on and off again
            compare(args, {**kwargs, 'separating': not kwargs.get('separating', False)})
        return compare(args, kwargs)

    monkeypatch.setattr(geometry, 'support', checked_support)
    monkeypatch.setattr(controller_module, 'link_clearance_velocity_damper', checked_damper)
    monkeypatch.setattr(assembly, 'assemble', checked_assemble)
    phases, formulations = set(), set()
    try:
        for k in range(STEPS):
            reconfigure(ctl, k)
            q, dq = world.state()
            force, _ = world.contact_wrench()
            out = ctl.step(world.time, q, dq, force)
            phases.add(out.phase)
            formulations.add(out.formulation)
            world.step(out.tau, 5)
    finally:
        world.close()
    print({k: f'{v:.1e}' for k, v in checked.items()}, calls, ctl.counters)
    assert phases == {'approach', 'contact'} and formulations == {'generic', 'impact-aware'}
    assert ctl.counters['ramp_steps'] > 100 and ctl.counters['qp_failures'] == 0
    assert calls['assemble'] >= 460 and calls['support'] >= 400 and calls['rows'] >= 400
    assert set('HgAbClu') <= set(checked) and 'support rows' in checked


# The robust default touches the wall at k ≈ 255 (0.115 m/s after the bound tightens): the
# formulation changes once the arm presses on it.
STEPS = 460


def reconfigure(ctl, k):
    """The live changes of the closed loops here, at step k."""
    if k == 120:      # live reconfigure: weights, gains, the impact model, its bounds
        ctl.configure(w_posture=0.02, kp_plane=80.0, restitution_max=0.7,
                      impulsive_torque_max=[150.0], desired_force=30.0)
    if k == 300:
        ctl.configure(formulation='generic')
    if k == 330:
        ctl.configure(formulation='impact-aware', literal_eq16_17=True)
    if k == 360:
        ctl.configure(literal_eq16_17=False)
    if k == 400:
        ctl.configure(robust=False)


def recording_controller(solutions=None):
    """A controller of the closed loop whose QPs, solutions, torques and accelerations are
    recorded. With ``solutions`` (those of a recorded run, in order) each solve's x is
    replaced by the recorded one: proxsuite's last bits vary from run to run (its vectorised
    loops depend on the arrays' alignment), and the replay follows the recorded run's path."""
    ctl = ImpactController(scenario_config('stabilization.yaml'))
    ctl.start_bumpless(np.zeros(ctl.n))
    record = {name: [] for name in RECORDED + ('x',)}
    assemble, solve = ctl._assembly.assemble, ctl.solver.solve

    def recorded(*args, **kwargs):
        prob = assemble(*args, **kwargs)
        for name in 'HgAbClu':
            record[name].append(getattr(prob, name).copy())
        return prob

    def solved(prob):
        res = solve(prob)
        if solutions is not None and res.ok:
            res = dataclasses.replace(res, x=solutions[len(record['x'])].copy())
        record['x'].append(res.x if res.ok else np.full(prob.H.shape[0], np.nan))
        return res
    ctl._assembly.assemble = recorded
    ctl.solver.solve = solved
    return ctl, record


def step_recorded(ctl, record, k, t, q, dq, force):
    reconfigure(ctl, k)
    out = ctl.step(t, q, dq, force)
    record['tau'].append(np.array(out.tau))
    record['ddq'].append(np.array(out.ddq))
    return out


def replay(inputs, output):
    """The controller on the recorded inputs (t, q, q̇, f per step of ``inputs``, an .npz);
    its record into ``output``."""
    data = np.load(inputs)
    ctl, record = recording_controller(data['x'])
    for k in range(len(data['t'])):
        step_recorded(ctl, record, k, float(data['t'][k]), data['q'][k], data['dq'][k],
                      data['f'][k])
    np.savez(output, **{name: np.array(v) for name, v in record.items()})


def test_the_compiled_step_equals_its_source_run_as_python(tmp_path):
    """The closed loop with the kernels compiled, then its inputs and solutions replayed with
    NUMBA_DISABLE_JIT=1 (the same functions as plain Python): every QP, torque and
    acceleration agrees to 1e-12 (measured: bit-equal)."""
    from sim_bridge.world import SimWorld, WorldConfig
    from impact_qp.core import jit
    assert jit.COMPILED
    cfg = scenario_config('stabilization.yaml')
    world = SimWorld(WorldConfig(robot=cfg.robot, wall_normal=tuple(cfg.wall_normal),
                                 physics_rate_hz=1000.0, seed=1))
    ctl, record = recording_controller()
    inputs = {'t': [], 'q': [], 'dq': [], 'f': []}
    formulations = set()
    try:
        for k in range(STEPS):
            q, dq = world.state()
            force, _ = world.contact_wrench()
            for name, value in zip(inputs, (world.time, q, dq, force)):
                inputs[name].append(np.array(value, dtype=float))
            out = step_recorded(ctl, record, k, world.time, q, dq, force)
            formulations.add(out.formulation)
            world.step(out.tau, 5)
    finally:
        world.close()
    assert formulations == {'generic', 'impact-aware'} and ctl.counters['qp_failures'] == 0
    np.savez(tmp_path / 'inputs.npz', x=np.array(record['x']),
             **{k: np.array(v) for k, v in inputs.items()})
    env = dict(os.environ, NUMBA_DISABLE_JIT='1',
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT),
                                                        os.environ.get('PYTHONPATH')])))
    code = (f'import sys; sys.path.insert(0, {str(ROOT / "test")!r}); '
            f'from impact_qp.core import jit; assert not jit.COMPILED; '
            f'from test_assembly import replay; '
            f'replay({str(tmp_path / "inputs.npz")!r}, {str(tmp_path / "python.npz")!r})')
    subprocess.run([sys.executable, '-c', code], env=env, check=True, timeout=900)
    python = np.load(tmp_path / 'python.npz')
    checked = {}
    for name in RECORDED:
        assert python[name].shape == np.array(record[name]).shape, name
        for got, ref in zip(record[name], python[name]):
            close(name, got, ref, checked)
    print({k: f'{v:.1e}' for k, v in checked.items()}, len(record['H']), 'QPs')
