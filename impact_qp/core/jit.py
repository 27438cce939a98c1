# SPDX-License-Identifier: BSD-3-Clause
"""The step's compiled kernels: numba's ``njit`` on the functions that hold the arithmetic.

A kernel is the one source of its equation: the function the controller calls is the function
numba compiles, and with ``NUMBA_DISABLE_JIT=1`` in the environment (read by numba when it is
first imported) the same code runs as plain Python, the reference that
``test/test_assembly.py`` compares the compiled step against. Kernels take and write arrays
only (the callers pass preallocated outputs: no per-step allocation) and are compiled at their
first call, then cached on disk (``cache=True``): next to this package's sources, or, where
those are read-only, in numba's per-user cache directory (``NUMBA_CACHE_DIR`` moves it).
"""

from __future__ import annotations

import math

import numba

#: True when numba compiles the kernels (False under NUMBA_DISABLE_JIT=1).
COMPILED = not numba.config.DISABLE_JIT


def kernel(fn):
    """``fn`` compiled by numba (IEEE arithmetic, no fastmath), cached on disk."""
    return numba.njit(cache=True, nogil=True)(fn)


@kernel
def all_finite(a):
    """True when every entry of the 1-D array ``a`` is finite."""
    for i in range(a.shape[0]):
        if not math.isfinite(a[i]):
            return False
    return True


def main() -> None:
    """Compile the step's kernels into numba's cache (or load them): a UR5 controller built
    once (``python -m impact_qp.core.jit``; scripts/run.sh runs it when it sets up .venv)."""
    from impact_qp.core.config import ControllerConfig
    from impact_qp.core.controller import ImpactController
    ctl = ImpactController(ControllerConfig(robot='ur5'))
    print(f'impact_qp: the controller step compiled in {ctl.compile_time_s:.1f} s '
          f'(numba, cached on disk)')


if __name__ == '__main__':
    main()
