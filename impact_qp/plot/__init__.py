# SPDX-License-Identifier: BSD-3-Clause
"""The paper's figures (Wang & Kheddar, RSS 2019, Sec. VI, Figs. 3-8) drawn from a recorded bag.

:func:`plot_bag` reads one rosbag2 MCAP bag directory (``metadata.yaml`` and ``<name>_0.mcap``)
with the ``mcap`` reader and the ``mcap_ros2`` decoder (the message definitions stored in the
file; no ROS import), and writes four PNG figures:

``contact_velocity.png`` (Figs. 3 and 5)
    The contact normal velocity v_n [m/s] (> 0 approaching) from the controller status, with the
    simulator's measured v_n before and after each impact.
``joint_torques.png`` (Figs. 4 and 6)
    One subplot per joint: the applied torque (``/joint_states`` effort, solid), the predicted
    impulsive torque δτ (dashed), its bounds ±δτ_max (dotted) and the measured impulsive torque
    of each impact (markers).
``contact_force.png`` (Fig. 7)
    The measured normal contact force nᵀf [N] (wrench topic), the desired force f* and the
    normal component nᵀf_QP of the force the QP assigned.
``impulsive_force.png`` (Fig. 8)
    The measured normal force at the recorded resolution, with the average impulsive force
    f̄ = nᵀΠ/δt of each impact annotated in N.

Every time axis is the simulated time (message header stamps, the status ``t``, the impact
``t_s``), never the log time. Impact instants are shaded light red on every axis; a span is
δt wide (the impact's ``impact_duration_s``) but at least 0.6 % of the plotted time range, so
it stays visible. Missing topics, bags without an impact or without contact, and reduced
fallback status messages never raise: the figure is still written, the empty series is noted
in its title.

Sign conventions: the wrench is the force the wall exerts on the robot in world axes and the
normal n is the wall's outward normal, towards the robot, so nᵀf > 0 while pushing.

Modules: :mod:`impact_qp.plot.series` reads the bag and extracts the series (:func:`read_bag`,
:class:`BagData`, :func:`resolve_normal`); :mod:`impact_qp.plot.figures` draws the figures
(:func:`plot_bag`, :func:`main`, also ``python -m impact_qp.plot``).
"""

# Every public name of the former single module impact_qp/plot.py stays importable from here.
from impact_qp.plot.figures import (  # noqa: F401
    CONTACT_FORCE_N, DEFAULT_IMPACT_DURATION_S, DPI, FIGURES, IMPACT_COLOR, main,
    MIN_SPAN_FRACTION, plot_bag, Series, TIME_LABEL)
from impact_qp.plot.series import (  # noqa: F401
    _reorder, BagData, DEFAULT_NORMAL, IMPACTS_TOPIC, JOINT_STATES_TOPIC, read_bag,
    resolve_normal, STATUS_TOPIC, TOPICS, WRENCH_TOPIC)

__all__ = [
    'BagData',
    'DEFAULT_NORMAL',
    'FIGURES',
    'main',
    'plot_bag',
    'read_bag',
    'resolve_normal',
]
