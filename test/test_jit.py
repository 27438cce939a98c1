# SPDX-License-Identifier: BSD-3-Clause
"""The compiled step's cache (core/jit.py) where the package directory is read-only."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PROBE = ('import json; from impact_qp.core.config import ControllerConfig; '
         'from impact_qp.core import controller; '
         "ctl = controller.ImpactController(ControllerConfig(robot='ur5')); "
         'print(json.dumps([ctl.compile_time_s, controller.__file__]))')


def test_a_read_only_package_caches_its_kernels_in_the_user_cache(tmp_path):
    """The package on a read-only bind mount (a private mount namespace): numba keeps the
    compiled kernels in the user's cache directory, and the next process loads them."""
    unshare = shutil.which('unshare')
    if unshare is None or os.geteuid() != 0:
        pytest.skip('needs unshare and root for a read-only bind mount')
    package, home = tmp_path / 'ro', tmp_path / 'home'
    shutil.copytree(ROOT / 'impact_qp', package / 'impact_qp',
                    ignore=shutil.ignore_patterns('__pycache__'))
    home.mkdir()
    env = {k: v for k, v in os.environ.items()
           if k not in ('XDG_CACHE_HOME', 'NUMBA_CACHE_DIR', 'NUMBA_DISABLE_JIT')}
    env.update(HOME=str(home), PYTHONPATH=str(package))
    probe = f'{sys.executable} -c "{PROBE}"'
    script = (f'mount --bind {package} {package} && mount -o remount,bind,ro {package} && '
              f'! touch {package}/written 2>/dev/null && {probe} && {probe}')
    proc = subprocess.run([unshare, '-m', 'sh', '-c', script], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=900)
    if proc.returncode != 0 and 'mount' in proc.stderr:
        pytest.skip(f'no read-only bind mount here: {proc.stderr.strip()[-200:]}')
    assert proc.returncode == 0, proc.stderr[-3000:]
    (first, source), (second, _) = (json.loads(line) for line in proc.stdout.splitlines())
    print(f'compile {first:.2f} s, then loaded in {second:.2f} s')
    assert source.startswith(str(package))
    assert not list(package.rglob('*.nbi'))
    assert list((home / '.cache' / 'numba').rglob('*.nbi'))
    assert second < first


def test_no_step_compiles_a_kernel_after_the_controller_is_built():
    """Live changes to every path a kernel serves (the generic QP, the printed (16)-(17), the
    robust form off and on, another jump model, other tasks) find their kernels compiled."""
    import numpy as np

    from impact_qp.core import (constraints, controller, impact_model, jit, link_geometry, qp,
                                robot_model, tasks)
    from impact_qp.core.config import ControllerConfig
    if not jit.COMPILED:
        pytest.skip('NUMBA_DISABLE_JIT is set')

    def signatures():
        return {f'{module.__name__}.{name}': len(fn.signatures)
                for module in (constraints, controller, impact_model, link_geometry, qp,
                               robot_model, tasks)
                for name, fn in vars(module).items() if hasattr(fn, 'signatures')}
    ctl = controller.ImpactController(ControllerConfig(robot='ur5'))
    before = signatures()
    q, dq, k = ctl.model.neutral(), np.zeros(ctl.n), 0
    for change in ({}, {'formulation': 'generic'}, {'literal_eq16_17': True},
                   {'formulation': 'impact-aware'}, {'robust': False}, {'robust': True},
                   {'jump_model': 'frictionless'},
                   {'approach_tasks': ['posture', 'plane', 'orientation', 'impulse',
                                       'normal_velocity']}):
        ctl.configure(**change)
        for _ in range(3):
            out = ctl.step(k * 0.005, q, dq, [0.0, 0.0, 1.0] if k % 2 else None)
            q, dq, k = q + 0.005 * dq, dq + 0.005 * out.ddq, k + 1
    assert signatures() == before
