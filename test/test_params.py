# SPDX-License-Identifier: BSD-3-Clause
"""Parameters that mean what they say (issue #16).

- A rejected atomic set changes nothing: neither what GetParameters answers nor what the
  controller core runs with (one case per parameter group), and the same for the bridge.
- Limits may only tighten the robot's: larger torque, velocity or position limits than the
  URDF's are rejected with the URDF value in the reason; task lists are bounded.
- Every declared parameter is answerable: GetParameters with every name of ListParameters in
  one request returns a value of the declared type for each, and a dump -> load round trip
  through a params file (as ``ros2 param dump`` writes it) gives the same values.
- Unknown names are loud: the nodes warn with the nearest valid name and ``impact_qp
  experiment`` exits 1 unless ``--allow-unknown``.

The nodes run in this process (real rclpy nodes, real parameter services over DDS), so the
core behind the parameters can be inspected directly.
"""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from ros_helpers import isolate_domain

isolate_domain()

import rclpy  # noqa: E402
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rcl_interfaces.srv import (DescribeParameters, GetParameters, ListParameters,  # noqa: E402
                                SetParametersAtomically)
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from impact_qp.core.config import CONTROLLER_PARAMS, ControllerConfig  # noqa: E402
from impact_qp.core.controller import ImpactController  # noqa: E402
from impact_qp.core.errors import ConfigurationError  # noqa: E402
from impact_qp.experiment import build_parameters  # noqa: E402
from impact_qp.nodes.controller import ControllerNode  # noqa: E402
from impact_qp.nodes.params import init_rclpy, node_entry  # noqa: E402
from sim_bridge.node import SimBridgeNode  # noqa: E402

URDF_TAU = [150.0, 150.0, 150.0, 28.0, 28.0, 28.0]          # UR5 effort limits [Nm]
URDF_DQ = [3.15, 3.15, 3.15, 3.2, 3.2, 3.2]                  # UR5 velocity limits [rad/s]
Q0 = [0.0, -1.9, 2.0, -0.1, 1.5707963, 0.0]

_TYPE = {'double': ParameterType.PARAMETER_DOUBLE, 'int': ParameterType.PARAMETER_INTEGER,
         'bool': ParameterType.PARAMETER_BOOL, 'string': ParameterType.PARAMETER_STRING,
         'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY,
         'string_array': ParameterType.PARAMETER_STRING_ARRAY}


class Session:
    """One rclpy context with a node under test and a client node calling its services."""

    def __init__(self, node_class, args=()):
        self.context = Context()
        assert init_rclpy(['test', '--ros-args', *args] if args else ['test'], 'test',
                          context=self.context)
        self.node = node_class(context=self.context)
        self.client_node = rclpy.create_node('params_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.client_node)

    def close(self):
        self.executor.shutdown()
        self.client_node.destroy_node()
        if isinstance(self.node, SimBridgeNode):
            self.node.world.close()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)

    def call(self, srv_type, service, request):
        client = self.client_node.create_client(
            srv_type, f'{self.node.get_fully_qualified_name()}/{service}')
        assert client.wait_for_service(10.0), service
        future = client.call_async(request)
        self.executor.spin_until_future_complete(future, timeout_sec=10.0)
        self.client_node.destroy_client(client)
        assert future.done(), f'{service} did not answer'
        return future.result()

    def set_atomically(self, values):
        msgs = [Parameter(name, value=value).to_parameter_msg() for name, value in
                values.items()]
        return self.call(SetParametersAtomically, 'set_parameters_atomically',
                         SetParametersAtomically.Request(parameters=msgs)).result

    def names(self):
        return list(self.call(ListParameters, 'list_parameters',
                              ListParameters.Request()).result.names)

    def get(self, names, one_request=True):
        """{name: (type, value)} answered by GetParameters for every name in one request.

        ``one_request=False``: one request per name, and (None, None) for a name that gets no
        answer (so the atomic tests check the core even where a name is unreadable).
        """
        if not one_request:
            out = {}
            for name in names:
                answer = self.call(GetParameters, 'get_parameters',
                                   GetParameters.Request(names=[name])).values
                out[name] = self.get([name])[name] if answer else (None, None)
            return out
        values = self.call(GetParameters, 'get_parameters',
                           GetParameters.Request(names=list(names))).values
        out = {}
        for name, value in zip(names, values):
            msg = type('P', (), {'name': name, 'value': value})()
            param = Parameter.from_parameter_msg(msg)
            v = param.value
            out[name] = (value.type, list(v) if isinstance(v, (list, tuple)) or
                         hasattr(v, 'tolist') else v)
        assert len(values) == len(names), (
            f'GetParameters answered {len(values)} of {len(names)} names')
        return out

    def types(self, names):
        descs = self.call(DescribeParameters, 'describe_parameters',
                          DescribeParameters.Request(names=list(names))).descriptors
        return {name: d.type for name, d in zip(names, descs)}


