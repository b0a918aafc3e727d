"""The whole system on a full ROS 2 install: the simulator and the four nodes.

    ros2 launch modelo_omnidireccional omni_ekf.launch.py [use_sim:=true|false]
        [pose_source:=odom|ekf] [params_file:=FILE] [real_time_factor:=X|max] [sync:=true|false]
        [rviz:=true]

- use_sim (default true): start omni_sim_node (the stand-in for the course's CoppeliaSim scene,
  which publishes /clock) and run every other node with use_sim_time. With use_sim:=false the
  scene or a robot provides the topics and the nodes run on wall time.
- pose_source: the trajectory follower's pose (odom or ekf); empty (default) keeps the
  parameters files' value (odom).
- params_file: an extra ROS 2 parameters file applied to every node after its defaults
  (config/<node>.yaml); `node_name: ros__parameters:` or `/**: ros__parameters:` entries.
- real_time_factor: the simulator's; empty (default) keeps its parameters' value (1.0); with
  sync, max (or 0) runs as fast as the nodes answer.
- sync (default true): the simulator runs lock-step with the four nodes (it moves its clock
  only once they have processed everything up to it; README, "Lock-step simulation"); false:
  on wall time.
- rviz (default false): also start RViz with config/omni_ekf.rviz.

If any node exits, the launch shuts down (as `./omni up` stops the others). `./omni up` starts
the same set in environments without `launch` (modelo_omnidireccional/launching.py); keep the
two in step by taking its tables from the package (modelo_omnidireccional.launching).
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

# The system's tables, one home for them: the package's (launching.py, from nodelogic/).
from modelo_omnidireccional.launching import (CONFIG_FILES, NODE_NAMES, NODES,  # noqa: E402
                                              PACKAGE, POSE_SOURCE_NODES, POSE_SOURCES,
                                              SIMULATOR)

RVIZ_CONFIG = 'omni_ekf.rviz'


def _flag(context, name):
    value = LaunchConfiguration(name).perform(context).strip().lower()
    if value in ('true', '1', 'yes', 'on'):
        return True
    if value in ('false', '0', 'no', 'off'):
        return False
    raise ValueError(f'launch argument {name} must be true or false, got {value!r}')


def _text(context, name):
    return LaunchConfiguration(name).perform(context).strip()


def _nodes(context, *args, **kwargs):
    share = get_package_share_directory(PACKAGE)
    use_sim = _flag(context, 'use_sim')
    pose_source = _text(context, 'pose_source')
    params_file = _text(context, 'params_file')
    rtf = _text(context, 'real_time_factor')
    sync = _flag(context, 'sync')
    if pose_source and pose_source not in POSE_SOURCES:
        raise ValueError(f'pose_source must be one of {POSE_SOURCES}, got {pose_source!r}')
    if params_file and not os.path.isfile(params_file):
        raise ValueError(f'params_file {params_file} does not exist')
    if rtf and not use_sim:
        raise ValueError('real_time_factor needs the simulator (use_sim:=true)')
    real_time_factor = (0.0 if rtf == 'max' else float(rtf)) if rtf else None
    if real_time_factor is not None and not (real_time_factor > 0 or
                                             (real_time_factor == 0 and sync)):
        raise ValueError(f'real_time_factor must be positive (or max with sync), got {rtf}')

    actions = []
    for executable in ([SIMULATOR] if use_sim else []) + list(NODES):
        parameters = []
        defaults = os.path.join(share, 'config', CONFIG_FILES[executable])
        if os.path.isfile(defaults):
            parameters.append(defaults)
        if params_file:
            parameters.append(os.path.abspath(params_file))
        overrides = {}
        if executable == SIMULATOR:
            # The simulator is the clock: it always runs on wall time.
            if real_time_factor is not None:
                overrides['real_time_factor'] = real_time_factor
            overrides['sync'] = sync
            if sync:
                overrides['sync_nodes'] = [NODE_NAMES[exe] for exe in NODES]
        elif use_sim:
            overrides['use_sim_time'] = True
        if pose_source and executable in POSE_SOURCE_NODES:
            overrides['pose_source'] = pose_source
        if overrides:
            parameters.append(overrides)
        actions.append(Node(package=PACKAGE, executable=executable, output='screen',
                            emulate_tty=True, parameters=parameters,
                            on_exit=Shutdown(reason=f'{executable} exited')))
    if _flag(context, 'rviz'):
        actions.append(Node(package='rviz2', executable='rviz2', output='screen',
                            arguments=['-d', os.path.join(share, 'config', RVIZ_CONFIG)],
                            parameters=[{'use_sim_time': use_sim}]))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument('use_sim', default_value='true',
                              description='start omni_sim_node and run the nodes on its /clock'),
        DeclareLaunchArgument('pose_source', default_value='',
                              description="trajectory follower's pose: odom or ekf (empty: the "
                                          "parameters files' value)"),
        DeclareLaunchArgument('params_file', default_value='',
                              description='extra parameters file applied to every node after '
                                          'its defaults'),
        DeclareLaunchArgument('real_time_factor', default_value='',
                              description="simulator's real-time factor (empty: its default)"),
        DeclareLaunchArgument('sync', default_value='true',
                              description='lock-step simulation (false: the simulator on wall '
                                          'time)'),
        DeclareLaunchArgument('rviz', default_value='false', description='also start RViz'),
        OpaqueFunction(function=_nodes),
    ])
