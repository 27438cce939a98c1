# SPDX-License-Identifier: BSD-3-Clause
"""Declare ROS parameters from :class:`impact_qp.core.params.ParamSpec` tables, and validate sets.

Every node of the package goes through these functions: :func:`declare_all` at start-up,
:func:`install_callbacks` for atomic live sets, :func:`warn_unknown` for names no table has
(the controller with its own configuration object, the bridge and the recorder through
:class:`NodeParameters`). Integers given for doubles (``-p desired_force:=60`` or
``desired_force: 60`` in YAML) are accepted on purpose and converted, at start-up and live; any
other type mismatch is rejected with a message naming the parameter and the expected type.
"""

from __future__ import annotations

import array
import copy
import difflib
import functools
import signal
import sys
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence

import rclpy
import yaml
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from impact_qp.core.errors import ConfigurationError
from impact_qp.core.params import ParamSpec, by_name, validate_all

_TYPES = {
    'double': ParameterType.PARAMETER_DOUBLE,
    'int': ParameterType.PARAMETER_INTEGER,
    'bool': ParameterType.PARAMETER_BOOL,
    'string': ParameterType.PARAMETER_STRING,
    'double_array': ParameterType.PARAMETER_DOUBLE_ARRAY,
    'string_array': ParameterType.PARAMETER_STRING_ARRAY,
}


def descriptor(spec: ParamSpec) -> ParameterDescriptor:
    """ParameterDescriptor with description, range, choices and read-only flag."""
    d = ParameterDescriptor(name=spec.name, type=_TYPES[spec.kind])
    desc = spec.description
    if not spec.live:
        desc += ' (read-only: set at start-up, cannot change while running)'
    d.description = desc
    d.read_only = not spec.live
    rules = []
    if spec.choices:
        rules.append('one of: ' + ', '.join(spec.choices))
    if spec.length:
        rules = [f'exactly {spec.length} values']
    if spec.constraints:
        rules.append(spec.constraints)
    d.additional_constraints = '; '.join(rules)
    if spec.kind == 'double' and (spec.low is not None or spec.high is not None):
        d.floating_point_range = [FloatingPointRange(
            from_value=float(spec.low if spec.low is not None else -1e300),
            to_value=float(spec.high if spec.high is not None else 1e300), step=0.0)]
    if spec.kind == 'int' and (spec.low is not None or spec.high is not None):
        d.integer_range = [IntegerRange(
            from_value=int(spec.low if spec.low is not None else -2 ** 62),
            to_value=int(spec.high if spec.high is not None else 2 ** 62), step=1)]
    return d


_PTYPES = {
    'double': Parameter.Type.DOUBLE, 'int': Parameter.Type.INTEGER,
    'bool': Parameter.Type.BOOL, 'string': Parameter.Type.STRING,
    'double_array': Parameter.Type.DOUBLE_ARRAY, 'string_array': Parameter.Type.STRING_ARRAY,
}


_ARRAY_TYPES = (Parameter.Type.BYTE_ARRAY, Parameter.Type.BOOL_ARRAY,
                Parameter.Type.INTEGER_ARRAY, Parameter.Type.DOUBLE_ARRAY,
                Parameter.Type.STRING_ARRAY)


def _coerce(spec: ParamSpec, param: Parameter) -> Parameter:
    """Integer → double (also in arrays), on purpose; an empty array of any element type to
    the spec's (a client cannot type ``[]``: rclpy sends a byte array, ``ros2 param set`` a
    bool array); everything else unchanged."""
    if spec.kind.endswith('_array') and param.type_ in _ARRAY_TYPES and \
            len(param.value) == 0:
        return Parameter(param.name, _PTYPES[spec.kind], [])
    if spec.kind == 'double' and param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if spec.kind == 'double_array' and param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY,
                         [float(v) for v in param.value])
    return param


def _type_error(spec: ParamSpec, param: Parameter) -> str:
    return (f'parameter {spec.name} must be of type {spec.kind}, got '
            f'{param.type_.name.lower()} {param.value!r}')


def declare_all(node: Node, specs: Sequence[ParamSpec]) -> Dict[str, object]:
    """Declare every spec (overrides from the command line or a params file applied).

    Raises ConfigurationError with a clear message for a wrong type or invalid start-up value.
    """
    overrides = getattr(node, '_parameter_overrides', {})
    values = {}
    for spec in specs:
        override = overrides.get(spec.name)
        if override is not None:
            fixed = _coerce(spec, override)
            if fixed.type_ != Parameter.Type.NOT_SET and \
                    fixed.to_parameter_msg().value.type != _TYPES[spec.kind]:
                raise ConfigurationError(_type_error(spec, fixed))
            overrides[spec.name] = fixed
        try:
            if isinstance(spec.default, list):
                param = declare_array(node, spec.name, _PTYPES[spec.kind], spec.default,
                                      descriptor(spec))
            else:
                param = node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except Exception as exc:  # rclpy raises several exception types here
            raise ConfigurationError(f'parameter {spec.name}: {exc}') from exc
        value = param.value
        values[spec.name] = list(value) if isinstance(value, (list, tuple, array.array)) \
            else value
    return values


