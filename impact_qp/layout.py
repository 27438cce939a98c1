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
    """Named column blocks of x for an arm with n joints and N_c friction-cone generators."""

    n: int
    n_generators: int

    @property
    def size(self) -> int:
        return 2 * self.n + self.n_generators

    @property
    def ddq(self) -> slice:
        return slice(0, self.n)

    @property
    def dq_jump(self) -> slice:
        return slice(self.n, 2 * self.n)

    @property
    def lam(self) -> slice:
        return slice(2 * self.n, 2 * self.n + self.n_generators)

    def zeros(self, rows: int) -> np.ndarray:
        """A rows × size zero block to fill column slices into."""
        return np.zeros((rows, self.size))

    def split(self, x: np.ndarray):
        """(q̈, δq̇, λ) views of a solution vector."""
        return x[self.ddq], x[self.dq_jump], x[self.lam]
