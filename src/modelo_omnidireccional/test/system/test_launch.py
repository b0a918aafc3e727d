"""The launch file and ./omni up refuse the same runs, from one table (launching.CHECKS); the
real `ros2 launch` (where launch_ros is importable) starts the lap, stops cleanly on Ctrl-C,
refuses a bad run before any process starts and exits non-zero when a node does."""
from __future__ import annotations

import dataclasses
import importlib.util
import os
import shutil
import signal
import subprocess

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Int32

from modelo_omnidireccional import launching

from .test_up import (SYSTEM, Graph, Watch, alive, check_namespaced_graph,  # noqa: F401
                      children_of, graph, needs_every_node, node_names, omni_up, spawn,
                      stopped_output, wait_until)

MISSING_FILE = '/nonexistent/omni-launch-test/params.yaml'
# A parameters file keyed by a bare node name, as for the root namespace.
BARE_KEYS = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'data',
                         'bare_node_keys.yaml')

# Check name -> (SystemOptions fields, the launch file's arguments, ./omni up's arguments or None
# where ./omni up has no such option or argparse refuses it first). Every check needs one.
EXAMPLES = {
    'pose_source': ({'pose_source': 'gps'}, {'pose_source': 'gps'}, None),
    'map_to_odom': ({'map_to_odom': 'gps'}, {'map_to_odom': 'gps'}, None),
    'map_to_odom_ekf_needs_sim': ({'map_to_odom': 'ekf', 'use_sim': False},
                                  {'map_to_odom': 'ekf', 'use_sim': 'false'},
                                  ('--map-to-odom', 'ekf', '--no-sim')),
    'params_file': ({'params_file': MISSING_FILE}, {'params_file': MISSING_FILE},
                    ('--params', MISSING_FILE)),
    'real_time_factor_needs_sim': ({'real_time_factor': 2.0, 'use_sim': False},
                                   {'real_time_factor': '2', 'use_sim': 'false'},
                                   ('--rtf', '2', '--no-sim')),
    'real_time_factor_range': ({'real_time_factor': float('inf')}, {'real_time_factor': 'inf'},
                               ('--rtf', 'inf')),
    'real_time_factor_max_needs_sync': ({'real_time_factor': 0.0, 'sync': False},
                                        {'real_time_factor': 'max', 'sync': 'false'},
                                        ('--rtf', 'max', '--no-sync')),
    'lockstep_needs_sim_time': ({'use_sim_time': False}, {'use_sim_time': 'false'},
                                ('--no-sim-time',)),
    'namespace': ({'namespace': '2r'}, {'namespace': '2r'}, ('--namespace', '2r')),
    'frame_prefix': ({'frame_prefix': 'r2'}, {'frame_prefix': 'r2'}, ('--frame-prefix', 'r2')),
    'params_file_in_a_namespace': ({'params_file': BARE_KEYS, 'namespace': 'r2'},
                                   {'params_file': BARE_KEYS, 'namespace': 'r2'},
                                   ('--params', BARE_KEYS, '--namespace', 'r2')),
    'robots': ({'robots': 3}, {'robots': '3'}, ('--robots', '3')),
    'robots_need_sim': ({'robots': 2, 'use_sim': False}, {'robots': '2', 'use_sim': 'false'},
                        ('--robots', '2', '--no-sim')),
    'robots_map_to_odom_ekf': ({'robots': 2, 'map_to_odom': 'ekf'},
                               {'robots': '2', 'map_to_odom': 'ekf'},
                               ('--robots', '2', '--map-to-odom', 'ekf')),
    'rviz_root_namespace': ({'rviz': True, 'namespace': 'r2'},
                            {'rviz': 'true', 'namespace': 'r2'}, None),
    'rviz_installed': ({'rviz': True}, {'rviz': 'true'}, None),
}
CHECK_NAMES = [check.name for check in launching.CHECKS]


