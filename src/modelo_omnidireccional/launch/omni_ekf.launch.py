"""The whole system on a full ROS 2 install: the simulator and the four nodes.

    ros2 launch modelo_omnidireccional omni_ekf.launch.py [use_sim:=true|false]
        [use_sim_time:=true|false] [pose_source:=odom|ekf] [params_file:=FILE]
        [real_time_factor:=X|max] [sync:=true|false] [rviz:=true] [map_to_odom:=static|ekf]
        [namespace:=NS] [frame_prefix:=PREFIX/] [robots:=1|2]

- use_sim (default true): start omni_sim_node, the stand-in for the course's CoppeliaSim scene.
  With use_sim:=false the scene or a robot provides the topics.
- use_sim_time (default: as use_sim): every node but the simulator runs on /clock. The course
  scene publishes /clock: use_sim:=false use_sim_time:=true there. use_sim_time:=false with the
  simulator needs sync:=false (a lock-step simulator waits for nodes on its clock).
- pose_source: the trajectory follower's pose (odom or ekf); empty (default) keeps the
  parameters files' value (odom).
- params_file: an extra ROS 2 parameters file applied to every node after its defaults
  (config/<node>.yaml); `node_name: ros__parameters:` or `/**: ros__parameters:` entries.
- real_time_factor: the simulator's; empty (default) keeps its parameters' value (1.0); with
  sync, max (or 0) runs as fast as the nodes answer.
- sync (default true): the simulator runs lock-step with the four nodes (it moves its clock
  only once they have processed everything up to it; README, "Lock-step simulation"); false:
  on wall time.
- rviz (default false): also start RViz with config/omni_ekf.rviz (refused where rviz2 is not
  installed, and with a namespace or a frame prefix: its layout shows the root's names).
- map_to_odom (default static): who publishes map -> odom. static: the start pose on
  /tf_static, from the simulator, as the course scene publishes it (odom -> base_link is the
  drifting odometry, so base_link and the laser drift in map; the EKF's pose is
  map -> base_link_ekf). ekf: the EKF publishes the REP-105 correction map -> odom on /tf (and
  map -> base_link_ekf beside it), starting from its initial_pose parameter, and the simulator
  none: base_link and the laser are where the filter says in any viewer; the simulator's truth
  is then map -> base_link_gt. Refused without the simulator (the scene publishes its own).
- namespace (default: the root): every node in it (r2: /r2/omni_odometry, /r2/robot/odometry,
  ...); /tf, /tf_static, /clock and the lock-step topics stay global.
- frame_prefix (default: the namespace's, r2/ for r2; none at the root): prepended to every
  robot frame (r2/odom, r2/base_link, r2/front_laser, r2/base_link_ekf), map stays shared, so
  robots share one TF tree.
- robots (default 1): 2 runs two robots in one simulated world, robot k's four nodes in
  NS/rk with frames PREFIX + rk/ (r1 laps the 4 m square, r2 the 2 m square inside it); each
  one's LiDAR sees the other's body. Needs the simulator; not with map_to_odom:=ekf or rviz.

It fails loudly: arguments that cannot run are refused in one line before any process starts
(the checks of `./omni up`, one table: modelo_omnidireccional.launching.CHECKS), and `ros2
launch` exits non-zero, with a line naming it, when any node exits with a non-zero status
(or has to be killed). If any node exits, the launch shuts down (as `./omni up` stops the
others); Ctrl-C stops every node and, when they all stop cleanly, exits 0. `./omni up` starts
the same set in environments without `launch`; both take their tables from the package.
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction, Shutdown
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

# The system's tables, one home for them: the package's (launching.py, from nodelogic/).
from modelo_omnidireccional.launching import (CONFIG_FILES, MAP_TO_ODOM,  # noqa: E402
                                              PACKAGE, POSE_SOURCES,
                                              RVIZ_CONFIG, RVIZ_PACKAGE,
                                              LaunchError, node_plan,
                                              options_from_launch_arguments)

# Launch argument -> (default, description). Empty: not given (see options_from_launch_arguments).
ARGUMENTS = {
    'use_sim': ('true', 'start omni_sim_node (false: the course scene or a robot)'),
    'use_sim_time': ('', 'nodes on /clock (empty: as use_sim; the course scene publishes '
                         '/clock: use_sim:=false use_sim_time:=true)'),
    'pose_source': ('', "trajectory follower's pose: " + ' or '.join(POSE_SOURCES)
                        + " (empty: the parameters files' value)"),
    'params_file': ('', 'extra parameters file applied to every node after its defaults'),
    'real_time_factor': ('', "simulator's real-time factor, X or max (empty: its default)"),
    'sync': ('true', 'lock-step simulation (false: the simulator on wall time)'),
    'rviz': ('false', 'also start RViz (refused where rviz2 is not installed)'),
    'map_to_odom': ('static', 'who publishes map -> odom: ' + ' or '.join(MAP_TO_ODOM)
                              + ' (static: the start pose, from the simulator as the course '
                                'scene does; ekf: the EKF, REP 105)'),
    'namespace': ('', 'namespace of every node, e.g. r2 (empty: the root)'),
    'frame_prefix': ('', "prefix of every robot frame, e.g. r2/ (empty: the namespace's, "
                         "none at the root)"),
    'robots': ('1', 'robots in one simulated world: 1, or 2 (each in namespace r1 / r2)'),
}


class NodeFailed(LaunchError):
    """A node of the system exited with a non-zero status: `ros2 launch` then exits 1."""


def _on_exit(executable):
    """On a node's exit: shut the launch down; a non-zero status raises, which is how launch
    (LaunchService.run) returns a non-zero code, after shutting down the others."""
    def on_exit(event, context):
        if event.returncode != 0:
            raise NodeFailed(f'{executable} exited with status {event.returncode}: the system '
                             'failed')
        return [Shutdown(reason=f'{executable} exited')]
    return on_exit


def _nodes(context, *args, **kwargs):
    # Every check runs before any action is returned: a refusal starts nothing.
    options = options_from_launch_arguments(
        {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS})
    share = get_package_share_directory(PACKAGE)
    actions = []
    for planned in node_plan(options):
        executable = planned.executable
        parameters = []
        defaults = os.path.join(share, 'config', CONFIG_FILES[executable])
        if os.path.isfile(defaults):
            parameters.append(defaults)
        if options.params_file:
            parameters.append(options.params_file)
        if planned.overrides:
            parameters.append(dict(planned.overrides))
        actions.append(Node(package=PACKAGE, executable=executable, output='screen',
                            emulate_tty=True, parameters=parameters,
                            namespace=planned.namespace,
                            on_exit=_on_exit(planned.label)))
    if options.rviz:
        actions.append(Node(package=RVIZ_PACKAGE, executable='rviz2', output='screen',
                            arguments=['-d', os.path.join(share, 'config', RVIZ_CONFIG)],
                            parameters=[{'use_sim_time': options.sim_time}]))
    return actions


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=description)
         for name, (default, description) in ARGUMENTS.items()]
        + [OpaqueFunction(function=_nodes)])
