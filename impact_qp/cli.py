# SPDX-License-Identifier: BSD-3-Clause
"""The ``impact_qp`` command: experiments, sweeps, plots, bag recovery and the nodes themselves.

Nodes can be started without the ``ros2`` command (a pip install):
``impact_qp controller --ros-args -p formulation:=generic`` is ``ros2 run impact_qp controller``.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

from impact_qp.core.errors import ImpactQPError
from impact_qp.names import ENGINES

NODE_COMMANDS = {
    'controller': 'impact_qp.nodes.controller',
    'sim-bridge': 'sim_bridge.node',
    'sim_bridge': 'sim_bridge.node',
    'recorder': 'impact_qp.nodes.recorder',
}
# Subcommands with their own parser (docs/visualize.md).
VIEWER_COMMANDS = {'bag-tf': 'impact_qp.viz.bag_tf', 'render': 'impact_qp.viz.render'}
NODE_NAMES = {'controller': 'impact_qp_controller', 'sim-bridge': 'sim_bridge',
              'sim_bridge': 'sim_bridge', 'recorder': 'impact_qp_recorder'}


class _HelpWithDefaults(argparse.HelpFormatter):
    """One line per option with its default, where it has one worth saying."""

    def _get_help_string(self, action):
        text = action.help or ''
        if ('default' in text or not action.option_strings or
                action.default in (None, False, argparse.SUPPRESS, [])):
            return text
        return text + ' (default: %(default)s)'


def _node_help(command: str) -> str:
    node = NODE_NAMES[command]
    return (f'usage: impact_qp {command} [--ros-args -p NAME:=VALUE ... '
            f'--params-file FILE ...]\n\nRun the {node} node (the same as '
            f'`ros2 run impact_qp {command.replace("-", "_")}`); everything after the command '
            f'goes to the node.\nIts parameters: impact_qp params-table --node {node}\n')


class _ContactOffset(argparse.Action):
    """``--contact-offset X Y Z`` (three numbers) or ``--contact-offset auto``."""

    def __call__(self, parser, namespace, values, option_string=None):
        if values == ['auto']:
            setattr(namespace, self.dest, 'auto')
            return
        try:
            numbers = [float(v) for v in values]
        except ValueError:
            numbers = []
        if len(numbers) != 3:
            parser.error(f'{option_string}: give 3 numbers X Y Z [m] or auto, got '
                         f'{" ".join(values)}')
        setattr(namespace, self.dest, numbers)


def _add_robot_options(p: argparse.ArgumentParser) -> None:
    """The robot description options (experiment, sweep, check-robot)."""
    p.add_argument('--robot', help='example-robot-data name or URDF path (default: ur5)')
    p.add_argument('--contact-frame', help='frame carrying the contact point (default: the '
                   'registry default; required for a URDF path)')
    p.add_argument('--contact-offset', nargs='+', action=_ContactOffset, metavar='X Y Z | auto',
                   help='contact point in the contact frame [m]; auto: 20 mm ahead of the '
                   "tool's collision geometry along the tool axis (impact_qp check-robot)")
    p.add_argument('--tool-axis', type=float, nargs=3, metavar=('X', 'Y', 'Z'),
                   help='direction the tool faces, in the contact frame (default 0 0 1)')
    p.add_argument('--gravity', type=float, nargs=3, metavar=('X', 'Y', 'Z'),
                   help='gravity in the world = the URDF root link [m/s^2] (default 0 0 -9.81)')
    p.add_argument('--torque-limit', type=float, nargs='+', metavar='NM',
                   help='torque limits per joint [Nm] (needed where the URDF has none)')
    p.add_argument('--q0', type=float, nargs='+', metavar='RAD',
                   help='start configuration [rad], model joint order')


def _add_param_options(p: argparse.ArgumentParser) -> None:
    """The parameter file and overrides of both nodes (experiment, sweep, check-robot)."""
    p.add_argument('--params-file', help='ROS 2 parameter YAML keyed by node name '
                   '(impact_qp_controller, sim_bridge)')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                   help='controller parameter override (repeatable)')
    p.add_argument('-b', '--bridge-param', action='append', default=[], metavar='NAME:=VALUE',
                   help='sim_bridge parameter override (repeatable)')
    p.add_argument('--allow-unknown', action='store_true', help='run even when a params '
                   'file, -p or -b names an unknown node or parameter (each node then warns)')


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument('--scenario', required=True,
                   choices=['feasibility', 'stabilization', 'max-impulse'])
    p.add_argument('--mode', default='impact-aware', choices=['generic', 'impact-aware'])
    p.add_argument('--out', required=True, help='output directory')
    p.add_argument('--duration', type=float, default=3.0, help='simulated time [s]')
    _add_robot_options(p)
    p.add_argument('--control-rate', type=float, help='control rate [Hz] (default 200)')
    p.add_argument('--physics-rate', type=float, help='physics rate [Hz] (default 1000)')
    _add_engine_option(p)
    _add_param_options(p)
    p.add_argument('--no-record', action='store_true', help='do not record a bag')
    p.add_argument('--no-plots', action='store_true', help='do not write plots')
    p.add_argument('--no-video', action='store_true', help='do not write the video '
                   '(experiment: OUT/impact.mp4, docs/visualize.md)')
    p.add_argument('--timeout', type=float, help='wall-clock limit [s]')
    p.add_argument('--quiet', action='store_true', help='no progress lines')


def _add_engine_option(p: argparse.ArgumentParser) -> None:
    p.add_argument('--engine', choices=ENGINES, help='physics engine of the simulation bridge '
                   '(its parameter engine; default pybullet, docs/sim_bridge.md)')


def _bridge_overrides(args) -> dict:
    """The ``-b`` overrides, with ``--engine`` as the bridge's ``engine``."""
    from impact_qp.experiment import parse_overrides
    bridge = parse_overrides(args.bridge_param)
    if getattr(args, 'engine', None):
        bridge['engine'] = args.engine
    return bridge