def example(name: str):
    if name == 'rviz_installed' and launching.rviz_installed():
        pytest.skip('rviz2 is installed here: rviz:=true is not refused')
    return EXAMPLES[name]


def reason_of(name: str, fields: dict, spelling) -> str:
    check = next(c for c in launching.CHECKS if c.name == name)
    return check.reason.format(o=launching.SystemOptions(**fields), opt=spelling)


# --- the one table ----------------------------------------------------------------------------
def test_every_check_has_an_example():
    assert list(EXAMPLES) == CHECK_NAMES


@pytest.mark.parametrize('name', CHECK_NAMES)
def test_each_check_refuses_its_example_in_both_front_ends(name):
    fields, arguments, _ = example(name)
    options = launching.SystemOptions(**fields)
    assert launching.refusal(options) == reason_of(name, fields, launching.UP_SPELLING)
    with pytest.raises(launching.LaunchError) as launch_refusal:
        launching.options_from_launch_arguments(arguments)
    assert str(launch_refusal.value) == reason_of(name, fields, launching.LAUNCH_SPELLING)
    assert '\n' not in str(launch_refusal.value)
    if 'rviz' not in fields:
        with pytest.raises(launching.LaunchError) as up_refusal:
            launching.system_specs(**fields)
        assert str(up_refusal.value) == reason_of(name, fields, launching.UP_SPELLING)


def test_the_runs_the_readme_names_pass_every_check(tmp_path):
    params = tmp_path / 'p.yaml'
    params.write_text('/**:\n  ros__parameters: {}\n')
    for fields in ({}, {'pose_source': 'ekf', 'real_time_factor': 0.0},
                   {'real_time_factor': 4.0, 'sync': False},
                   {'use_sim_time': False, 'sync': False},
                   {'use_sim': False, 'use_sim_time': True, 'pose_source': 'ekf'},
                   {'use_sim': False, 'params_file': str(params)},
                   {'map_to_odom': 'ekf', 'pose_source': 'ekf'},
                   {'robots': 2, 'pose_source': 'ekf', 'real_time_factor': 0.0},
                   {'robots': 2, 'namespace': 'fleet'}):
        assert launching.refusal(launching.SystemOptions(**fields)) is None, fields


def test_launch_arguments_as_options():
    parse = launching.options_from_launch_arguments
    assert parse({}) == launching.SystemOptions()
    scene = parse({'use_sim': 'false', 'use_sim_time': 'true', 'pose_source': 'ekf'})
    assert (scene.use_sim, scene.sim_time, scene.pose_source) == (False, True, 'ekf')
    assert parse({'use_sim': 'false'}).sim_time is False
    assert parse({'real_time_factor': 'MAX'}).real_time_factor == 0.0
    assert parse({'map_to_odom': 'ekf'}).map_to_odom == 'ekf'
    assert parse({'robots': '2'}).robots == 2
    for arguments, words in (({'use_sim': 'maybe'}, 'use_sim must be true or false'),
                             ({'real_time_factor': 'fast'}, 'must be a number or max'),
                             ({'robots': 'two'}, 'robots must be a whole number')):
        with pytest.raises(launching.LaunchError, match=words):
            parse(arguments)


def test_use_sim_time_reaches_every_node_but_the_simulator():
    def overrides(**fields):
        options = launching.SystemOptions(**fields)
        return {exe: launching.node_overrides(options, exe, 4)
                for exe in launching.system_executables(options)}
    assert all(o['use_sim_time'] is True for exe, o in overrides().items()
               if exe != launching.SIMULATOR)
    assert 'use_sim_time' not in overrides()[launching.SIMULATOR]
    scene = overrides(use_sim=False, use_sim_time=True)
    assert launching.SIMULATOR not in scene and all(o['use_sim_time'] is True
                                                   for o in scene.values())
    assert all('use_sim_time' not in o for o in overrides(use_sim=False).values())
    assert all(o.get('use_sim_time') is not True
               for o in overrides(use_sim_time=False, sync=False).values())