# The module's nodes live in a namespace of their own, so the nodes a test starts (in the root
# namespace, one at a time) never share a service name with them.
FIXTURE_NS = ['-r', '__ns:=/fixture']


@pytest.fixture(scope='module')
def controller():
    session = Session(ControllerNode, FIXTURE_NS)
    try:
        yield session
    finally:
        session.close()


@pytest.fixture(scope='module')
def bridge():
    session = Session(SimBridgeNode, FIXTURE_NS)
    try:
        yield session
    finally:
        session.close()


def _core_snapshot(node):
    """What the running core uses: config values, limits, impact model, solver, status."""
    core = node.core
    step = core.step(0.0, Q0, [0.0] * 6, [0.0, 0.0, 0.0])
    status = node._status_constant_dict()
    return {
        'config': core.config.as_dict(),
        'tau_max': core.model.limits.tau_max.tolist(),
        'dq_max': core.model.limits.dq_max.tolist(),
        'q_min': core.model.limits.q_min.tolist(),
        'q_max': core.model.limits.q_max.tolist(),
        'dtau_max': core.dtau_max.tolist(),
        'normal': core.normal.tolist(),
        'restitution_max': core.impact_parameters().restitution_max,
        'jump_model': core.impact_parameters().jump_model,
        'solver': (core.solver.max_iter, core.solver.max_iter_in, core.solver.eps_abs),
        'status': {k: status[k] for k in ('formulation', 'f_desired', 'tau_limit',
                                          'dtau_bound', 'wall_normal')},
        'step_formulation': step.formulation,
    }


# (group, valid changes, the invalid one, text its reason must contain)
ATOMIC_CASES = [
    ('limits', {'velocity_limit': [3.0] * 6, 'position_limit_upper': [3.0] * 6},
     {'torque_limit': [1e9] * 6}, '150'),
    ('task_lists', {'approach_tasks': ['orientation', 'plane', 'posture']},
     {'contact_tasks': ['force', 'admittance', 'force']}, "['force']"),
    ('force_admittance_gains', {'desired_force': 60.0, 'admittance_kf': 0.0002,
                                'w_admittance': 10.0},
     {'torque_limit': [100.0] * 5}, '6 values'),
    ('formulation_impact_model', {'formulation': 'generic', 'restitution_max': 0.5,
                                  'jump_model': 'sticking', 'wall_normal': [0.0, -1.0, 0.0]},
     {'velocity_limit': [1.0, 2.0, 3.0]}, 'velocity_limit'),
    ('solver_settings', {'solver_max_iter': 50, 'solver_max_iter_in': 30,
                         'solver_eps_abs': 1e-6},
     {'impulsive_torque_max': [1.0, 2.0]}, 'impulsive_torque_max'),
]


@pytest.mark.parametrize('group,valid,invalid,reason', ATOMIC_CASES,
                         ids=[c[0] for c in ATOMIC_CASES])
def test_rejected_atomic_set_changes_nothing(controller, group, valid, invalid, reason):
    names = list(valid) + list(invalid)
    before_params = controller.get(names, one_request=False)
    before_core = _core_snapshot(controller.node)
    result = controller.set_atomically(dict(valid, **invalid))
    assert not result.successful, f'{group}: the mixed set was accepted'
    after_params = controller.get(names, one_request=False)
    assert after_params == before_params, (
        f'{group}: GetParameters changed: {before_params} -> {after_params}')
    after_core = _core_snapshot(controller.node)
    changed = {k: (before_core[k], after_core[k]) for k in before_core
               if before_core[k] != after_core[k]}
    if 'config' in changed:
        a, b = changed.pop('config')
        changed['config'] = {k: (a[k], b[k]) for k in a if a[k] != b[k]}
    assert not changed, f'{group}: the core changed on a rejected set: {changed}'
    assert reason in result.reason, result.reason