def _param_options(args) -> dict:
    from impact_qp.experiment import parse_overrides
    return dict(params_file=args.params_file, controller=parse_overrides(args.param),
                bridge=_bridge_overrides(args), duration=args.duration,
                robot=args.robot, control_rate=args.control_rate,
                physics_rate=args.physics_rate, allow_unknown=args.allow_unknown,
                robot_description=_robot_description(args), q0=args.q0)


def _robot_description(args) -> dict:
    """The robot description options that were given, by parameter name (both nodes)."""
    out = {}
    for name in ('contact_frame', 'contact_offset', 'tool_axis', 'gravity', 'torque_limit'):
        value = getattr(args, name, None)
        if value is not None:
            out[name] = value
    return out


def cmd_experiment(args) -> int:
    from impact_qp.experiment import run_experiment
    from impact_qp.report import format_summary
    opts = _param_options(args)
    summary = run_experiment(args.scenario, args.mode, args.out, record=not args.no_record,
                             timeout_s=args.timeout, quiet=args.quiet, seed=args.seed,
                             wall_distance=args.wall_distance, domain_id=args.domain_id,
                             force=args.force, **opts)
    if not args.no_record and not args.no_plots:
        from impact_qp.plot import plot_bag
        plot_bag(f'{args.out}/bag', f'{args.out}/plots')
    if not args.no_record and not args.no_video:
        from impact_qp.viz.render import render
        video = render(f'{args.out}/bag', f'{args.out}/impact.mp4')
        print(f'video: {video.path} ({video.frames} frames, {video.slow_frames} in slow '
              f'motion; {video.seconds:.1f} s)')
    print(format_summary(summary))
    print(f'summary: {args.out}/summary.json')
    from impact_qp.summary import OUTCOME_MEANINGS, exit_code
    code = exit_code(summary)
    if code:
        what = '; '.join(OUTCOME_MEANINGS.get(f, f) for f in summary.get('failures') or
                         [summary.get('outcome')])
        if summary.get('outcome') == 'other_link_first':
            what += f" ({', '.join(summary['first_contact_link'])})"
        print(f'impact_qp experiment: task not done safely: {what} (outcome '
              f'{summary["outcome"]}, exit {code})', file=sys.stderr)
    return code