def test_map_to_odom_ekf_moves_map_to_odom_from_the_simulator_to_the_ekf():
    def overrides(**fields):
        options = launching.SystemOptions(**fields)
        return {exe: launching.node_overrides(options, exe, 4)
                for exe in launching.system_executables(options)}
    rep105 = overrides(map_to_odom='ekf')
    assert rep105[launching.SIMULATOR]['publish_map_to_odom'] is False
    ekf = rep105['ekf_node']
    assert ekf['publish_map_to_odom'] is True and ekf['initial_pose_source'] == 'parameter'
    assert not any('publish_map_to_odom' in o or 'initial_pose_source' in o
                   for o in overrides().values())   # the default tree: the parameters files'
    assert all(set(rep105[exe]) == set(overrides()[exe])
               for exe in rep105 if exe not in (launching.SIMULATOR, 'ekf_node'))


def test_two_robots_plan_the_simulator_once_and_each_robots_nodes_in_its_namespace():
    """robots 2: the simulator in the run's namespace stepping r1 and r2 (its robots
    parameter, read back as nodelogic.sim.TWO_ROBOTS), each robot's four nodes in NS/rk with
    the frame prefix PREFIX + rk/ and its own square, the lock-step waiting for all eight
    nodes (and the extra participants); one robot: the plan of before."""
    from modelo_omnidireccional.nodelogic import sim
    for namespace, ns, prefix in (('/', '', ''), ('fleet', '/fleet', 'fleet/')):
        options = launching.SystemOptions(robots=2, namespace=namespace, pose_source='ekf')
        plan = launching.node_plan(options, extra_participants=1)
        assert [p.executable for p in plan] == [launching.SIMULATOR] + 2 * list(launching.NODES)
        assert len({p.label for p in plan}) == len(plan)
        simulator = plan[0]
        assert simulator.namespace == (ns or '/')
        assert sim.parse_robots(simulator.overrides['robots']) == sim.TWO_ROBOTS
        assert simulator.overrides['sync_participants'] == 8 + 1
        for k, robot in enumerate(sim.TWO_ROBOTS):
            nodes = plan[1 + 4 * k:5 + 4 * k]
            assert {p.namespace for p in nodes} == {f'{ns}/{robot.namespace}'}
            assert {p.overrides['frame_prefix'] for p in nodes} == {
                f'{prefix}{robot.namespace}/'}
            follower = next(p for p in nodes if p.executable == 'trajectory_follower_node')
            assert follower.overrides['half_side'] == sim.TWO_ROBOT_HALF_SIDES[k]
            assert follower.overrides['pose_source'] == 'ekf'
    one = launching.SystemOptions(namespace='r2')
    plan = launching.node_plan(one)
    assert [(p.executable, p.namespace, p.label) for p in plan] == [
        (exe, '/r2', exe) for exe in launching.system_executables(one)]
    assert all(p.overrides == launching.node_overrides(one, p.executable, 4) for p in plan)


def test_a_text_parameter_reaches_rcl_as_the_same_text():
    """-p name:=VALUE is read as YAML: a text YAML would read as something else (a mapping,
    a number, true) or not at all is quoted, so the node gets the text itself."""
    import yaml
    for text in ('odom', 'r2/', sim_robots(), 'true', '1.5', "it's", "a: b", '', '[x]'):
        assert yaml.safe_load(launching.ros_value(text)) == (text if text else '')
    assert launching.ros_value('odom') == 'odom'   # plain words stay as they are


def sim_robots() -> str:
    from modelo_omnidireccional.nodelogic import sim
    return sim.robots_text(sim.TWO_ROBOTS)


@needs_every_node
def test_up_passes_sim_time_without_the_simulator():
    """./omni up --no-sim --sim-time (the course scene): every node gets use_sim_time:=true."""
    specs = launching.system_specs(use_sim=False, use_sim_time=True)
    assert [s.name for s in specs] == list(launching.NODES)
    assert all('use_sim_time:=true' in s.argv for s in specs)
    assert not any('use_sim_time' in a for s in launching.system_specs(use_sim=False)
                   for a in s.argv)


