# SPDX-License-Identifier: BSD-3-Clause
"""The distributions file of a study: one distribution per bridge parameter, and the draws.

The file (YAML, docs/study.md) maps each parameter name, under the top-level key
``parameters``, to ``{dist: uniform, low, high}``, ``{dist: normal, mean, std}`` (clipped to
``low``/``high``, by default the parameter's range) or ``{dist: fixed, value}``. Every name
must be a numeric parameter of the bridge that describes the world (:data:`NOT_DRAWN` lists
those a study sets itself), every value must lie in the parameter's range. Draws are
reproducible per (seed, sample, parameter): sample ``i`` gets the same values in every mode,
whatever other parameters the file lists and however many samples are asked.
"""

from __future__ import annotations

import difflib
import zlib
from pathlib import Path
from typing import Any, Dict, List, Mapping, Tuple

import numpy as np
import yaml

from impact_qp.core.errors import ConfigurationError

DISTRIBUTIONS: Dict[str, Tuple[str, ...]] = {
    'uniform': ('low', 'high'),
    'normal': ('mean', 'std'),
    'fixed': ('value',),
}
OPTIONAL_KEYS: Dict[str, Tuple[str, ...]] = {'normal': ('low', 'high')}
# Bridge parameters a study does not draw: the run's timing and protocol, and the seeds it sets
# per sample itself.
NOT_DRAWN = ('physics_rate_hz', 'control_rate_hz', 'duration_s', 'command_timeout_s',
             'max_missed_commands', 'startup_timeout_s', 'min_subscribers', 'status_period_s',
             'max_command_ratio', 'safe_damping_time_s', 'seed', 'noise_seed',
             'solver_iterations', 'impact_duration')


def drawable_specs() -> Dict[str, Any]:
    """{name: ParamSpec} of the bridge parameters a distributions file may name."""
    from sim_bridge.params import BRIDGE_PARAMS
    return {spec.name: spec for spec in BRIDGE_PARAMS
            if spec.kind in ('double', 'int') and spec.name not in NOT_DRAWN}


class Distribution:
    """One parameter's distribution (validated): :meth:`draw` gives a value in its range."""

    def __init__(self, name: str, spec, kind: str, args: Mapping[str, float]) -> None:
        self.name, self.spec, self.kind = name, spec, kind
        self.args = dict(args)

    def as_dict(self) -> Dict[str, Any]:
        return {'dist': self.kind, **self.args}

    def draw(self, rng: np.random.Generator):
        a = self.args
        if self.kind == 'fixed':
            value = a['value']
        elif self.kind == 'uniform':
            if self.spec.kind == 'int':
                value = int(rng.integers(int(a['low']), int(a['high']) + 1))
            else:
                value = float(rng.uniform(a['low'], a['high']))
        else:
            value = float(rng.normal(a['mean'], a['std']))
            value = min(max(value, a.get('low', self.spec.low)), a.get('high', self.spec.high))
        if self.spec.kind == 'int':
            return int(round(value))
        return float(value)


