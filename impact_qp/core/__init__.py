# SPDX-License-Identifier: BSD-3-Clause
"""The control core of impact_qp: Pinocchio dynamics, the impact model, the constraint and task
rows named after the paper's equations, the QP and the controller step.

No ROS and no I/O beyond reading the robot's URDF: the nodes (:mod:`impact_qp.nodes`) and
the tools (experiment, summary, plots, bag) are built around it.
"""