def test_accepted_atomic_set_reaches_the_core(controller):
    values = {'desired_force': 61.0, 'torque_limit': [100.0, 100.0, 100.0, 20.0, 20.0, 20.0],
              'formulation': 'generic', 'solver_max_iter': 40}
    assert controller.set_atomically(values).successful
    try:
        snap = _core_snapshot(controller.node)
        assert snap['status']['f_desired'] == 61.0
        assert snap['tau_max'] == values['torque_limit']
        assert snap['status']['tau_limit'] == values['torque_limit']
        assert snap['step_formulation'] == 'generic'
        assert snap['solver'][0] == 40
    finally:
        assert controller.set_atomically({'desired_force': 57.0, 'torque_limit': [],
                                          'formulation': 'impact-aware',
                                          'solver_max_iter': 20}).successful
    assert controller.node.core.model.limits.tau_max.tolist() == URDF_TAU


@pytest.mark.parametrize('name,value,urdf_text', [
    ('torque_limit', [1e9] * 6, '150 Nm'),
    ('torque_limit', [150.0, 150.0, 150.0, 28.0, 28.0, 29.0], '28 Nm'),
    ('velocity_limit', [4.0] * 6, '3.15 rad/s'),
    ('position_limit_lower', [-7.0] * 6, '-6.28319 rad'),
    ('position_limit_upper', [6.0, 6.0, 3.5, 6.0, 6.0, 6.0], '3.14159 rad'),
])
def test_limits_cannot_be_loosened_past_the_urdf(controller, name, value, urdf_text):
    tau_before = controller.node.core.model.limits.tau_max.tolist()
    result = controller.set_atomically({name: value})
    assert not result.successful, f'{name} = {value} accepted'
    assert urdf_text in result.reason and name in result.reason, result.reason
    assert controller.get([name])[name][1] == []
    assert controller.node.core.model.limits.tau_max.tolist() == tau_before == URDF_TAU


def test_tighter_limits_are_accepted_and_applied(controller):
    tight = {'torque_limit': [120.0, 120.0, 120.0, 20.0, 20.0, 20.0],
             'velocity_limit': [3.0] * 6, 'position_limit_lower': [-3.0] * 6,
             'position_limit_upper': [3.0] * 6}
    assert controller.set_atomically(tight).successful
    try:
        lim = controller.node.core.model.limits
        assert lim.tau_max.tolist() == tight['torque_limit']
        assert lim.dq_max.tolist() == tight['velocity_limit']
        assert lim.q_min.tolist() == tight['position_limit_lower']
        assert lim.q_max.tolist() == tight['position_limit_upper']
        out = controller.node.core.step(0.0, Q0, [0.0] * 6, [0.0, 0.0, 0.0])
        assert np.all(np.abs(out.tau) <= np.array(tight['torque_limit']) + 1e-9), out.tau
    finally:
        assert controller.set_atomically({k: [] for k in tight}).successful
    assert controller.node.core.model.limits.tau_max.tolist() == URDF_TAU


def test_a_joint_without_urdf_limit_accepts_any_positive_override():
    core = ImpactController(ControllerConfig())
    effort = np.array(core.model.model.effortLimit)
    effort[0] = 0.0                                   # as a URDF without an effort attribute
    core.model.model.effortLimit = effort
    core.configure(torque_limit=[1000.0, 150.0, 150.0, 28.0, 28.0, 28.0])
    assert core.model.limits.tau_max[0] == 1000.0
    with pytest.raises(ConfigurationError, match='URDF limit 150 Nm'):
        core.configure(torque_limit=[1000.0, 151.0, 150.0, 28.0, 28.0, 28.0])


@pytest.mark.parametrize('value,text', [
    (['plane'] * 100000, 'at most 16'),
    (['orientation', 'plane', 'orientation'], "['orientation'] listed more than once"),
    (['orientation', 'plain'], 'valid: orientation, plane'),
])
def test_task_lists_are_bounded_unique_and_known(controller, value, text):
    t0 = time.perf_counter()
    result = controller.set_atomically({'approach_tasks': value})
    elapsed = time.perf_counter() - t0
    assert not result.successful and text in result.reason, result.reason
    assert controller.get(['approach_tasks'])['approach_tasks'][1] == \
        ['orientation', 'plane', 'max_normal_velocity', 'posture']
    assert elapsed < 5.0, f'rejecting took {elapsed:.2f} s'