def cmd_check_robot(args) -> int:
    from impact_qp.check_robot import CHECK_TITLES, check_robot
    from impact_qp.experiment import build_parameters, parse_overrides
    from impact_qp.names import BRIDGE, CONTROLLER
    params = build_parameters(args.scenario, args.mode, params_file=args.params_file,
                              controller=parse_overrides(args.param),
                              bridge=parse_overrides(args.bridge_param), robot=args.robot,
                              allow_unknown=args.allow_unknown,
                              robot_description=_robot_description(args), q0=args.q0,
                              wall_distance=args.wall_distance, duration=args.duration)
    result = check_robot(params[CONTROLLER], params[BRIDGE])
    for line in result.lines():
        print(line)
    if result.exit_code:
        failed = ', '.join(dict.fromkeys(CHECK_TITLES[f.check] for f in result.failures))
        print(f'impact_qp check-robot: a run would fail ({failed}): exit {result.exit_code}',
              file=sys.stderr)
    return result.exit_code


def cmd_sweep(args) -> int:
    from impact_qp.experiment import build_parameters
    from impact_qp.sweep import run_sweep
    modes = ['generic', 'impact-aware'] if args.mode == 'both' else [args.mode]
    build_parameters(args.scenario, modes[0], **_param_options(args))   # bad names: exit 1
    run_sweep(args.scenario, modes, args.seeds, args.out, jobs=args.jobs,
              first_seed=args.first_seed, record=args.record, scheduler=args.scheduler,
              **_param_options(args))
    return 0


def cmd_study(args) -> int:
    from impact_qp.experiment import parse_overrides
    from impact_qp.study.runner import run_study
    modes = ['generic', 'impact-aware'] if args.mode == 'both' else [args.mode]
    if args.samples is None and args.certify is None:
        print('impact_qp study: give --samples N, or --certify P (which sets the samples)',
              file=sys.stderr)
        return 2
    engines = list(dict.fromkeys(args.engine or [None]))
    certified = True
    per_engine = {}
    for engine in engines:
        # One engine: the study in OUT; several: the same draws in OUT/ENGINE each.
        out = args.out if len(engines) == 1 else os.path.join(args.out, engine)
        result = run_study(args.scenario, modes, args.samples or 0, args.uncertainty, out,
                           seed=args.seed, path=args.path, duration=args.duration,
                           controller=parse_overrides(args.param), scheduler=args.scheduler,
                           workers=args.workers, interval=args.interval,
                           timeout_s=args.timeout, plots=not args.no_plots,
                           known=args.controller_knows, certify=args.certify, engine=engine)
        certs = result.get('certificates')
        certified &= certs is None or all(c['certified'] for c in certs.values())
        per_engine[engine] = result['statistics']
    if len(engines) > 1:
        from impact_qp.study.runner import write_engine_table
        write_engine_table(args.out, per_engine)
    return 0 if certified else 1


def cmd_soak(args) -> int:
    from impact_qp.soak import passed, run_soak
    result = run_soak(args.out, sim_minutes=args.sim_minutes, episode_s=args.episode_s,
                      scenario=args.scenario, control_rate=args.control_rate)
    growth = result['memory_growth_first_to_last_minute']
    print(f"soak: {result['sim_time_s'] / 60:.1f} min simulated in "
          f"{result['wall_time_s'] / 60:.1f} min, {result['episodes']} episodes, "
          f"{result['impacts']} impacts, max impulsive-torque ratio "
          f"{result['max_impulsive_torque_ratio']:.3f} ({result['impacts_over_1_05']} over 1.05)")
    print(f"soak: crashes {result['crashes']}, NaN commands {result['nan_commands']}, NaN "
          f"status {result['nan_status']}, QP failures {result['qp_failures']}, memory growth "
          f"bridge {100 * growth['sim_bridge_kib']:.1f} %, controller "
          f"{100 * growth['controller_kib']:.1f} %")
    ok = passed(result)
    print('soak: PASSED' if ok else 'soak: FAILED')
    return 0 if ok else 1


def cmd_plot(args) -> int:
    from impact_qp.plot import plot_bag
    for path in plot_bag(args.bag, args.out):
        print(path)
    return 0


def cmd_bag_recover(argv: List[str]) -> int:
    from impact_qp.bag import main as bag_main
    return int(bag_main(argv) or 0)


def param_tables():
    """(node name, ParamSpec table) of every node of the package."""
    from impact_qp.core.config import CONTROLLER_PARAMS
    tables = [('impact_qp_controller', CONTROLLER_PARAMS)]
    try:
        from sim_bridge.params import BRIDGE_PARAMS
        tables.append(('sim_bridge', BRIDGE_PARAMS))
    except ImportError:     # the bridge is optional (pybullet)
        pass
    try:
        from impact_qp.nodes.recorder import RECORDER_PARAMS
        tables.append(('impact_qp_recorder', RECORDER_PARAMS))
    except ImportError:     # the recorder needs rclpy and mcap
        pass
    return tables


