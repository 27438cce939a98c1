"""Launch the simulation bridge, the impact-aware controller and the recorder.

ros2 launch impact_qp impact_qp.launch.py scenario:=stabilization formulation:=impact-aware
Arguments: scenario (feasibility | stabilization | max_impulse: a file of share/impact_qp/config),
params_file (overrides the scenario file), formulation, record (true/false), bag (output dir).
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node


def generate_launch_description():
    share = get_package_share_directory('impact_qp')
    scenario = LaunchConfiguration('scenario')
    default_params = PythonExpression([
        "'", os.path.join(share, 'config', ''), "' + '", scenario, "'.replace('-', '_') + "
        "'.yaml'"])
    params_file = LaunchConfiguration('params_file')
    return LaunchDescription([
        DeclareLaunchArgument('scenario', default_value='stabilization',
                              description='feasibility | stabilization | max_impulse'),
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameter YAML keyed by node name'),
        DeclareLaunchArgument('formulation', default_value='impact-aware',
                              description='generic | impact-aware'),
        DeclareLaunchArgument('record', default_value='true', description='record a bag'),
        DeclareLaunchArgument('bag', default_value='impact_qp_bag',
                              description='bag output directory'),
        Node(package='impact_qp', executable='sim_bridge', name='sim_bridge', output='screen',
             parameters=[params_file, {'use_sim_time': False}]),
        Node(package='impact_qp', executable='controller', name='impact_qp_controller',
             output='screen',
             parameters=[params_file, {'use_sim_time': True,
                                       'formulation': LaunchConfiguration('formulation')}]),
        Node(package='impact_qp', executable='recorder', name='impact_qp_recorder',
             output='screen', condition=IfCondition(LaunchConfiguration('record')),
             parameters=[{'use_sim_time': True, 'output': LaunchConfiguration('bag')}]),
    ])