def _number(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise ConfigurationError(f'{where}: {key} must be a finite number, got {value!r}')
    return float(value)


def parse(data: Any, source: str = 'distributions') -> Dict[str, Distribution]:
    """{name: Distribution} of a loaded distributions file (raises ConfigurationError with one
    line naming the file, the parameter and what is wrong)."""
    if not isinstance(data, dict) or 'parameters' not in data:
        raise ConfigurationError(f'{source}: expected a mapping with a "parameters" key '
                                 '(name: {dist: uniform|normal|fixed, ...})')
    extra = sorted(set(data) - {'parameters', 'description'})
    if extra:
        raise ConfigurationError(f'{source}: unknown top-level key(s) {extra}; allowed: '
                                 'parameters, description')
    params = data['parameters']
    if not isinstance(params, dict) or not params:
        raise ConfigurationError(f'{source}: "parameters" must be a non-empty mapping')
    specs = drawable_specs()
    out: Dict[str, Distribution] = {}
    for name, entry in params.items():
        where = f'{source}: parameter {name!r}'
        spec = specs.get(name)
        if spec is None:
            from sim_bridge.params import BRIDGE_PARAMS_BY_NAME
            if name in BRIDGE_PARAMS_BY_NAME:
                raise ConfigurationError(f'{where}: a bridge parameter a study does not draw '
                                         '(not numeric, or set by the study itself)')
            match = difflib.get_close_matches(str(name), list(specs), n=1)
            hint = f" (did you mean '{match[0]}'?)" if match else ''
            raise ConfigurationError(f'{where}: no such bridge parameter{hint}')
        if not isinstance(entry, dict) or 'dist' not in entry:
            raise ConfigurationError(f'{where}: expected {{dist: uniform|normal|fixed, ...}}, '
                                     f'got {entry!r}')
        kind = entry['dist']
        if kind not in DISTRIBUTIONS:
            raise ConfigurationError(f'{where}: dist must be one of '
                                     f'{", ".join(DISTRIBUTIONS)}, got {kind!r}')
        need = DISTRIBUTIONS[kind]
        allowed = set(need) | set(OPTIONAL_KEYS.get(kind, ())) | {'dist'}
        unknown = sorted(set(entry) - allowed)
        missing = [k for k in need if k not in entry]
        if unknown or missing:
            raise ConfigurationError(f'{where}: a {kind} distribution takes '
                                     f'{", ".join(sorted(allowed - {"dist"}))}'
                                     + (f'; unknown {unknown}' if unknown else '')
                                     + (f'; missing {missing}' if missing else ''))
        args = {k: _number(where, k, entry[k]) for k in entry if k != 'dist'}
        lo, hi = spec.low, spec.high
        for key in ('low', 'high', 'value', 'mean'):
            if key in args and not lo <= args[key] <= hi:
                raise ConfigurationError(f'{where}: {key} {args[key]:g} is outside the '
                                         f"parameter's range [{lo:g}, {hi:g}]")
        if spec.kind == 'int':
            for key in ('low', 'high', 'value'):
                if key in args and args[key] != int(args[key]):
                    raise ConfigurationError(f'{where}: {key} must be an integer (an int '
                                             f'parameter), got {args[key]:g}')
        if 'low' in args and 'high' in args and args['low'] > args['high']:
            raise ConfigurationError(f'{where}: low {args["low"]:g} > high {args["high"]:g}')
        if kind == 'normal' and args['std'] < 0:
            raise ConfigurationError(f'{where}: std must be >= 0, got {args["std"]:g}')
        out[str(name)] = Distribution(str(name), spec, kind, args)
    return out


def load(path: str) -> Dict[str, Distribution]:
    """Read and check a distributions file."""
    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ConfigurationError(f'cannot read the distributions file {path}: '
                                 f'{exc.strerror or exc}') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        where = getattr(exc, 'problem_mark', None)
        line = f' at line {where.line + 1}' if where is not None else ''
        raise ConfigurationError(f'{path}: not valid YAML{line}: '
                                 f'{getattr(exc, "problem", None) or exc}') from None
    return parse(data, str(path))


def sample_rng(seed: int, index: int, name: str) -> np.random.Generator:
    """The generator of one parameter of one sample."""
    return np.random.default_rng([int(seed), int(index), zlib.crc32(name.encode())])


def draw(dists: Mapping[str, Distribution], seed: int, index: int) -> Dict[str, Any]:
    """The bridge parameters of sample ``index``: one value per distribution, plus the seeds
    of the sample (``seed`` of the wall position, ``noise_seed`` of the sensor noise)."""
    values: Dict[str, Any] = {name: d.draw(sample_rng(seed, index, name))
                              for name, d in dists.items()}
    seeds = np.random.default_rng([int(seed), int(index)]).integers(0, 2 ** 31 - 1, 2)
    values['seed'] = int(seeds[0])
    values['noise_seed'] = int(seeds[1])
    return values


def names(dists: Mapping[str, Distribution]) -> List[str]:
    return list(dists)
