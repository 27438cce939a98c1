# SPDX-License-Identifier: BSD-3-Clause
"""Physics engines of the simulation bridge, one interface (:class:`base.Engine`).

``pybullet`` (the default, :mod:`.bullet`), ``dart`` (dartpy, :mod:`.dart`) and ``mujoco``
(:mod:`.mujoco`); each backend is imported only when a world asks for it.
"""

from __future__ import annotations

import importlib

from impact_qp.names import ENGINES

__all__ = ['ENGINES', 'engine_class', 'make_engine']
_MODULES = {'pybullet': ('sim_bridge.engines.bullet', 'BulletEngine'),
            'dart': ('sim_bridge.engines.dart', 'DartEngine'),
            'mujoco': ('sim_bridge.engines.mujoco', 'MujocoEngine')}


def engine_class(name: str):
    """The backend class of engine ``name`` (one of :data:`ENGINES`)."""
    from impact_qp.core.errors import ConfigurationError
    if name not in _MODULES:
        raise ConfigurationError(f'engine must be one of {", ".join(ENGINES)}, got {name!r}')
    module, cls = _MODULES[name]
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError as exc:
        raise ConfigurationError(f'engine {name!r} needs a package that is not installed: '
                                 f'{exc} (pip install -r requirements.txt)') from exc


def make_engine(config, spec, dt: float, wall_quat):
    """A backend for ``config.engine`` holding the arm of ``spec`` and the wall."""
    return engine_class(getattr(config, 'engine', 'pybullet'))(config, spec, dt, wall_quat)
