# SPDX-License-Identifier: BSD-3-Clause
"""A small bag of a real approach and impact, written without DDS (for the viewer tests).

The core controller (stabilization scenario) and the pybullet world run in one process, as
``impact_qp.direct`` does; each control step is written the way the experiment's recorder
stores it: ``/robot_description`` (the bridge's text), ``/joint_states``, the wrench, the
controller status (the fields the viewers read), ``/sim_bridge/impacts`` and the bridge's
``/impact_qp/markers`` at 30 Hz of sim time, log time = sim time.
"""

import json
from pathlib import Path
from typing import Any, Dict

import numpy as np

from impact_qp.bag import BagWriter
from impact_qp.core.config import ControllerConfig, PARAMS_BY_NAME
from impact_qp.core.controller import ImpactController
from impact_qp.core.params import load_param_file
from impact_qp.paths import config_file
from impact_qp.viz.markers import MarkerBuilder, predicted_impulsive_force

TOPICS = {
    '/robot_description': 'std_msgs/msg/String',
    '/joint_states': 'sensor_msgs/msg/JointState',
    '/force_torque_sensor_broadcaster/wrench': 'geometry_msgs/msg/WrenchStamped',
    '/impact_qp_controller/status': 'std_msgs/msg/String',
    '/sim_bridge/impacts': 'std_msgs/msg/String',
    '/impact_qp/markers': 'visualization_msgs/msg/MarkerArray',
}


def _stamp(ns: int):
    from builtin_interfaces.msg import Time
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def write_direct_bag(bag_dir: Path, duration: float = 1.0,
                     wall_distance: float = 0.06) -> Dict[str, Any]:
    """Run ``duration`` s of sim time and write the bag; returns what the tests compare
    against: the URDF, the joint names, the joint states (stamp ns, q) and the impacts."""
    from geometry_msgs.msg import WrenchStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String

    from sim_bridge.scene import SceneReader
    from sim_bridge.world import SimWorld, WorldConfig

    scenario = str(config_file('stabilization.yaml'))
    ctl_params = load_param_file(scenario, 'impact_qp_controller')
    config = ControllerConfig(**{k: v for k, v in ctl_params.items() if k in PARAMS_BY_NAME})
    world = SimWorld(WorldConfig(robot='ur5', wall_normal=tuple(config.wall_normal),
                                 wall_distance=wall_distance, physics_rate_hz=1000.0))
    writer = BagWriter(str(bag_dir))
    try:
        for topic, type_name in TOPICS.items():
            writer.add_topic(topic, type_name)
        scene = SceneReader(world)
        builder = MarkerBuilder(scene.tree.visuals)
        controller = ImpactController(config)
        ratio = int(round(1000.0 / config.control_rate_hz))
        period_ns = int(round(1e9 / 30.0))
        next_marker = 0
        writer.write('/robot_description', serialize_message(String(data=scene.urdf_text)), 0)
        states, impacts = [], []
        for _ in range(int(round(duration * config.control_rate_hz))):
            ns = int(world.time_ns)
            q, dq = world.state()
            force, torque = world.contact_wrench()
            wrench = WrenchStamped()
            wrench.header.stamp, wrench.header.frame_id = _stamp(ns), 'world'
            (wrench.wrench.force.x, wrench.wrench.force.y,
             wrench.wrench.force.z) = (float(v) for v in force)
            writer.write('/force_torque_sensor_broadcaster/wrench', serialize_message(wrench),
                         ns)
            js = JointState(name=list(world.joint_names), position=q.tolist(),
                            velocity=dq.tolist())
            js.header.stamp = _stamp(ns)
            writer.write('/joint_states', serialize_message(js), ns)
            states.append((ns, q.copy()))
            out = controller.step(world.time, q, dq, force)
            status = {'t': out.t, 'status': out.status, 'phase': out.phase,
                      'joints': list(world.joint_names),
                      'predicted_dtau': out.predicted_dtau.tolist(),
                      'normal_velocity': out.normal_velocity,
                      'wall_normal': list(config.wall_normal)}
            writer.write('/impact_qp_controller/status',
                         serialize_message(String(data=json.dumps(status))), ns)
            if ns >= next_marker:
                next_marker = (ns // period_ns + 1) * period_ns
                force = predicted_impulsive_force(status, world.joint_names,
                                                  world.contact_jacobian())
                predicted = None if force is None else force * config.impact_duration_s
                writer.write('/impact_qp/markers',
                             serialize_message(builder.marker_array(scene.state(predicted))),
                             ns)
            result = world.step(out.tau, ratio)
            for event in result.new_impacts:
                record = event.to_dict()
                impacts.append(record)
                writer.write('/sim_bridge/impacts',
                             serialize_message(String(data=json.dumps(record))),
                             int(world.time_ns))
        return {'urdf': scene.urdf_text, 'joint_names': list(world.joint_names),
                'states': states, 'impacts': impacts, 'wall_id': world.wall,
                'n': np.asarray(config.wall_normal, float)}
    finally:
        writer.close()
        world.close()
