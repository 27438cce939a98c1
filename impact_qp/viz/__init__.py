# SPDX-License-Identifier: BSD-3-Clause
"""Seeing a run: the robot description for viewers, TF in the bag, markers and the video.

Modules, one concern each (none imports rclpy):

``urdf``
    Mesh URIs a viewer resolves (``package://``, ``file://``) and back to local paths; the
    links, joints and visuals of a URDF.
``markers``
    The ``visualization_msgs/MarkerArray`` of one instant of the simulated scene.
``tf_message``
    ``tf2_msgs/msg/TFMessage`` without a tf2_msgs install: its definition as rosbag2 stores
    it, its REP-2011 type hash and its CDR encoding (mcap's ros2 serializer).
``bag_tf``
    ``impact_qp bag-tf BAG``: ``/tf`` and ``/tf_static`` from ``/joint_states`` with
    Pinocchio's forward kinematics, written into the bag.
``render``
    ``impact_qp render BAG``: the bag replayed in a headless pybullet, as MP4, GIF or WebP.

The bridge's side (its publishers, the scene read from pybullet) is in
``sim_bridge/viz_outputs.py`` and ``sim_bridge/scene.py``. Users' documentation:
docs/visualize.md.
"""
