# SPDX-License-Identifier: BSD-3-Clause
"""The error of the bag package."""

from impact_qp.core.errors import ImpactQPError


class BagError(ImpactQPError):
    """A bag cannot be written, read, recovered or described."""