@pytest.mark.system
@pytest.mark.parametrize('name', [n for n in CHECK_NAMES if EXAMPLES[n][2] is not None])
def test_up_refuses_each_example_in_one_line(spawn, name):  # noqa: F811
    fields, _, argv = example(name)
    proc = spawn(omni_up(*argv))
    _, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 1, stderr
    assert stderr.splitlines() == [f'omni up: {reason_of(name, fields, launching.UP_SPELLING)}']


# --- the real ros2 launch ---------------------------------------------------------------------
def importable(module: str) -> bool:
    """A real package, not a namespace package made of some folder named `launch`."""
    spec = importlib.util.find_spec(module)
    return spec is not None and spec.origin is not None


ROS2 = shutil.which('ros2')
HAVE_LAUNCH = (importable('launch') and importable('launch_ros') and importable('ros2launch')
               and ROS2 is not None)
needs_ros2_launch = pytest.mark.skipif(
    not HAVE_LAUNCH, reason='launch_ros is not importable here (no ros2 launch): the official '
                            'ROS 2 tools are not installed (tools/install_ros2_tools.sh SRC_DIR '
                            'builds them; a full ROS 2 install has them)')
LAUNCH_ERROR = '[ERROR] [launch]: Caught exception in launch (see debug for traceback): '


def ros2_launch(*arguments: str) -> list[str]:
    return [ROS2, 'launch', launching.PACKAGE, 'omni_ekf.launch.py', *arguments]


@pytest.fixture
def launch(tmp_path):
    """Start `ros2 launch` in a session of its own, its log files in the test's directory. At
    the end, one still running gets Ctrl-C (SIGINT: SIGTERM would orphan its nodes, as launch
    warns), and whatever is left of its process group (launch starts its nodes in its own) is
    killed, so a failed test leaves no node running."""
    started: list[subprocess.Popen] = []
    env = {**os.environ, 'ROS_LOG_DIR': str(tmp_path / 'ros_log')}

    def start(*arguments: str) -> subprocess.Popen:
        proc = subprocess.Popen(ros2_launch(*arguments), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env,
                                start_new_session=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def started_processes(output: str) -> list[str]:
    return [line for line in output.splitlines() if 'process started with pid' in line]


@needs_ros2_launch
@needs_every_node
@pytest.mark.system
@pytest.mark.ros
@pytest.mark.parametrize('ctrl_c', ['to launch', 'to the process group'])
def test_ros2_launch_starts_the_lap_and_ctrl_c_stops_every_node_with_status_0(
        graph, launch, ctrl_c):  # noqa: F811
    """Ctrl-C, as a script sends it (SIGINT to ros2 launch, which sends each node its own)
    and as a terminal does (SIGINT to every process of the group: each node gets it twice,
    from the terminal and from launch): every node finishes cleanly and launch exits 0."""
    expected = node_names(SYSTEM)
    assert graph.spin_until(lambda: not expected & graph.names(), 10.0), 'stale nodes'
    reached = []
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    graph.node.create_subscription(Int32, '/trajectory/waypoints_reached',
                                   lambda msg: reached.append(msg.data), latched)
    proc = launch('pose_source:=ekf', 'real_time_factor:=max')
    assert graph.spin_until(lambda: expected <= graph.names() or proc.poll() is not None, 60.0)
    assert proc.poll() is None, proc.communicate()
    # The lap is under way: the follower, on the EKF's pose, reaches its first waypoints.
    assert graph.spin_until(lambda: reached and reached[-1] >= 2 or proc.poll() is not None,
                            120.0), reached
    assert proc.poll() is None, proc.communicate()
    kids = children_of(proc.pid)
    assert len(kids) == len(SYSTEM)
    if ctrl_c == 'to launch':
        proc.send_signal(signal.SIGINT)
    else:
        os.killpg(proc.pid, signal.SIGINT)    # launch leads its own group (the fixture)
    stdout, stderr = proc.communicate(timeout=40)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    assert not [pid for pid in kids if alive(pid)]
    assert len(started_processes(stdout + stderr)) == len(SYSTEM)
    assert (stdout + stderr).count('process has finished cleanly') == len(SYSTEM)


@needs_ros2_launch
@needs_every_node
@pytest.mark.system
@pytest.mark.ros
def test_ros2_launch_in_a_namespace_puts_nodes_topics_and_frames_under_it_and_laps(
        graph, launch):  # noqa: F811
    """namespace:=r2 frame_prefix:=r2/ (given, as a user would): the five nodes in /r2, their
    topics under it, frames r2/..., and the lap completes on the EKF's pose."""
    watch = Watch(graph, '/r2/trajectory/waypoints_reached')
    proc = launch('namespace:=r2', 'frame_prefix:=r2/', 'pose_source:=ekf',
                  'real_time_factor:=max')
    if not graph.spin_until(lambda: watch.lap_done() or proc.poll() is not None, 600.0):
        pytest.fail(f'the lap did not complete (waypoints reached: {watch.reached[-1:]}); '
                    f'ros2 launch printed:\n{stopped_output(proc)}')
    assert proc.poll() is None, proc.communicate()
    check_namespaced_graph(graph, '/r2', 'r2/')
    assert graph.spin_until(lambda: {('r2/odom', 'r2/base_link'),
                                     ('map', 'r2/base_link_ekf')} <= watch.edges['/tf'], 10.0)
    assert watch.edges['/tf_static'] == {('r2/base_link', 'r2/front_laser'), ('map', 'r2/odom')}
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=40)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]