def test_bridge_effort_limits_capped_at_the_urdf():
    from sim_bridge.world import SimWorld, WorldConfig
    with pytest.raises(ConfigurationError, match=r'torque_limit\[0\].*URDF limit 150 Nm'):
        SimWorld(WorldConfig(torque_limit=[1e3] * 6))
    world = SimWorld(WorldConfig(torque_limit=[100.0, 100.0, 100.0, 20.0, 20.0, 20.0]))
    try:
        assert world.effort_limits.tolist() == [100.0, 100.0, 100.0, 20.0, 20.0, 20.0]
    finally:
        world.close()


def test_bridge_rejected_atomic_set_changes_nothing(bridge):
    names = ['restitution', 'friction', 'wall_distance_min', 'wall_distance_max']
    before = bridge.get(names)
    world_before = (bridge.node.world.config.restitution, bridge.node.world.config.friction)
    p_before = {n: bridge.node._p[n] for n in names}
    result = bridge.set_atomically({'restitution': 0.3, 'friction': 0.2,
                                    'wall_distance_min': 0.5})
    assert not result.successful and 'wall_distance_min' in result.reason, result.reason
    assert bridge.get(names) == before
    assert {n: bridge.node._p[n] for n in names} == p_before
    assert (bridge.node.world.config.restitution,
            bridge.node.world.config.friction) == world_before == (0.8, 0.7)


# ------------------------------------------------------------------ every parameter readable
def _all_values(session, specs):
    names = session.names()
    values = session.get(names)
    types = session.types(names)
    wrong = {n: (types[n], values[n][0]) for n in names if values[n][0] != types[n]}
    assert not wrong, f'values not of the declared type (declared, answered): {wrong}'
    unset = [n for n in names if values[n][0] == ParameterType.PARAMETER_NOT_SET]
    assert not unset, f'unset parameters: {unset}'
    for spec in specs:
        assert spec.name in values, spec.name
        assert values[spec.name][0] == _TYPE[spec.kind], spec.name
    return names, values


def _dump(node_name, values, path):
    """The params YAML ``ros2 param dump`` writes: /node: ros__parameters: {name: value}."""
    path.write_text(yaml.safe_dump(
        {'/' + node_name: {'ros__parameters': {n: v for n, (_, v) in values.items()}}},
        sort_keys=True))
    return path


@pytest.mark.parametrize('which', ['controller', 'bridge'])
def test_every_parameter_readable_and_dump_load_round_trips(which, tmp_path):
    from sim_bridge.params import bridge_param_specs
    node_class = ControllerNode if which == 'controller' else SimBridgeNode
    specs = CONTROLLER_PARAMS if which == 'controller' else bridge_param_specs()
    # Start from non-default values (scalars and arrays, read-only ones included) so the
    # loaded node can only match by reading them from the dump.
    args = {'controller': ['-p', 'desired_force:=61.5', '-p', 'contact_tasks:=[force]', '-p',
                           'torque_limit:=[100.0, 100.0, 100.0, 20.0, 20.0, 20.0]', '-p',
                           'contact_offset:=[0.0, 0.0, 0.01]', '-p', 'solver_max_iter:=33'],
            'bridge': ['-p', 'restitution:=0.55', '-p', 'seed:=7', '-p',
                       'torque_limit:=[100.0, 100.0, 100.0, 20.0, 20.0, 20.0]']}[which]
    session = Session(node_class, args)
    node_name = session.node.get_name()
    try:
        names, values = _all_values(session, specs)
    finally:
        session.close()
    assert len(names) == len(specs) + 2             # + use_sim_time, type description service
    dumped = _dump(node_name, values, tmp_path / 'dump.yaml')
    loaded = Session(node_class, ['--params-file', str(dumped)])
    try:
        again = loaded.get(names)
    finally:
        loaded.close()
    differ = {n: (values[n], again[n]) for n in names if values[n] != again[n]}
    assert not differ, f'dump -> load changed: {differ}'
    changed = {'controller': ('desired_force', 'contact_tasks', 'torque_limit',
                              'contact_offset', 'solver_max_iter'),
               'bridge': ('restitution', 'seed', 'torque_limit')}[which]
    defaults = {s.name: s.default for s in specs}
    assert all(again[n][1] != defaults[n] for n in changed), {n: again[n] for n in changed}


