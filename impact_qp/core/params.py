# SPDX-License-Identifier: BSD-3-Clause
"""Parameter tables: what a node's parameters are, written once as :class:`ParamSpec` rows.

ROS-free. Every node of the package (controller, simulation bridge, recorder) describes its
parameters as a tuple of rows; :mod:`impact_qp.nodes.params` turns the rows into ROS
descriptors, declarations and live-set callbacks, ``impact_qp params-table`` into the
README's tables, and :func:`validate` checks a value against its row (the message names the
valid range or choices).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import yaml

from impact_qp.core.errors import ConfigurationError

KINDS = ('double', 'int', 'bool', 'string', 'double_array', 'string_array')


@dataclasses.dataclass(frozen=True)
class ParamSpec:
    """One parameter: ``kind`` is one of :data:`KINDS`.

    Attributes:
        live: may change while the node runs (False: read-only, set at start-up).
        low, high: inclusive range of a double or int (None: unbounded on that side).
        choices: the accepted values of a string.
        length: fixed array length (None: any length, the empty list included).
        constraints: a rule the fields above cannot express, in words (shown by
            ``ros2 param describe`` and in the tables; checked by the node).
        check: ``check(spec, value) -> value``, run by :func:`validate` after the checks of the
            kind; raises ConfigurationError for a bad value and may normalise it.

    """

    name: str
    kind: str
    default: Any
    description: str
    live: bool = True
    low: Optional[float] = None
    high: Optional[float] = None
    choices: Optional[Tuple[str, ...]] = None
    length: Optional[int] = None
    constraints: str = ''
    check: Optional[Callable[['ParamSpec', Any], Any]] = dataclasses.field(
        default=None, compare=False, repr=False)


def _p(*args, **kwargs) -> ParamSpec:
    return ParamSpec(*args, **kwargs)


def by_name(specs: Sequence[ParamSpec]) -> Dict[str, ParamSpec]:
    """{name: spec} of a table."""
    return {spec.name: spec for spec in specs}


def validate(spec: ParamSpec, value: Any) -> Any:
    """Return the value normalised to the spec's type, or raise ConfigurationError.

    Integers given for doubles are accepted on purpose (``100`` for ``100.0`` is the classic
    YAML slip) and converted; booleans are never numbers.
    """
    kind = spec.kind
    if kind == 'double':
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigurationError(f'{spec.name} must be a number, got {value!r}')
        value = float(value)
        if not math.isfinite(value):
            raise ConfigurationError(f'{spec.name} must be finite, got {value}')
        _check_range(spec, value)
    elif kind == 'int':
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigurationError(f'{spec.name} must be an integer, got {value!r}')
        _check_range(spec, value)
    elif kind == 'bool':
        if not isinstance(value, bool):
            raise ConfigurationError(f'{spec.name} must be true or false, got {value!r}')
    elif kind == 'string':
        if not isinstance(value, str):
            raise ConfigurationError(f'{spec.name} must be a string, got {value!r}')
        if spec.choices and value not in spec.choices:
            raise ConfigurationError(f'{spec.name} must be one of {", ".join(spec.choices)}; '
                                     f'got {value!r}')
    elif kind == 'double_array':
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise ConfigurationError(f'{spec.name} must be a list of numbers, got {value!r}')
        out = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, (int, float)):
                raise ConfigurationError(f'{spec.name} must hold numbers, got {item!r}')
            if not math.isfinite(float(item)):
                raise ConfigurationError(f'{spec.name} must be finite, got {item}')
            out.append(float(item))
        if spec.length is not None and len(out) != spec.length:
            raise ConfigurationError(f'{spec.name} needs exactly {spec.length} values, got '
                                     f'{len(out)}')
        value = out
    elif kind == 'string_array':
        if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
            raise ConfigurationError(f'{spec.name} must be a list of strings, got {value!r}')
        value = [str(v) for v in value]
    else:  # pragma: no cover - a programming error in the table
        raise ConfigurationError(f'{spec.name}: unknown kind {kind}')
    if spec.check is not None:
        value = spec.check(spec, value)
    return value


def _check_range(spec: ParamSpec, value: float) -> None:
    below = spec.low is not None and value < spec.low
    above = spec.high is not None and value > spec.high
    if below or above:
        raise ConfigurationError(f'{spec.name} = {value} is out of range '
                                 f'[{spec.low}, {spec.high}]')


def validate_all(specs: Mapping[str, ParamSpec], values: Mapping[str, Any],
                 what: str = 'parameter') -> Dict[str, Any]:
    """:func:`validate` every value of ``values`` ({name: value}) against ``specs`` by name.

    Raises ConfigurationError at the first unknown name (``unknown <what> 'x'``) or invalid
    value; returns the normalised values.
    """
    out = {}
    for name, value in values.items():
        spec = specs.get(name)
        if spec is None:
            raise ConfigurationError(f'unknown {what} {name!r}')
        out[name] = validate(spec, value)
    return out


def defaults(specs: Sequence[ParamSpec]) -> Dict[str, Any]:
    """{name: default} of a table (lists copied)."""
    return {spec.name: list(spec.default) if isinstance(spec.default, list) else spec.default
            for spec in specs}


def check_not_above(values: Mapping[str, Any], low: str, high: str) -> None:
    """Raise ConfigurationError unless ``values[low] <= values[high]`` (a range's two ends)."""
    if values[low] > values[high]:
        raise ConfigurationError(f'{low} ({values[low]}) must not exceed {high} '
                                 f'({values[high]})')


def load_param_file(path: str, node_name: str) -> Dict[str, Any]:
    """Read a ROS 2 parameter YAML (keyed by node name or ``/**``) into a plain dict.

    Raises ConfigurationError on a missing or malformed file, naming the file and the problem.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigurationError(f'parameter file not found: {p}')
    try:
        data = yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        raise ConfigurationError(f'parameter file {p} is not valid YAML: {exc}') from exc
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigurationError(f'parameter file {p}: top level must be a mapping of node '
                                 'names')
    out: Dict[str, Any] = {}
    for key in ('/**', '**', node_name, '/' + node_name):
        section = data.get(key)
        if section is None:
            continue
        params = section.get('ros__parameters', {}) if isinstance(section, dict) else None
        if not isinstance(section, dict) or not isinstance(params, dict):
            raise ConfigurationError(f'parameter file {p}: section {key!r} needs a '
                                     'ros__parameters mapping')
        out.update(section.get('ros__parameters') or {})
    return out


def range_text(spec: ParamSpec) -> str:
    """The range column of a table: choices, numeric range or array length, then the
    :attr:`ParamSpec.constraints` rule."""
    parts = []
    if spec.choices:
        parts.append(' | '.join(spec.choices))
    elif spec.low is not None or spec.high is not None:
        parts.append(f'[{spec.low}, {spec.high}]')
    elif spec.length:
        parts.append(f'{spec.length} values')
    if spec.constraints:
        parts.append(spec.constraints)
    return _cell('; '.join(parts))


def _cell(text: str) -> str:
    """Text for a Markdown table cell: a ``|`` would end the cell."""
    return str(text).replace('|', '\\|')


def markdown_table(params: Sequence[ParamSpec], node: Optional[str] = None) -> List[str]:
    """Rows of a Markdown parameter table (under :func:`table_header`); without ``node`` the
    node column is left out (a table of one node)."""
    rows = []
    for p in params:
        default = p.default if p.default != [] else '[]'
        node_cell = f' {node} |' if node is not None else ''
        rows.append(f'| `{p.name}` |{node_cell} {p.kind} | `{default}` | {range_text(p)} | '
                    f'{"yes" if p.live else "no (read-only)"} | {_cell(p.description)} |')
    return rows


def table_header(with_node: bool = True) -> List[str]:
    """The two header lines of :func:`markdown_table`'s table."""
    columns = ['name', 'node', 'type', 'default', 'range', 'live', 'meaning']
    if not with_node:
        columns.remove('node')
    return ['| ' + ' | '.join(columns) + ' |', '|' + '---|' * len(columns)]