@needs_ros2_launch
@needs_every_node
@pytest.mark.system
@pytest.mark.ros
def test_ros2_launch_with_two_robots_laps_both_squares_each_in_its_namespace(
        graph, launch, tmp_path):  # noqa: F811
    """robots:=2: one simulator at the root, each robot's four nodes in /r1 and /r2 with
    frames r1/... and r2/..., both laps (small: 2 waypoints a side, from a parameters file for
    every follower) complete on the EKF's pose, and Ctrl-C stops everything with 0."""
    params = tmp_path / 'small.yaml'
    params.write_text('/**/trajectory_follower:\n  ros__parameters:\n'
                      '    waypoints_per_side: 2\n')
    watches = {ns: Watch(graph, f'/{ns}/trajectory/waypoints_reached') for ns in ('r1', 'r2')}
    proc = launch('robots:=2', 'pose_source:=ekf', 'real_time_factor:=max',
                  f'params_file:={params}')
    if not graph.spin_until(lambda: all(w.lap_done(8) for w in watches.values())
                            or proc.poll() is not None, 600.0):
        pytest.fail(f'the laps did not complete (waypoints reached: '
                    f'{ {ns: w.reached[-1:] for ns, w in watches.items()} }); '
                    f'ros2 launch printed:\n{stopped_output(proc)}')
    assert proc.poll() is None, proc.communicate()
    nodes = set(graph.node.get_node_names_and_namespaces())
    robot_nodes = node_names([exe for exe in SYSTEM if exe != launching.SIMULATOR])
    for ns in ('r1', 'r2'):
        assert {(name, f'/{ns}') for name in robot_nodes} <= nodes, nodes
    assert ('omni_sim', '/') in nodes
    edges = watches['r1'].edges
    assert edges['/tf_static'] == {('r1/base_link', 'r1/front_laser'), ('map', 'r1/odom'),
                                   ('r2/base_link', 'r2/front_laser'), ('map', 'r2/odom')}
    assert graph.spin_until(lambda: {('map', 'r1/base_link_ekf'),
                                     ('map', 'r2/base_link_ekf')} <= edges['/tf'], 10.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=40)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]


