# SPDX-License-Identifier: BSD-3-Clause
"""``impact_qp experiment``: bridge, controller and recorder as separate processes over DDS.

The runner writes one merged parameter file, starts the recorder (explicit topic list, so
nothing published is missed), then the simulation bridge and the controller, each in its own
process group with its own log. It shows progress from /sim_bridge/status and
/sim_bridge/impacts, waits for the bridge to finish its ``duration_s``, stops the others with
SIGINT (SIGKILL after a grace period), and writes ``summary.json`` from the bridge's and the
controller's reports and the bag.
"""

from __future__ import annotations

import difflib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import yaml

from impact_qp.core.config import load_param_file
from impact_qp.core.errors import ConfigurationError
from impact_qp.names import BRIDGE, CONTROLLER, ExperimentError, RECORDER  # noqa: F401
from impact_qp.paths import config_file

SCENARIOS = {'feasibility': 'feasibility.yaml', 'stabilization': 'stabilization.yaml',
             'max-impulse': 'max_impulse.yaml'}
MODES = ('generic', 'impact-aware')

RECORDED_TOPICS = (
    ('/clock', 'rosgraph_msgs/msg/Clock'),
    ('/joint_states', 'sensor_msgs/msg/JointState'),
    ('/force_torque_sensor_broadcaster/wrench', 'geometry_msgs/msg/WrenchStamped'),
    ('/effort_controller/joint_commands', 'sensor_msgs/msg/JointState'),
    ('/effort_controller/commands', 'std_msgs/msg/Float64MultiArray'),
    ('/acceleration_controller/commands', 'std_msgs/msg/Float64MultiArray'),
    ('/impact_qp_controller/status', 'std_msgs/msg/String'),
    ('/impact_qp_controller/step_status', 'std_msgs/msg/Float64MultiArray'),
    ('/sim_bridge/impacts', 'std_msgs/msg/String'),
    ('/sim_bridge/status', 'std_msgs/msg/String'),
    ('/robot_description', 'std_msgs/msg/String'),
    ('/impact_qp/markers', 'visualization_msgs/msg/MarkerArray'),
)


