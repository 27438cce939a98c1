# SPDX-License-Identifier: BSD-3-Clause
"""impact_qp: impact-aware task-space QP control (Wang & Kheddar, RSS 2019).

Layout: :mod:`impact_qp.core` (the controller; no ROS), :mod:`impact_qp.nodes` (the ROS
nodes: controller, recorder) and, at the top level, the tools that run and evaluate it
(experiment, sweep, soak, summary, report, plot, bag, direct, cli). docs/architecture.md.
"""

__version__ = '0.1.0'
