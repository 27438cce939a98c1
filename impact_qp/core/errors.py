# SPDX-License-Identifier: BSD-3-Clause
"""One error hierarchy for the whole package (core and nodes)."""


class ImpactQPError(Exception):
    """Base class of every error raised on purpose by impact_qp."""


class ConfigurationError(ImpactQPError, ValueError):
    """A parameter, a file or a name given by the user is invalid."""


class UnknownRobotError(ConfigurationError):
    """A robot name or URDF path could not be resolved."""


class UnknownFrameError(ConfigurationError):
    """A frame name does not exist in the model."""


class InputError(ImpactQPError, ValueError):
    """A measurement (joint state, wrench) is malformed or not finite."""


class SolverError(ImpactQPError):
    """The QP solver failed; the problem is kept for a post-mortem."""

    def __init__(self, message, problem=None):
        super().__init__(message)
        self.problem = problem
