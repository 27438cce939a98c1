# SPDX-License-Identifier: BSD-3-Clause
"""Launch the simulation bridge, the impact-aware controller and the recorder.

ros2 launch impact_qp impact_qp.launch.py scenario:=stabilization formulation:=impact-aware
Arguments: scenario (feasibility | stabilization | max_impulse: a file of share/impact_qp/config),
params_file (overrides the scenario file), formulation, record (true/false), bag (output dir),
and the robot's description, given once for both nodes under the parameter names (empty = the
file's): robot, contact_frame, contact_offset, tool_axis, gravity, torque_limit, e.g.
``robot:=/path/arm.urdf contact_frame:=tool0 tool_axis:='[1.0, 0.0, 0.0]'``; engine (the
bridge's physics engine: pybullet | dart | mujoco, empty = the params file's).

With record:=true the recorder records every topic it discovers, and the bridge and the
controller wait until it is subscribed and matched on each of their outputs before they step or
answer (min_subscribers, wait_for_subscriber), as ``impact_qp experiment`` does: the bag then
starts with the first control step.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node

import yaml

from impact_qp.experiment import RECORDER, SHARED_PARAMETERS

# What the bridge and the controller get when a recorder runs: hold until it has matched.
WAIT_FOR_RECORDER = {'min_subscribers': 1, 'wait_for_subscriber': RECORDER}


# The robot description arguments: the shared parameters but the control rate (the
# scenario file's).
DESCRIPTION = tuple(name for name in SHARED_PARAMETERS if name != 'control_rate_hz')


def _description(context):
    """{name: value} of the description arguments that were given (YAML values)."""
    out = {}
    for name in DESCRIPTION:
        text = LaunchConfiguration(name).perform(context).strip()
        if text:
            value = yaml.safe_load(text)
            if isinstance(value, list):
                value = [float(v) for v in value]
            out[name] = value
    return out


def _bridge_and_controller(params_file, condition, extra):
    """The two nodes, started under ``condition``, with the parameters ``extra`` and the
    robot description given as launch arguments added (the same values for both)."""
    def nodes(context):
        shared = _description(context)
        engine = LaunchConfiguration('engine').perform(context).strip()
        bridge_only = {'engine': engine} if engine else {}
        return [
            Node(package='impact_qp', executable='sim_bridge', name='sim_bridge',
                 output='screen', condition=condition,
                 parameters=[params_file, {'use_sim_time': False, **extra, **shared,
                                           **bridge_only}]),
            Node(package='impact_qp', executable='controller', name='impact_qp_controller',
                 output='screen', condition=condition,
                 parameters=[params_file, {'use_sim_time': True,
                                           'formulation': LaunchConfiguration('formulation'),
                                           **extra, **shared}]),
        ]
    return [OpaqueFunction(function=nodes)]


def generate_launch_description():
    share = get_package_share_directory('impact_qp')
    scenario = LaunchConfiguration('scenario')
    default_params = PythonExpression([
        "'", os.path.join(share, 'config', ''), "' + '", scenario, "'.replace('-', '_') + "
        "'.yaml'"])
    params_file = LaunchConfiguration('params_file')
    record = LaunchConfiguration('record')
    return LaunchDescription([
        DeclareLaunchArgument('scenario', default_value='stabilization',
                              description='feasibility | stabilization | max_impulse'),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter YAML keyed by node name'),
        DeclareLaunchArgument('formulation', default_value='impact-aware',
                              description='generic | impact-aware'),
        DeclareLaunchArgument('record', default_value='true', description='record a bag'),
        DeclareLaunchArgument('engine', default_value='', description='physics engine of the '
                              'bridge: pybullet | dart | mujoco (empty = the params file)'),
        DeclareLaunchArgument('bag', default_value='impact_qp_bag',
                              description='bag output directory'),
        *[DeclareLaunchArgument(name, default_value='', description=f'{name} for both nodes '
                                '(empty = the params file)') for name in DESCRIPTION],
        *_bridge_and_controller(params_file, IfCondition(record), WAIT_FOR_RECORDER),
        *_bridge_and_controller(params_file, UnlessCondition(record), {}),
        Node(package='impact_qp', executable='recorder', name=RECORDER, output='screen',
             condition=IfCondition(record),
             parameters=[{'use_sim_time': True, 'output': LaunchConfiguration('bag')}]),
    ])
