"""Declare ROS parameters from :class:`impact_qp.config.ParamSpec` tables, and validate sets.

Integers given for doubles (``-p desired_force:=60`` or ``desired_force: 60`` in YAML) are
accepted on purpose and converted, at start-up and live; any other type mismatch is rejected
with a message naming the parameter and the expected type.
"""

from __future__ import annotations

import sys
from typing import Callable, Dict, List, Sequence

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.node import Node
from rclpy.parameter import Parameter

from impact_qp.config import ParamSpec
from impact_qp.errors import ConfigurationError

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
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if spec.length:
        d.additional_constraints = f'exactly {spec.length} values'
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


def _coerce(spec: ParamSpec, param: Parameter) -> Parameter:
    """Integer → double (also in arrays), on purpose; everything else unchanged."""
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
        empty_default = isinstance(spec.default, list) and not spec.default
        try:
            if empty_default:
                # rclpy cannot type an empty list (it becomes a byte array): such parameters
                # are declared by type and stay "not set" until given, which means "empty".
                param = node.declare_parameter(spec.name, _PTYPES[spec.kind], descriptor(spec))
            else:
                param = node.declare_parameter(spec.name, spec.default, descriptor(spec))
        except Exception as exc:  # rclpy raises several exception types here
            raise ConfigurationError(f'parameter {spec.name}: {exc}') from exc
        value = param.value if param.value is not None else spec.default
        values[spec.name] = list(value) if isinstance(value, (list, tuple)) else value
    return values


def install_callbacks(node: Node, specs: Sequence[ParamSpec],
                      apply: Callable[[Dict[str, object]], None]) -> None:
    """Pre-set coercion and an on-set validator that calls ``apply`` (which may raise).

    ``apply`` receives {name: value} of the changed parameters; a ConfigurationError (or
    ValueError) it raises rejects the whole set with its message as the reason.
    """
    by_name = {s.name: s for s in specs}

    def pre_set(params: List[Parameter]) -> List[Parameter]:
        return [_coerce(by_name[p.name], p) if p.name in by_name else p for p in params]

    def on_set(params: List[Parameter]) -> SetParametersResult:
        changes = {p.name: p.value for p in params if p.name in by_name}
        if not changes:
            return SetParametersResult(successful=True)
        for p in params:
            spec = by_name.get(p.name)
            if spec is not None and p.to_parameter_msg().value.type != _TYPES[spec.kind]:
                return SetParametersResult(successful=False, reason=_type_error(spec, p))
        try:
            apply(changes)
        except (ConfigurationError, ValueError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # never let a parameter service call kill the node
            return SetParametersResult(successful=False, reason=f'rejected: {exc!r}')
        return SetParametersResult(successful=True)

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)


def init_rclpy(argv, node_name: str, **kwargs) -> bool:
    """rclpy.init that reports bad arguments (a malformed --params-file, say) in one line.

    Returns False after printing ``<node>: invalid arguments: <reason>`` to stderr; the caller
    then exits with code 2 instead of a traceback.
    """
    try:
        rclpy.init(args=argv, **kwargs)
    except Exception as exc:  # rclpy raises RCLError (not exported) for unparsable arguments
        reason = str(exc).replace('failed to initialize rcl: ', '')
        print(f'{node_name}: invalid arguments: {reason}', file=sys.stderr)
        return False
    return True
