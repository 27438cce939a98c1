"""impact_qp: impact-aware task-space QP control (Wang & Kheddar, RSS 2019).

The core (everything outside ``impact_qp.nodes``) imports no ROS.
"""

__version__ = '0.1.0'