# ------------------------------------------------------------------ unknown names are loud
def test_nodes_warn_about_unknown_names_with_the_nearest_valid_one(tmp_path):
    params = tmp_path / 'typo.yaml'
    params.write_text('impact_qp_controler:\n  ros__parameters:\n    desired_force: 80.0\n'
                      '/**:\n  ros__parameters:\n    desird_force: 80.0\n')
    session = Session(ControllerNode, ['--params-file', str(params), '-p',
                                       'restitution_mx:=0.5'])
    try:
        warned = session.node.unknown_parameters
        assert session.node.core.config.desired_force == 57.0
    finally:
        session.close()
    text = '\n'.join(warned)
    assert "'desird_force' ignored (did you mean 'desired_force'?)" in text, text
    assert "'restitution_mx' ignored (did you mean 'restitution_max'?)" in text, text
    assert "node key 'impact_qp_controler'" in text, text
    assert "did you mean 'impact_qp_controller'?" in text, text
    assert len(warned) == 3, warned


def test_bridge_warns_about_unknown_names():
    session = Session(SimBridgeNode, ['-p', 'restitusion:=0.5'])
    try:
        warned = session.node.unknown_parameters
    finally:
        session.close()
    assert warned == ["unknown parameter 'restitusion' ignored (did you mean 'restitution'?)"]


def _experiment(out, *args):
    return subprocess.run([sys.executable, '-m', 'impact_qp.cli', 'experiment', '--scenario',
                           'feasibility', '--out', str(out), '--duration', '0.05',
                           '--no-record', '--quiet', '--timeout', '60', *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize('kind', ['params_file_name', 'params_file_node_key', 'p', 'b'])
def test_experiment_rejects_unknown_names(kind, tmp_path):
    params = tmp_path / 'user.yaml'
    if kind == 'params_file_name':
        params.write_text('impact_qp_controller:\n  ros__parameters:\n    desird_force: 80.0\n')
        args, expected = ['--params-file', str(params)], "did you mean 'desired_force'?"
    elif kind == 'params_file_node_key':
        params.write_text('impact_qp_controler:\n  ros__parameters:\n    desired_force: 80.0\n')
        args, expected = ['--params-file', str(params)], "did you mean 'impact_qp_controller'?"
    elif kind == 'p':
        args, expected = ['-p', 'desird_force:=80.0'], "did you mean 'desired_force'?"
    else:
        args, expected = ['-b', 'frictoin:=0.5'], "did you mean 'friction'?"
    proc = _experiment(tmp_path / 'out', *args)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], proc.stderr
    assert '--allow-unknown' in lines[0] and 'Traceback' not in proc.stderr


def test_allow_unknown_passes_the_names_on(tmp_path):
    with pytest.raises(ConfigurationError, match="did you mean 'desired_force'"):
        build_parameters('feasibility', 'impact-aware', controller={'desird_force': 80.0})
    params = build_parameters('feasibility', 'impact-aware', controller={'desird_force': 80.0},
                              allow_unknown=True)
    assert params['impact_qp_controller']['desird_force'] == 80.0
    # Every name the scenario files and the runner itself set is known.
    for scenario in ('feasibility', 'stabilization', 'max-impulse'):
        build_parameters(scenario, 'generic')


def test_node_entry_routes_stops_to_the_node_and_restores_the_handlers_whatever_ends_it():
    """The three nodes' mains share node_entry: SIGINT/SIGTERM set the node's stop flag and
    count from before rclpy.init to the end of main; then rclpy is down and the handlers are
    back, after bad arguments (exit 2, nothing run) and after an exception alike."""
    stop = {'requested': True, 'signals': 5}      # a previous run's: reset at the call
    seen = []

    @node_entry('test', stop)
    def main(argv=None):
        seen.append((dict(stop), rclpy.ok()))
        for sig in (signal.SIGINT, signal.SIGTERM):
            os.kill(os.getpid(), sig)
        time.sleep(0.05)
        seen.append((dict(stop), rclpy.ok()))   # a stop is the node's to act on, not rclpy's
        raise RuntimeError('the node failed')

    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    assert main(['test', '--ros-args', '-p']) == 2 and seen == []
    assert {sig: signal.getsignal(sig) for sig in before} == before
    with pytest.raises(RuntimeError, match='the node failed'):
        main(['test'])
    assert seen == [({'requested': False, 'signals': 0}, True),
                    ({'requested': True, 'signals': 2}, True)]
    assert not rclpy.ok()
    assert {sig: signal.getsignal(sig) for sig in before} == before