def cmd_params_table(args) -> int:
    from impact_qp.core.params import markdown_table, table_header
    tables = param_tables()
    if args.node:
        tables = [(name, specs) for name, specs in tables if name == args.node]
        if not tables:
            print(f'impact_qp params-table: no node {args.node!r}', file=sys.stderr)
            return 2
    for line in table_header(with_node=not args.node):
        print(line)
    for name, specs in tables:
        for row in markdown_table(specs, None if args.node else name):
            print(row)
    return 0


def build_parser() -> argparse.ArgumentParser:
    from impact_qp import __version__
    parser = argparse.ArgumentParser(prog='impact_qp', description=__doc__.splitlines()[0])
    parser.add_argument('--version', action='version', version=f'impact_qp {__version__}')
    sub = parser.add_subparsers(dest='command', required=True)
    fmt = _HelpWithDefaults

    def add(name, **kwargs):
        return sub.add_parser(name, formatter_class=fmt, **kwargs)
    p = add('experiment', help='run one scenario end to end')
    _add_run_options(p)
    p.add_argument('--seed', type=int, help='seed of the random wall position')
    p.add_argument('--wall-distance', type=float, help='fixed wall distance [m]')
    p.add_argument('--domain-id', type=int,
                   help='ROS_DOMAIN_ID (default: one leased for the run, that no other '
                   'impact_qp run on this host holds)')
    p.add_argument('--force', action='store_true', help='run even when the robot check '
                   '(impact_qp check-robot, printed first) predicts a failed run')
    p.set_defaults(func=cmd_experiment)
    p = add('check-robot', help='check a robot description before a run: every value to set, '
            'exit 10-17 when a run would fail')
    p.add_argument('--scenario', default='stabilization',
                   choices=['feasibility', 'stabilization', 'max-impulse'])
    p.add_argument('--mode', default='impact-aware', choices=['generic', 'impact-aware'])
    _add_robot_options(p)
    p.add_argument('--wall-distance', type=float, help='fixed wall distance [m] (default: the '
                   "scenario's range, wall_distance_min to wall_distance_max)")
    p.add_argument('--duration', type=float, default=3.0, help="the run's simulated time [s] "
                   "(max-impulse: the dry run's)")
    _add_param_options(p)
    p.set_defaults(func=cmd_check_robot)
    p = add('sweep', help='run a scenario over N wall positions (Monte Carlo)')
    _add_run_options(p)
    p.set_defaults(mode='both')
    for action in p._actions:
        if action.dest == 'mode':
            action.choices = ['generic', 'impact-aware', 'both']
    p.add_argument('--seeds', type=int, default=20)
    p.add_argument('--first-seed', type=int, default=0)
    p.add_argument('--jobs', type=int, help='Dask LocalCluster workers (default: number of '
                   'cores)')
    p.add_argument('--scheduler', metavar='ADDRESS', help='run on this Dask scheduler (e.g. '
                   'tcp://host:8786) instead of a LocalCluster')
    p.add_argument('--record', action='store_true', help='record a bag per run')
    p.set_defaults(func=cmd_sweep)
    p = add('study', help='Monte-Carlo study under simulator-side model error (Dask)')
    p.add_argument('--scenario', required=True,
                   choices=['feasibility', 'stabilization', 'max-impulse'])
    p.add_argument('--mode', default='both', choices=['generic', 'impact-aware', 'both'])
    p.add_argument('--samples', type=int, help='samples per mode (with --certify: at least '
                   'the number a certificate needs)')
    p.add_argument('--certify', type=float, metavar='P', help='certify P(success) >= P with '
                   '95 %% confidence (Clopper-Pearson): runs enough samples, prints the '
                   'verdict and the worst failed samples, exits 1 when not certified')
    p.add_argument('--uncertainty', required=True, metavar='YAML',
                   help='distributions file (config/uncertainty.yaml; docs/study.md)')
    p.add_argument('--seed', type=int, default=0, help='seed of the draws')
    p.add_argument('--out', required=True, help='output directory (a study there with the '
                   'same inputs is resumed)')
    p.add_argument('--path', default='direct', choices=['direct', 'ros'],
                   help='direct: controller and world in one process, no DDS; ros: one '
                   'impact_qp experiment per sample')
    p.add_argument('--duration', type=float, default=3.0, help='simulated time per sample [s]')
    p.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                   help='controller parameter override for every sample (repeatable), e.g. '
                   'a margin: -p impulsive_torque_max:=[180.0]')
    p.add_argument('--controller-knows', action='append', default=[], metavar='NAME',
                   help='give the controller the drawn value of this parameter of both nodes '
                   '(repeatable), e.g. control_delay_steps: a latency measured on the robot')
    p.add_argument('--scheduler', metavar='ADDRESS', help='run on this Dask scheduler (e.g. '
                   'tcp://host:8786) instead of a LocalCluster')
    p.add_argument('--workers', type=int, help='Dask LocalCluster workers (default: number of '
                   'cores)')
    p.add_argument('--interval', default='clopper-pearson', choices=['clopper-pearson',
                                                                     'wilson'],
                   help='95 %% confidence intervals of the proportions')
    p.add_argument('--timeout', type=float, help='wall-clock limit per ROS-path sample [s]')
    p.add_argument('--no-plots', action='store_true', help='do not write plots')
    p.add_argument('--engine', action='append', choices=ENGINES, metavar='ENGINE',
                   help='physics engine of every sample (pybullet | dart | mujoco); repeat it '
                   'to run the same draws in each engine, OUT/ENGINE each, and '
                   'OUT/engines.json with P(success) per engine')
    p.set_defaults(func=cmd_study)
    p = add('soak', help='long run of repeated impacts (reliability)')
    p.add_argument('--out', required=True)
    p.add_argument('--sim-minutes', type=float, default=30.0)
    p.add_argument('--episode-s', type=float, default=3.0)
    p.add_argument('--scenario', default='stabilization',
                   choices=['feasibility', 'stabilization', 'max-impulse'])
    p.add_argument('--control-rate', type=float)
    p.set_defaults(func=cmd_soak)
    p = add('plot', help="plot the paper's figures from a bag")
    p.add_argument('bag')
    p.add_argument('--out', required=True)
    p.set_defaults(func=cmd_plot)
    p = add('params-table', help='print the parameter table (Markdown)')
    p.add_argument('--node', help='only this node (impact_qp_controller, sim_bridge, '
                   'impact_qp_recorder), without the node column')
    p.set_defaults(func=cmd_params_table)
    sub.add_parser('bag-recover', help='recover a bag whose recorder was killed '
                   '(impact_qp bag-recover BAG)', add_help=False)
    sub.add_parser('bag-info', help='what `ros2 bag info BAG` prints (impact_qp bag-info BAG)',
                   add_help=False)
    sub.add_parser('bag-tf', help='write /tf and /tf_static into a bag (impact_qp bag-tf BAG)',
                   add_help=False)
    sub.add_parser('render', help='a video of a run from its bag (impact_qp render BAG '
                   '--out FILE.mp4)', add_help=False)
    for name in NODE_COMMANDS:
        sub.add_parser(name, help=f'run the {name} node (args go to the node, e.g. --ros-args)',
                       add_help=False)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in NODE_COMMANDS and len(argv) > 1 and argv[1] in ('-h', '--help'):
        print(_node_help(argv[0]), end='')
        return 0
    if argv and argv[0] in NODE_COMMANDS:
        import importlib
        module = importlib.import_module(NODE_COMMANDS[argv[0]])
        return int(module.main([sys.argv[0]] + argv[1:]) or 0)
    if argv and argv[0] == 'bag-recover':
        return cmd_bag_recover(argv[1:])
    if argv and argv[0] == 'bag-info':
        from impact_qp.bag.info import main as bag_info_main
        return bag_info_main(argv[1:])
    if argv and argv[0] in VIEWER_COMMANDS:
        import importlib
        return int(importlib.import_module(VIEWER_COMMANDS[argv[0]]).main(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ImpactQPError as exc:
        print(f'impact_qp {args.command}: error: {exc}', file=sys.stderr)
        return int(getattr(exc, 'exit_code', 1))
    except KeyboardInterrupt:
        print(f'impact_qp {args.command}: interrupted', file=sys.stderr)
        return 130


if __name__ == '__main__':
    sys.exit(main())
