# SPDX-License-Identifier: BSD-3-Clause
"""Names shared by the experiment runner and the modules that read its results.

The ROS node names of one experiment and the runner's error live here, apart from
:mod:`impact_qp.experiment`, so that :mod:`impact_qp.summary` (which the runner calls) does
not import the runner back. :mod:`impact_qp.experiment` re-exports them.
"""

from impact_qp.core.errors import ImpactQPError

CONTROLLER = 'impact_qp_controller'
BRIDGE = 'sim_bridge'
RECORDER = 'impact_qp_recorder'


class ExperimentError(ImpactQPError):
    """A node died, timed out or produced no report; the message says which and why."""


# The physics engines of the simulation bridge (its parameter engine; sim_bridge.engines).
ENGINES = ('pybullet', 'dart', 'mujoco')
