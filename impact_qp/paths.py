# SPDX-License-Identifier: BSD-3-Clause
"""Where the package's installed data (config/, launch/) lives, installed or in a checkout."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from impact_qp.core.errors import ConfigurationError

PACKAGE = 'impact_qp'


def share_dir() -> Path:
    """The source checkout when running from one, else share/impact_qp of an ament prefix."""
    checkout = Path(__file__).resolve().parent.parent
    if (checkout / 'package.xml').is_file() and (checkout / 'config').is_dir():
        return checkout
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    for prefix in prefixes:
        cand = Path(prefix) / 'share' / PACKAGE
        if (cand / 'config').is_dir():
            return cand
    raise ConfigurationError('cannot find the impact_qp config directory (looked in '
                             f'{", ".join(prefixes)} and {checkout})')


def config_file(name: str) -> Path:
    """A file of config/, with a clear error listing what exists."""
    cfg = share_dir() / 'config'
    path = cfg / name
    if not path.is_file():
        have = ', '.join(sorted(p.name for p in cfg.glob('*.yaml')))
        raise ConfigurationError(f'no config file {name!r} in {cfg} (have: {have})')
    return path