@needs_ros2_launch
@needs_every_node
@pytest.mark.system
@pytest.mark.ros
def test_ros2_launch_for_the_course_scene_runs_the_nodes_on_sim_time(graph, launch,
                                                                    tmp_path):  # noqa: F811
    """use_sim:=false use_sim_time:=true: no simulator, and the nodes follow /clock (read back
    with the real `ros2 param`)."""
    expected = node_names(launching.NODES)
    proc = launch('use_sim:=false', 'use_sim_time:=true')
    assert graph.spin_until(lambda: expected <= graph.names() or proc.poll() is not None, 60.0)
    assert proc.poll() is None, proc.communicate()
    assert launching.NODE_NAMES[launching.SIMULATOR] not in graph.names()
    kids = children_of(proc.pid)
    assert len(kids) == len(launching.NODES)
    for name in expected:
        # --timeout: ros2 param's own bounded wait for the node to be discovered.
        got = subprocess.run([ROS2, 'param', 'get', '--no-daemon', '--timeout', '20',
                              f'/{name}', 'use_sim_time'], capture_output=True, text=True,
                             timeout=40, env={**os.environ, 'ROS_LOG_DIR': str(tmp_path)})
        assert got.stdout.strip() == 'Boolean value is: True', (name, got.stdout, got.stderr)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=40)
    assert proc.returncode == 0, stdout[-3000:] + stderr[-3000:]
    assert not [pid for pid in kids if alive(pid)]


@needs_ros2_launch
@pytest.mark.system
@pytest.mark.parametrize('name', CHECK_NAMES)
def test_ros2_launch_refuses_each_example_before_any_process_starts(launch, name):
    fields, arguments, _ = example(name)
    proc = launch(*(f'{k}:={v}' for k, v in arguments.items()))
    stdout, stderr = proc.communicate(timeout=60)
    output = stdout + stderr
    assert proc.returncode == 1, output
    reason = reason_of(name, fields, launching.LAUNCH_SPELLING)
    assert [line for line in output.splitlines() if '[ERROR]' in line] == [LAUNCH_ERROR + reason]
    assert not started_processes(output), output


@needs_ros2_launch
@needs_every_node
@pytest.mark.system
def test_ros2_launch_exits_non_zero_when_a_node_does(launch, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('omni_odometry:\n  ros__parameters:\n    wheel_radius: -0.05\n')
    proc = launch(f'params_file:={bad}')
    kids: set[int] = set()

    def ended():
        kids.update(children_of(proc.pid))
        return proc.poll() is not None
    assert wait_until(ended, 60.0)
    stdout, stderr = proc.communicate()
    output = stdout + stderr
    assert proc.returncode == 1, output
    assert LAUNCH_ERROR + 'omni_odometry_node exited with status 2: the system failed' \
        in output.splitlines()
    assert any('omni_odometry_node: invalid parameter' in line for line in output.splitlines())
    # The others were stopped, and stopped cleanly.
    assert kids and not [pid for pid in kids if alive(pid)]
    assert output.count('process has finished cleanly') == len(SYSTEM) - 1


def test_the_launch_files_defaults_are_the_up_defaults():
    """Every launch argument the file declares is one options_from_launch_arguments reads, and
    its defaults give the options ./omni up runs with when given no argument."""
    if not (importable('launch') and importable('launch_ros')):
        pytest.skip('launch_ros is not importable here: the launch file cannot be loaded')
    spec = importlib.util.spec_from_file_location('omni_ekf_launch', os.path.join(
        os.path.dirname(__file__), '..', '..', 'launch', 'omni_ekf.launch.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    declared = {a.name: ''.join(s.text for s in a.default_value)
                for a in module.generate_launch_description().get_launch_arguments()}
    assert set(declared) == set(module.ARGUMENTS)
    assert launching.options_from_launch_arguments(declared) == launching.SystemOptions()
    assert set(declared) == {f.name for f in dataclasses.fields(launching.SystemOptions)}