def declare_array(node: Node, name: str, ptype: Parameter.Type, default: list,
                  desc: ParameterDescriptor) -> Parameter:
    """Declare an array parameter that always has a value of its type, even when empty.

    rclpy cannot infer the type of an empty list (``[]`` reads as a byte array), and an empty
    list in a params file (``torque_limit: []``, as ``ros2 param dump`` writes it) or ``-p``
    arrives as "not set". A parameter declared by type alone stays "not set", and a
    GetParameters request naming it returns no values at all (``ros2 param dump`` then prints
    ``ros__parameters: {}``). So: declare by type, writable; give it the typed default (or the
    typed empty list when the override was an explicit empty list); then apply the final
    descriptor (read-only ones included) with the public ``set_descriptor``.
    """
    writable = copy.deepcopy(desc)
    writable.read_only = False
    given = name in getattr(node, '_parameter_overrides', {})
    if default:
        param = node.declare_parameter(name, default, writable)
    else:
        param = node.declare_parameter(name, ptype, writable)
    if param.type_ == Parameter.Type.NOT_SET:
        value = [] if given or not default else list(default)
        result = node.set_parameters([Parameter(name, ptype, value)])[0]
        if not result.successful:
            raise ConfigurationError(f'parameter {name}: {result.reason}')
    if desc.read_only:
        node.set_descriptor(name, desc)
    return node.get_parameter(name)


