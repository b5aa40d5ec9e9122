"""
Launch the wirebonder_ff node set: plant_simulator, controller and ilc_learner.

The node list is :data:`wirebonder_ff.processes.NODE_NAMES`, the one the reproduce
driver, the benchmarks and the tests start too.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from wirebonder_ff.processes import NODE_NAMES


def generate_launch_description():
    """Start the three nodes with one parameters file, in an optional namespace."""
    default_params = os.path.join(get_package_share_directory('wirebonder_ff'), 'config',
                                  'wirebonder_ff.yaml')
    params = LaunchConfiguration('params_file')
    namespace = LaunchConfiguration('namespace')
    nodes = [Node(package='wirebonder_ff', executable=name, name=name, namespace=namespace,
                  parameters=[params], output='screen')
             for name in NODE_NAMES]
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=default_params,
                              description='parameters file (node: ros__parameters form)'),
        DeclareLaunchArgument('namespace', default_value='',
                              description='namespace of this axis, e.g. axis_x'),
        *nodes,
    ])
