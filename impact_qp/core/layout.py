# SPDX-License-Identifier: BSD-3-Clause
"""The decision vector x = [q̈(t_k), δq̇(t_{k+1}), λ(t_k)] of the impact-aware QP (23).

The same layout serves the generic QP (10): there δq̇ is still predicted by (22) (for reporting
the impulsive torques that *would* follow an impact) but not constrained, so both formulations
keep one dimension and proxsuite can be initialised once and warm-started.

Sign convention (proxsuite's, written once): minimise ½ xᵀ H x + gᵀ x subject to A x = b and
l ≤ C x ≤ u.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# Bounds at or beyond this magnitude mean "no bound" (inactive rows keep their place).
INF = 1e20


@dataclasses.dataclass(frozen=True)
class Layout:
    """Named column blocks of x for an arm with n joints and N_c friction-cone generators.

    Attributes (derived): ``size`` = 2n + N_c; slices ``ddq``, ``dq_jump``, ``lam``; ``eye`` the
    n×n identity (shared, never to be written to).
    """

    n: int
    n_generators: int
    size: int = dataclasses.field(init=False)
    ddq: slice = dataclasses.field(init=False)
    dq_jump: slice = dataclasses.field(init=False)
    lam: slice = dataclasses.field(init=False)
    eye: np.ndarray = dataclasses.field(init=False, repr=False, compare=False)
    _constants: dict = dataclasses.field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n, nc = self.n, self.n_generators
        object.__setattr__(self, 'size', 2 * n + nc)
        object.__setattr__(self, 'ddq', slice(0, n))
        object.__setattr__(self, 'dq_jump', slice(n, 2 * n))
        object.__setattr__(self, 'lam', slice(2 * n, 2 * n + nc))
        eye = np.eye(n)
        eye.setflags(write=False)
        object.__setattr__(self, 'eye', eye)
        object.__setattr__(self, '_constants', {})

    def zeros(self, rows: int) -> np.ndarray:
        """A rows × size zero block to fill column slices into."""
        return np.zeros((rows, self.size))

    def constant(self, key, build) -> np.ndarray:
        """``build()`` evaluated once per hashable ``key``, returned read-only afterwards.

        For the blocks of constraint and task rows that depend only on the layout and the
        periods (identities scaled by Δt, ±inf bounds): rebuilding them every control step was
        a measurable part of the 1 kHz budget.
        """
        arr = self._constants.get(key)
        if arr is None:
            arr = np.array(build())
            arr.setflags(write=False)
            self._constants[key] = arr
        return arr

    def block_rows(self, rows: int, **blocks) -> np.ndarray:
        """A rows × size matrix, zero but for the named column blocks (ddq, dq_jump, lam)."""
        out = np.zeros((rows, self.size))
        for name, value in blocks.items():
            out[:, getattr(self, name)] = value
        return out

    def split(self, x: np.ndarray):
        """(q̈, δq̇, λ) views of a solution vector."""
        return x[self.ddq], x[self.dq_jump], x[self.lam]