def install_callbacks(node: Node, specs: Sequence[ParamSpec],
                      check: Callable[[Dict[str, object]], None],
                      apply: Optional[Callable[[Dict[str, object]], None]] = None) -> None:
    """Pre-set coercion, an on-set validator (``check``) and a post-set applier (``apply``).

    Both receive {name: value} of the parameters of one set (one parameter for
    SetParameters, all of them for SetParametersAtomically). ``check`` must validate the set
    as a whole without changing anything; a ConfigurationError (or ValueError) it raises
    rejects the whole set with its message as the reason. ``apply`` runs only after rclpy
    stored the values (every on-set callback accepted), so the running configuration and the
    parameters never disagree: all or nothing. Without ``apply`` (a node whose parameters are
    all read-only) nothing is applied.
    """
    by_name = {s.name: s for s in specs}

    def pre_set(params: List[Parameter]) -> List[Parameter]:
        return [_coerce(by_name[p.name], p) if p.name in by_name else p for p in params]

    def changes_of(params: List[Parameter]) -> Dict[str, object]:
        return {p.name: (list(p.value) if p.value is not None and not isinstance(
            p.value, (str, bool, int, float)) else p.value)
            for p in params if p.name in by_name}

    def on_set(params: List[Parameter]) -> SetParametersResult:
        changes = changes_of(params)
        if not changes:
            return SetParametersResult(successful=True)
        for p in params:
            spec = by_name.get(p.name)
            if spec is not None and p.to_parameter_msg().value.type != _TYPES[spec.kind]:
                return SetParametersResult(successful=False, reason=_type_error(spec, p))
        try:
            check(changes)
        except (ConfigurationError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # never let a parameter service call kill the node
            return SetParametersResult(successful=False, reason=f'rejected: {exc!r}')
        return SetParametersResult(successful=True)

    def post_set(params: List[Parameter]) -> None:
        changes = changes_of(params)
        if not changes or apply is None:
            return
        try:
            apply(changes)
        except Exception as exc:  # checked in on_set: a programming error, never a crash
            node.get_logger().error(f'parameters {sorted(changes)} accepted but not applied: '
                                    f'{exc!r}')

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


class NodeParameters:
    """The values of a node's ParamSpec table: declared, validated, changed atomically.

    At construction every spec is declared (:func:`declare_all`), unknown names are warned
    about (:func:`warn_unknown`, the messages in :attr:`unknown`), every value is validated
    against its row and the whole set by ``consistency`` (cross-parameter checks raising
    ConfigurationError), then :func:`install_callbacks` makes live sets atomic: a set is
    validated the same way on a copy (:meth:`check`); once rclpy stored it, :attr:`values`
    takes it and ``on_change`` gets the changed values.
    """

    def __init__(self, node: Node, specs: Sequence[ParamSpec],
                 consistency: Optional[Callable[[Mapping[str, Any]], None]] = None,
                 on_change: Optional[Callable[[Dict[str, Any]], None]] = None) -> None:
        self._specs = by_name(specs)
        self._consistency = consistency
        self._on_change = on_change
        declared = declare_all(node, specs)
        # Before the checks: a misspelt name is often why a value is not the intended one.
        self.unknown = warn_unknown(node)
        self.values: Dict[str, Any] = validate_all(self._specs, declared)
        if consistency is not None:
            consistency(self.values)
        live = any(spec.live for spec in specs)
        install_callbacks(node, specs, self.check, self._apply if live else None)

    def check(self, changes: Mapping[str, Any]) -> Dict[str, Any]:
        """The values with ``changes`` applied (nothing changed here); raises
        ConfigurationError for an invalid value or combination."""
        trial = dict(self.values, **validate_all(self._specs, changes))
        if self._consistency is not None:
            self._consistency(trial)
        return trial

    def _apply(self, changes: Mapping[str, Any]) -> None:
        staged = validate_all(self._specs, changes)
        self.values.update(staged)
        if self._on_change is not None:
            self._on_change(staged)


# Node names of this package (keys of a params file that configure one of its nodes).
PACKAGE_NODES = ('impact_qp_controller', 'sim_bridge', 'impact_qp_recorder')
_WILDCARDS = ('/**', '**')
_INIT_ARGS: List[str] = []


def nearest(name: str, valid: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` with the closest valid name, or '' when none is close."""
    match = difflib.get_close_matches(name, list(valid), n=1)
    return f" (did you mean '{match[0]}'?)" if match else ''


def unknown_overrides(node: Node) -> List[str]:
    """One message per override (``-p`` or params file) naming no declared parameter.

    rclpy keeps overrides of undeclared names silently (the node is created with
    ``allow_undeclared_parameters=False`` and without ``automatically_declare_parameters_from_
    overrides``), so a typo such as ``desird_force`` would otherwise start with the default.
    Call after every parameter is declared.
    """
    declared = sorted(node._parameters)
    overrides = getattr(node, '_parameter_overrides', {})
    return [f'unknown parameter {name!r} ignored{nearest(name, declared)}'
            for name in sorted(overrides) if not node.has_parameter(name)]


def params_files(args: Sequence[str]) -> List[str]:
    """Paths given with ``--params-file`` in a command line."""
    args = list(args)
    return [args[i + 1] for i, a in enumerate(args[:-1]) if a == '--params-file']


def unknown_node_keys(path: str) -> List[str]:
    """Messages for top-level keys of a params file close to, but not, a node of this package.

    A key far from every node name is assumed to configure another node and is not reported.
    """
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return []          # rcl has already reported (or will report) an unreadable file
    if not isinstance(data, dict):
        return []
    out = []
    for key in data:
        base = str(key).rsplit('/', 1)[-1]
        if key in _WILDCARDS or base in PACKAGE_NODES:
            continue
        hint = nearest(base, PACKAGE_NODES)
        if hint:
            out.append(f'params file {path}: node key {key!r} matches no node of impact_qp, '
                       f'its parameters are ignored{hint}')
    return out


def warn_unknown(node: Node, args: Optional[Sequence[str]] = None) -> List[str]:
    """Log a warning per unknown parameter name or node key given to this node; return them.

    ``args``: the node's command line (default: the one :func:`init_rclpy` saw, else
    ``sys.argv``).
    """
    args = list(args if args is not None else (_INIT_ARGS or sys.argv))
    messages = unknown_overrides(node)
    for path in params_files(args):
        messages += unknown_node_keys(path)
    for message in messages:
        node.get_logger().warning(message)
    return messages


def node_entry(node_name: str, stop: Dict[str, Any]):
    """Decorator for a node's ``main(argv) -> int``: what the three nodes' entry points share.

    SIGINT and SIGTERM set ``stop['requested']`` and count ``stop['signals']`` (both reset
    at each call), for the node's loop to check; rclpy is initialised without its own
    handlers (init_rclpy) and the decorated function runs, or, for bad arguments, main returns
    2. Whatever ends it, rclpy is shut down if still up and the previous handlers are back.

    rclpy's handler would shut the context down under a running call (an RCLError traceback
    instead of a clean exit). Ours is set before rclpy.init, which takes tens of milliseconds:
    a SIGTERM during it killed the bridge (exit -15, 1 of 100 stops in a loaded CI run).
    """
    def on_signal(signum: int, frame: Any) -> None:
        stop['requested'] = True
        stop['signals'] += 1

    def decorate(run: Callable[[Optional[Sequence[str]]], int]):
        @functools.wraps(run)
        def main(argv: Optional[Sequence[str]] = None) -> int:
            stop['requested'], stop['signals'] = False, 0
            previous = {sig: signal.signal(sig, on_signal)
                        for sig in (signal.SIGINT, signal.SIGTERM)}
            try:
                if not init_rclpy(argv, node_name,
                                  signal_handler_options=SignalHandlerOptions.NO):
                    return 2
                try:
                    return run(argv)
                finally:
                    if rclpy.ok():
                        rclpy.shutdown()
            finally:
                for sig, handler in previous.items():
                    signal.signal(sig, handler)
        return main
    return decorate


def init_rclpy(argv, node_name: str, **kwargs) -> bool:
    """rclpy.init that reports bad arguments (a malformed --params-file, say) in one line.

    Returns False after printing ``<node>: invalid arguments: <reason>`` to stderr; the caller
    then exits with code 2 instead of a traceback.
    """
    _INIT_ARGS[:] = list(argv if argv is not None else sys.argv)
    try:
        rclpy.init(args=argv, **kwargs)
    except Exception as exc:  # rclpy raises RCLError (not exported) for unparsable arguments
        reason = str(exc).replace('failed to initialize rcl: ', '')
        print(f'{node_name}: invalid arguments: {reason}', file=sys.stderr)
        return False
    return True