def parse_overrides(items: Sequence[str]) -> Dict[str, Any]:
    """``name:=value`` (ROS style) or ``name=value``; values parsed as YAML."""
    out = {}
    for item in items or ():
        sep = ':=' if ':=' in item else '='
        if sep not in item:
            raise ConfigurationError(f'override {item!r} must look like name:=value')
        name, text = item.split(sep, 1)
        try:
            out[name.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ConfigurationError(f'override {item!r}: value is not valid YAML: {exc}')
    return out


# Parameters every rclpy node declares itself.
ROS_NODE_PARAMS = ('use_sim_time', 'start_type_description_service')


def valid_names() -> Dict[str, Tuple[str, ...]]:
    """Parameter names each node of an experiment declares."""
    from impact_qp.core.config import CONTROLLER_PARAMS
    from sim_bridge.node import bridge_param_specs
    return {CONTROLLER: tuple(p.name for p in CONTROLLER_PARAMS) + ROS_NODE_PARAMS,
            BRIDGE: tuple(p.name for p in bridge_param_specs()) + ROS_NODE_PARAMS}


def _nearest(name: str, valid: Sequence[str]) -> str:
    match = difflib.get_close_matches(name, list(valid), n=1)
    return f" (did you mean '{match[0]}'?)" if match else ''


def unknown_names(params_file: Optional[str] = None,
                  controller: Optional[Dict[str, Any]] = None,
                  bridge: Optional[Dict[str, Any]] = None) -> List[str]:
    """One message per unknown node key or parameter name, with the nearest valid name.

    Checked: the top-level keys of the user's params file (impact_qp_controller, sim_bridge,
    their ``/``-prefixed forms and ``/**``), the names under each (a ``/**`` name must be known
    to one of the nodes), and the ``-p`` (controller) and ``-b`` (bridge) overrides.
    """
    valid = valid_names()
    keys = {CONTROLLER: CONTROLLER, '/' + CONTROLLER: CONTROLLER, BRIDGE: BRIDGE,
            '/' + BRIDGE: BRIDGE, '/**': None, '**': None}
    out: List[str] = []
    if params_file:
        data = yaml.safe_load(Path(params_file).read_text()) or {}
        for key, section in data.items():
            if key not in keys:
                out.append(f'params file {params_file}: unknown node key {key!r}'
                           f'{_nearest(str(key), list(keys))}; valid: {CONTROLLER}, '
                           f'{BRIDGE}, /**')
                continue
            node = keys[key]
            names = valid[node] if node else valid[CONTROLLER] + valid[BRIDGE]
            params = section.get('ros__parameters') if isinstance(section, dict) else None
            if not isinstance(params, dict):
                continue            # load_param_file has reported a malformed section
            for name in params:
                if name not in names:
                    out.append(f'params file {params_file}: unknown parameter {name!r} under '
                               f'{key}{_nearest(str(name), names)}')
    for option, node, values in (('-p', CONTROLLER, controller), ('-b', BRIDGE, bridge)):
        for name in values or {}:
            if name not in valid[node]:
                out.append(f'{option} {name}: unknown {node} parameter'
                           f'{_nearest(name, valid[node])}')
    return out


def build_parameters(scenario: str, mode: str, *, params_file: Optional[str] = None,
                     controller: Optional[Dict[str, Any]] = None,
                     bridge: Optional[Dict[str, Any]] = None, seed: Optional[int] = None,
                     wall_distance: Optional[float] = None, duration: float = 3.0,
                     robot: Optional[str] = None, control_rate: Optional[float] = None,
                     physics_rate: Optional[float] = None,
                     allow_unknown: bool = False,
                     robot_description: Optional[Dict[str, Any]] = None,
                     q0: Optional[List[float]] = None) -> Dict[str, Dict[str, Any]]:
    """Merged parameters per node: scenario file < user file < options < overrides.

    ``robot_description``: values of :data:`SHARED_PARAMETERS` (the experiment's
    ``--contact-frame``, ``--tool-axis``, ...) given to both nodes; ``q0`` is the bridge's.
    ``contact_offset`` ``'auto'`` (from any source) becomes the offset of
    :func:`impact_qp.check_robot.auto_contact_offset` for both.

    An unknown node key or parameter name (see :func:`unknown_names`) raises
    ConfigurationError listing each with the nearest valid name, unless ``allow_unknown``
    (then they are passed on, and each node warns about the names it does not declare).
    """
    if scenario not in SCENARIOS:
        raise ConfigurationError(f'unknown scenario {scenario!r}; choose one of '
                                 f'{", ".join(SCENARIOS)}')
    if mode not in MODES:
        raise ConfigurationError(f'unknown mode {mode!r}; choose one of {", ".join(MODES)}')
    base = str(config_file(SCENARIOS[scenario]))
    ctl = load_param_file(base, CONTROLLER)
    brg = load_param_file(base, BRIDGE)
    ctl_user, brg_user = set(controller or {}), set(bridge or {})
    if params_file:
        ctl_file, brg_file = (load_param_file(params_file, CONTROLLER),
                              load_param_file(params_file, BRIDGE))
        ctl.update(ctl_file)
        brg.update(brg_file)
        ctl_user |= set(ctl_file)
        brg_user |= set(brg_file)
    unknown = unknown_names(params_file, controller, bridge)
    if unknown and not allow_unknown:
        raise ConfigurationError('; '.join(unknown) + ' (--allow-unknown runs anyway)')
    ctl['formulation'] = mode
    if robot:
        ctl['robot'] = brg['robot'] = robot
    for name, value in (robot_description or {}).items():
        if name not in SHARED_PARAMETERS:
            raise ConfigurationError(f'{name} is not a robot description parameter; those '
                                     f'are {", ".join(SHARED_PARAMETERS)}')
        ctl[name] = brg[name] = value
        ctl_user.add(name)
        brg_user.add(name)
    if q0 is not None:
        brg['q0'] = [float(v) for v in q0]
    if control_rate:
        ctl['control_rate_hz'] = brg['control_rate_hz'] = float(control_rate)
    if physics_rate:
        brg['physics_rate_hz'] = float(physics_rate)
    if seed is not None:
        brg['seed'] = int(seed)
    if wall_distance is not None:
        brg['wall_distance'] = float(wall_distance)
    brg['duration_s'] = float(duration)
    ctl.update(controller or {})
    brg.update(bridge or {})
    _share_robot_description(ctl, brg, ctl_user, brg_user)
    if 'auto' in (ctl.get('contact_offset'), brg.get('contact_offset')):
        # --contact-offset auto: the number both nodes get (params.yaml records it)
        from impact_qp.check_robot import auto_contact_offset
        ctl['contact_offset'] = auto_contact_offset(dict(ctl, contact_offset=[]))
        brg['contact_offset'] = list(ctl['contact_offset'])
    ctl['use_sim_time'] = True
    ctl.setdefault('min_subscribers', 0)
    brg.setdefault('min_subscribers', 0)
    ctl.setdefault('wait_for_subscriber', '')
    brg.setdefault('wait_for_subscriber', '')
    # The bridge publishes /clock and must not wait on sim time itself.
    brg['use_sim_time'] = False
    return {CONTROLLER: ctl, BRIDGE: brg}


# What describes the robot and its contact, read by both nodes: given for one node (params
# file, -p or -b), it reaches the other.
SHARED_PARAMETERS = ('robot', 'contact_frame', 'contact_offset', 'tool_axis', 'gravity',
                     'torque_limit', 'control_rate_hz')
# Read by both nodes too, but not the robot's: the wall's outward normal (the controller knows
# the surface's orientation, not its position).
BOTH_NODES = SHARED_PARAMETERS + ('wall_normal',)


def _share_robot_description(ctl: Dict[str, Any], brg: Dict[str, Any], ctl_user: set,
                             brg_user: set) -> None:
    """Copy each shared parameter the user gave for one node only to the other; refuse two
    different values."""
    for name in BOTH_NODES:
        if name in ctl_user and name not in brg_user:
            brg[name] = ctl[name]
        elif name in brg_user and name not in ctl_user:
            ctl[name] = brg[name]
        elif name in ctl_user and name in brg_user and ctl[name] != brg[name]:
            raise ConfigurationError(
                f'{name} differs between {CONTROLLER} ({ctl[name]!r}) and {BRIDGE} '
                f'({brg[name]!r}): both nodes must describe the same robot; give it once')


class _NoAliasDumper(yaml.SafeDumper):
    """rcl's parameter-file parser refuses YAML aliases, which PyYAML writes for a value that
    two nodes share (the same list object): write each value out in full."""

    def ignore_aliases(self, data) -> bool:
        return True


def params_file_text(params: Dict[str, Dict[str, Any]]) -> str:
    """A ROS 2 parameter file (``node: ros__parameters: ...``) of parameters per node."""
    return yaml.dump({name: {'ros__parameters': values} for name, values in params.items()},
                     Dumper=_NoAliasDumper, sort_keys=False)


class Processes:
    """Child processes in their own process groups, with logs, stopped on every exit path."""

    def __init__(self, log_dir: Path, env: Dict[str, str]) -> None:
        self.log_dir = log_dir
        self.env = env
        self.procs: Dict[str, subprocess.Popen] = {}
        self.logs: Dict[str, Path] = {}

    def start(self, name: str, argv: List[str]) -> None:
        log = self.log_dir / f'{name}.log'
        self.logs[name] = log
        fh = open(log, 'w')
        self.procs[name] = subprocess.Popen(argv, stdout=fh, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=self.env,
                                            start_new_session=True)
        fh.close()

    def tail(self, name: str, lines: int = 12) -> str:
        try:
            text = self.logs[name].read_text(errors='replace').splitlines()
        except OSError:
            return ''
        return '\n'.join('    ' + line for line in text[-lines:])

    def stop(self, name: str, grace_s: float = 10.0) -> Optional[int]:
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
            try:
                proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(5)
        return proc.returncode

    def kill_all(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(5)


def param_args(values: Dict[str, Any]) -> List[str]:
    """``-p name:=value`` for each entry (strings as they are, anything else as JSON/YAML)."""
    args: List[str] = []
    for key, value in values.items():
        args += ['-p', f'{key}:={json.dumps(value) if not isinstance(value, str) else value}']
    return args


def _ros_args(params_yaml: Path, extra: Dict[str, Any]) -> List[str]:
    return ['--ros-args', '--params-file', str(params_yaml)] + param_args(extra)


def recorder_command(python: str, bag_dir: Path) -> List[str]:
    """The recorder process of an experiment: every topic of RECORDED_TOPICS into bag_dir."""
    topics = [f'{name}:{typ}' for name, typ in RECORDED_TOPICS]
    return [python, '-m', 'impact_qp.nodes.recorder', '--ros-args'] + param_args(
        {'output': str(bag_dir), 'use_sim_time': True, 'topics': topics})


class _Monitor:
    """A small rclpy node in the runner: progress from /clock and impacts, recorder readiness."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String
        self.rclpy = rclpy
        rclpy.init(args=[])
        self.node = Node('impact_qp_experiment_monitor')
        self.sim_time = 0.0
        self.bridge_mode = ''
        self.impacts = 0
        self.impact_messages = 0
        # Progress from the bridge's 10 Hz status rather than /clock: one more reader of a
        # 1 kHz topic costs the bridge a delivery every step, on the lockstep's critical path.
        self.node.create_subscription(String, '/sim_bridge/status', self._on_status, QoSProfile(
            depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.node.create_subscription(String, '/sim_bridge/impacts', self._on_impact, QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def _on_status(self, msg) -> None:
        try:
            status = json.loads(msg.data)
            self.sim_time = float(status['time_s'])
            self.bridge_mode = str(status.get('mode', ''))
            # every impact the bridge recorded (any link), whether or not its message came yet
            self.impacts = max(self.impacts, int(status.get('impact_count', 0)))
        except (ValueError, KeyError, TypeError, AttributeError):
            pass

    def _on_impact(self, msg) -> None:
        self.impact_messages += 1
        self.impacts = max(self.impacts, self.impact_messages)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.rclpy.spin_once(self.node, timeout_sec=max(0.0, end - time.monotonic()))

    def recorder_ready(self, topics: Sequence[str]) -> bool:
        for topic in topics:
            infos = self.node.get_subscriptions_info_by_topic(topic)
            if not any(i.node_name == RECORDER for i in infos):
                return False
        return True

    def close(self) -> None:
        self.node.destroy_node()
        if self.rclpy.ok():
            self.rclpy.shutdown()


def run_experiment(scenario: str, mode: str, out: str, *, record: bool = True,
                   domain_id: Optional[int] = None, timeout_s: Optional[float] = None,
                   quiet: bool = False, tf: bool = True, check: bool = True,
                   force: bool = False, **param_options) -> Dict[str, Any]:
    """Run one experiment end to end; return the summary (also written to out/summary.json).

    With ``check``, the robot check (:mod:`impact_qp.check_robot`) runs first on both nodes'
    parameters, before any process starts: its lines go to the console (only the warnings and
    failures when ``quiet``) and to out/robot_check.txt, and a failure it predicts stops the
    run unless ``force``. With ``record`` and ``tf``, ``impact_qp bag-tf`` then writes /tf and
    /tf_static into the bag.

    Without ``domain_id`` the run leases a ROS domain no other run on this host holds, for its
    whole duration (:func:`impact_qp.study.engine.ros_domain`, as studies, sweeps and test runs
    lease theirs). A random one, as before, once fell on a concurrent test run's domain: the
    controller answered that run's states (stamped 4760 s) and the arm hit the wall at 0.71 m/s.

    Raises ExperimentError naming the node that died or timed out, with its log tail;
    :class:`impact_qp.check_robot.RobotCheckError` (with the check's exit code) for a predicted
    failure.
    """
    if domain_id is None:
        from impact_qp.study.engine import ros_domain
        with ros_domain() as leased:
            return run_experiment(scenario, mode, out, record=record, domain_id=leased,
                                  timeout_s=timeout_s, quiet=quiet, tf=tf, check=check,
                                  force=force, **param_options)
    out_dir = Path(out).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    log_dir = out_dir / 'logs'
    log_dir.mkdir(exist_ok=True)
    params = build_parameters(scenario, mode, **param_options)
    if check:
        _robot_check(params, out_dir, quiet, force)
    duration = params[BRIDGE]['duration_s']
    params[CONTROLLER]['report_path'] = str(out_dir / 'controller_report.json')
    params[BRIDGE]['report_path'] = str(out_dir / 'bridge_report.json')
    if record:
        # DDS discovery between the recorder and busy nodes can take seconds: neither node
        # starts until the recorder has matched its topics, so the bag misses nothing.
        params[CONTROLLER]['min_subscribers'] = 1
        params[BRIDGE]['min_subscribers'] = 1
        params[CONTROLLER]['wait_for_subscriber'] = RECORDER
        params[BRIDGE]['wait_for_subscriber'] = RECORDER
    for stale in ('controller_report.json', 'bridge_report.json', 'summary.json'):
        (out_dir / stale).unlink(missing_ok=True)
    params_yaml = out_dir / 'params.yaml'
    params_yaml.write_text(params_file_text(params))
    bag_dir = out_dir / 'bag'
    if record and bag_dir.exists():
        import shutil
        shutil.rmtree(bag_dir)

    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('PYTHONUNBUFFERED', '1')
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE')})
    py = sys.executable
    procs = Processes(log_dir, env)
    timeout_s = timeout_s if timeout_s is not None else 120.0 + 30.0 * duration
    t_wall0 = time.monotonic()
    monitor = _Monitor()
    try:
        if record:
            procs.start('recorder', recorder_command(py, bag_dir))
            deadline = time.monotonic() + 60.0
            while not monitor.recorder_ready([t for t, _ in RECORDED_TOPICS]):
                _check_alive(procs, ['recorder'])
                if time.monotonic() > deadline:
                    raise ExperimentError('recorder did not subscribe to the experiment topics '
                                          'within 60 s:\n' + procs.tail('recorder'))
                monitor.spin(0.1)
        procs.start('sim_bridge', [py, '-m', 'sim_bridge.node'] + _ros_args(params_yaml, {}))
        procs.start('controller', [py, '-m', 'impact_qp.nodes.controller'] +
                    _ros_args(params_yaml, {}))
        progress = Progress(f'{scenario}/{mode}', duration, quiet)
        codes: Dict[str, Optional[int]] = {}      # exit codes of the nodes stopped so far
        while True:
            monitor.spin(0.05)
            bridge = procs.procs['sim_bridge']
            if monitor.bridge_mode == 'stopped' and 'controller' not in codes:
                # The bridge published its last state: the controller stops now, before its
                # stale-state watchdog (1 s without a state) would command the fallback.
                codes['controller'] = procs.stop('controller')
            if bridge.poll() is not None:
                if bridge.returncode != 0:
                    raise ExperimentError(
                        f'sim_bridge exited with code {bridge.returncode} before the end:\n' +
                        procs.tail('sim_bridge'))
                break
            _check_alive(procs, [n for n in procs.procs if n != 'sim_bridge' and n not in codes])
            elapsed = time.monotonic() - t_wall0
            if elapsed > timeout_s:
                raise ExperimentError(
                    f'timed out after {timeout_s:.0f} s of wall time at sim time '
                    f'{monitor.sim_time:.2f}/{duration:.2f} s; sim_bridge log:\n' +
                    procs.tail('sim_bridge') + '\ncontroller log:\n' + procs.tail('controller'))
            progress.update(monitor.sim_time, monitor.impacts)
        monitor.spin(0.2)        # the bridge's last status and impact messages
        progress.close(duration, monitor.impacts)
        for name in ('controller', 'recorder'):
            code = codes[name] if name in codes else procs.stop(name)
            if code not in (None, 0, -signal.SIGINT):
                raise ExperimentError(f'{name} exited with code {code} at shutdown:\n' +
                                      procs.tail(name))
    finally:
        procs.kill_all()
        monitor.close()
    wall_time = time.monotonic() - t_wall0
    if record and tf:
        # /tf and /tf_static for viewers, from the recorded joint states (docs/visualize.md)
        from impact_qp.viz.bag_tf import add_tf
        add_tf(str(bag_dir))
    from impact_qp.summary import summarize
    summary = summarize(out_dir, params, scenario, mode, wall_time,
                        bag_dir if record else None)
    (out_dir / 'summary.json').write_text(json.dumps(summary, indent=1))
    return summary


def _robot_check(params: Dict[str, Dict[str, Any]], out_dir: Path, quiet: bool,
                 force: bool) -> None:
    """The robot check of a run on the console and in out/robot_check.txt; raise its
    RobotCheckError for a predicted failure unless ``force``."""
    from impact_qp.check_robot import RobotCheckError, check_robot
    try:
        result = check_robot(params[CONTROLLER], params[BRIDGE], run=True)
    except ConfigurationError as exc:
        if not force:
            raise
        # --force: the nodes judge their parameters themselves, and say what they refuse
        print(f'--force: the robot check could not run ({exc}); starting the nodes anyway',
              flush=True)
        return
    (out_dir / 'robot_check.txt').write_text('\n'.join(result.lines()) + '\n')
    for line in result.lines(only_problems=quiet):
        print(line, flush=True)
    if result.exit_code and not force:
        raise RobotCheckError(f'the robot check predicts a failed run (exit '
                              f'{result.exit_code}): {result.reason()}. Set the values '
                              'above, or give --force to run anyway.', result.exit_code)
    if result.exit_code:
        print('--force: running although the robot check predicts a failed run', flush=True)


def _check_alive(procs: Processes, names: Sequence[str]) -> None:
    for name in names:
        proc = procs.procs.get(name)
        if proc is not None and proc.poll() is not None:
            raise ExperimentError(f'{name} died with exit code {proc.returncode}:\n' +
                                  procs.tail(name))


class Progress:
    """Sim time done and impacts so far: a progress bar on a terminal (tqdm), a plain line
    every 0.5 s of wall time in a log."""

    def __init__(self, label: str, total_s: float, quiet: bool = False) -> None:
        self.label, self.total, self.quiet = label, float(total_s), quiet
        self.bar = None
        self._last, self._last_sim = -math.inf, -1.0
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=self.total, desc=label, unit='sim s', file=sys.stderr,
                            bar_format='{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} '
                                       'sim s [{elapsed}<{remaining}] {postfix}')

    def update(self, sim_s: float, impacts: int) -> None:
        sim_s = min(max(sim_s, 0.0), self.total)
        if self.bar is not None:
            self.bar.n = sim_s
            self.bar.set_postfix_str(f'impacts {impacts}', refresh=False)
            self.bar.refresh()
        elif not self.quiet and time.monotonic() - self._last >= (
                0.5 if sim_s != self._last_sim else 5.0):     # a start-up: every 5 s
            self._last, self._last_sim = time.monotonic(), sim_s
            sys.stderr.write(f'[{self.label}] sim t = {sim_s:6.2f} / {self.total:.2f} s, '
                             f'impacts so far: {impacts}\n')
            sys.stderr.flush()

    def close(self, sim_s: float, impacts: int) -> None:
        if self.bar is not None:
            self.update(sim_s, impacts)
            self.bar.close()
        elif not self.quiet:
            sys.stderr.write(f'[{self.label}] sim t = {sim_s:6.2f} / {self.total:.2f} s, '
                             f'impacts: {impacts}\n')
            sys.stderr.flush()
