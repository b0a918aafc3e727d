"""./omni up and NodeSet: the node set starts, stops on SIGINT/SIGTERM, leaves nothing running,
reports a crashed node; the launch file names the same executables and parameters files."""
from __future__ import annotations

import ast
import io
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import rclpy
import yaml
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from modelo_omnidireccional import launching

pytestmark = [pytest.mark.system, pytest.mark.ros]

PACKAGE_DIR = Path(__file__).resolve().parents[2]
LAUNCH_FILE = PACKAGE_DIR / 'launch' / 'omni_ekf.launch.py'
SYSTEM = (launching.SIMULATOR, *launching.NODES)


def installed(executable: str) -> bool:
    try:
        launching.executable_path(executable)
        return True
    except launching.LaunchError:
        return False


MISSING = [exe for exe in SYSTEM if not installed(exe)]
needs_every_node = pytest.mark.skipif(
    bool(MISSING), reason=f'not installed yet: {", ".join(MISSING)} (setup.py NODES + rebuild)')


def alive(pid: int) -> bool:
    """Running (a zombie is dead: it only waits to be reaped)."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def children_of(pid: int) -> list[int]:
    kids = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                with open(f'/proc/{entry}/stat') as f:
                    if int(f.read().rsplit(')', 1)[1].split()[1]) == pid:
                        kids.append(int(entry))
            except (FileNotFoundError, ProcessLookupError, IndexError, ValueError):
                pass
    return kids


def wait_until(condition, timeout: float) -> bool:
    """Bounded polling of process state (no DDS involved)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


class Graph:
    """A probe in a private context that watches which nodes are in the ROS graph."""

    def __init__(self, domain_id: int):
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('up_probe', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def names(self) -> set[str]:
        return set(self.node.get_node_names())

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self.executor.spin_once(timeout_sec=0.05)
        return condition()

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def graph(ros_domain_id):
    g = Graph(ros_domain_id)
    yield g
    g.close()


@pytest.fixture
def spawn():
    """Start a process in a session of its own; what is left of its tree is killed at the end."""
    started: list[subprocess.Popen] = []

    def start(argv: list[str]) -> subprocess.Popen:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                start_new_session=True)
        started.append(proc)
        return proc

    yield start
    for proc in started:
        # Only while it runs: once reaped, its pid may belong to another process, whose
        # children are not ours to kill.
        if proc.poll() is None:
            for pid in children_of(proc.pid):
                try:
                    os.killpg(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            proc.kill()
        proc.communicate()


def stopped_output(proc: subprocess.Popen, tail: int = 6000) -> str:
    """What a run that did not finish printed, for the failure's message: stopped with SIGINT
    (killed if it does not stop), the last `tail` characters of its output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    try:
        stdout, stderr = proc.communicate(timeout=40)
    except subprocess.TimeoutExpired:
        proc.kill()
        stdout, stderr = proc.communicate()
    return (stdout + stderr)[-tail:]


def omni_up(*args: str) -> list[str]:
    return [sys.executable, '-m', 'modelo_omnidireccional.cli', 'up', *args]


def node_names(executables) -> set[str]:
    return {launching.NODE_NAMES[exe] for exe in executables}


# --- ./omni up ----------------------------------------------------------------------------------
@needs_every_node
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_up_starts_every_node_and_a_signal_stops_them_all(graph, spawn, sig):
    expected = node_names(SYSTEM)
    assert graph.spin_until(lambda: not expected & graph.names(), 10.0), 'stale nodes'
    proc = spawn(omni_up('--rtf', '2', '--pose-source', 'ekf'))
    assert graph.spin_until(lambda: expected <= graph.names() or proc.poll() is not None, 30.0)
    assert proc.poll() is None, proc.communicate()
    kids = children_of(proc.pid)
    assert len(kids) == len(SYSTEM)
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=30)
    assert proc.returncode == 0, stderr
    assert not [pid for pid in kids if alive(pid)]
    assert 'every node stopped cleanly' in stderr
    # Output of each child, prefixed with its name (the simulator always says which world).
    assert any(line.startswith('[omni_sim_node] ') and 'world' in line
               for line in (stdout + stderr).splitlines())


class Watch:
    """What the probe sees of a run: /tf and /tf_static edges, and a latched Int32 topic."""

    def __init__(self, graph, reached_topic: str):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import Int32
        from tf2_msgs.msg import TFMessage
        self.edges: dict[str, set] = {'/tf': set(), '/tf_static': set()}
        self.reached: list[int] = []
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        graph.node.create_subscription(Int32, reached_topic,
                                       lambda m: self.reached.append(m.data), latched)
        for topic, qos in (('/tf', QoSProfile(depth=100)), ('/tf_static', QoSProfile(
                depth=10, reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL))):
            graph.node.create_subscription(
                TFMessage, topic, lambda m, t=topic: self.edges[t].update(
                    (x.header.frame_id, x.child_frame_id) for x in m.transforms), qos)

    def lap_done(self, waypoints: int = 80) -> bool:
        return bool(self.reached) and self.reached[-1] >= waypoints


GRAPH_WIDE = {'/tf', '/tf_static', '/clock', '/lockstep/ack', '/lockstep/instant', '/rosout',
              '/parameter_events'}


def check_namespaced_graph(graph, ns: str, prefix: str, executables=SYSTEM) -> None:
    """Every node of the set in `ns`, every topic of theirs under it but the graph-wide ones,
    every robot frame prefixed and map shared."""
    nodes = set(graph.node.get_node_names_and_namespaces())
    assert {(name, ns) for name in node_names(executables)} <= nodes, nodes
    assert not node_names(executables) & {name for name, space in nodes if space != ns}
    topics = {t for t, _ in graph.node.get_topic_names_and_types()}
    assert not {t for t in topics - GRAPH_WIDE if not t.startswith(ns + '/')}, topics
    for topic in ('robot/encoders', 'robot/front_laser/scan', 'robot/odometry', 'posts',
                  'landmarks', 'robot/odometry_ekf', 'robot/cmd_vel', 'ekf/diagnostics',
                  'trajectory/waypoints_reached', 'robot/front_left_wheel/cmd_vel'):
        assert f'{ns}/{topic}' in topics, topic


@needs_every_node
def test_up_in_a_namespace_puts_nodes_topics_and_frames_under_it_and_the_lap_completes(
        graph, spawn, tmp_path):
    """./omni up --namespace r2: the five nodes in /r2, their topics under /r2 (/tf,
    /tf_static, /clock and the lock-step topics global), frames r2/..., map shared, the
    lock-step run started without naming a node, the namespace's parameter file applied, and
    the EKF-driven lap (a small square: 1 m a side, 2 waypoints a side) completes."""
    params = tmp_path / 'small_square.yaml'
    params.write_text('/**/trajectory_follower:\n  ros__parameters:\n'
                      '    half_side: 0.5\n    waypoints_per_side: 2\n')
    watch = Watch(graph, '/r2/trajectory/waypoints_reached')
    proc = spawn(omni_up('--namespace', 'r2', '--rtf', 'max', '--pose-source', 'ekf',
                         '--params', str(params)))
    if not graph.spin_until(lambda: watch.lap_done(8) or proc.poll() is not None, 300.0):
        pytest.fail(f'the lap did not complete (waypoints reached: {watch.reached[-1:]}); '
                    f'./omni up printed:\n{stopped_output(proc)}')
    assert watch.reached[-1] == 8        # the parameter file's square, not the default one
    assert proc.poll() is None, proc.communicate()
    check_namespaced_graph(graph, '/r2', 'r2/')
    assert graph.spin_until(lambda: {('r2/odom', 'r2/base_link'), ('map', 'r2/base_link_ekf'),
                                     ('r2/odom', 'r2/base_link_gt')} <= watch.edges['/tf'],
                            10.0), watch.edges
    assert watch.edges['/tf_static'] == {('r2/base_link', 'r2/front_laser'), ('map', 'r2/odom')}
    assert all(child.startswith('r2/') for edges in watch.edges.values() for _, child in edges)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=40)
    assert proc.returncode == 0, stderr[-3000:]
    lines = (stdout + stderr).splitlines()
    assert any('lock-step with 4 participants' in line for line in lines)
    assert any('every node answered (/r2/ekf_localizer, /r2/laser_detector, /r2/omni_odometry, '
               '/r2/trajectory_follower)' in line for line in lines)


def executable_pid(proc: subprocess.Popen, executable: str) -> int:
    """The pid of the child of `proc` running `executable` (by its installed path)."""
    def argv(pid):
        try:
            with open(f'/proc/{pid}/cmdline') as f:
                return f.read().split('\0')
        except OSError:
            return []
    pids = [pid for pid in children_of(proc.pid)
            if any(arg.endswith('/' + executable) for arg in argv(pid)[:2])]
    assert len(pids) == 1, (executable, pids)
    return pids[0]


@needs_every_node
def test_up_goes_on_past_a_node_that_stalls_and_waits_for_it_again_once_it_answers(
        graph, spawn, tmp_path):
    """The EKF frozen (SIGSTOP) for twice sync_timeout in mid-lap: the simulator goes on
    without it, the messages it misses meanwhile are lost to it, and once it answers again it is
    waited for again and the lap on its pose completes (not: every later instant waiting for
    those lost messages until the next timeout)."""
    params = tmp_path / 'stall.yaml'
    params.write_text('/**/trajectory_follower:\n  ros__parameters:\n'
                      '    half_side: 0.5\n    waypoints_per_side: 2\n'
                      '/**/omni_sim:\n  ros__parameters:\n    sync_timeout: 2.0\n')
    watch = Watch(graph, '/trajectory/waypoints_reached')
    proc = spawn(omni_up('--rtf', 'max', '--pose-source', 'ekf', '--params', str(params)))
    if not graph.spin_until(lambda: watch.reached and watch.reached[-1] >= 2
                            or proc.poll() is not None, 120.0):
        pytest.fail(f'the lap did not start: ./omni up printed:\n{stopped_output(proc)}')
    assert proc.poll() is None, proc.communicate()
    ekf_pid = executable_pid(proc, 'ekf_node')
    os.kill(ekf_pid, signal.SIGSTOP)
    try:
        graph.spin_until(lambda: False, 4.0)     # the stall itself: wall time is the point
    finally:
        os.kill(ekf_pid, signal.SIGCONT)
    if not graph.spin_until(lambda: watch.lap_done(8) or proc.poll() is not None, 120.0):
        pytest.fail(f'the lap did not complete after the stall (waypoints reached: '
                    f'{watch.reached[-1:]}); ./omni up printed:\n{stopped_output(proc)}')
    output = stopped_output(proc, tail=10**7)
    assert proc.returncode == 0, output[-3000:]
    lines = output.splitlines()
    assert any('going on without /ekf_localizer' in line for line in lines), output[-3000:]
    assert any('/ekf_localizer answers again; waiting for it again' in line
               for line in lines), output[-3000:]


@needs_every_node
def test_up_stops_everything_and_fails_when_a_node_crashes(spawn, tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('omni_odometry:\n  ros__parameters:\n    wheel_radius: -0.05\n')
    proc = spawn(omni_up('--params', str(bad)))
    kids: set[int] = set()

    def ended():
        kids.update(children_of(proc.pid))
        return proc.poll() is not None
    assert wait_until(ended, 40.0)
    stdout, stderr = proc.communicate()
    assert proc.returncode == 1
    assert kids and not [pid for pid in kids if alive(pid)]
    assert 'omni_odometry_node exited early with status 2' in stderr
    assert any(line.startswith('[omni_odometry_node] omni_odometry_node: invalid parameter')
               for line in stderr.splitlines())


def test_up_refuses_bad_arguments_in_one_line(spawn, tmp_path):
    for args, words in [(('--params', str(tmp_path / 'none.yaml')), 'does not exist'),
                        (('--rtf', '2', '--no-sim'), 'simulator'),
                        (('--rtf', '-1'), 'positive')]:
        proc = spawn(omni_up(*args))
        _, stderr = proc.communicate(timeout=20)
        assert proc.returncode == 1 and len(stderr.splitlines()) == 1 and words in stderr, stderr


# --- NodeSet (what experiments use) -------------------------------------------------------------
AVAILABLE = [exe for exe in SYSTEM if exe not in MISSING]


def test_node_set_starts_and_stops_cleanly_with_prefixed_output(graph):
    out, err = io.StringIO(), io.StringIO()
    nodes = launching.NodeSet(launching.system_specs(executables=AVAILABLE), stdout=out,
                              stderr=err)
    with nodes:
        assert graph.spin_until(lambda: node_names(AVAILABLE) <= graph.names()
                                or nodes.exited(), 30.0)
        assert not nodes.exited(), err.getvalue()
        pids = list(nodes.pids.values())
        assert all(alive(pid) for pid in pids)
    assert nodes.ok, nodes.failures()
    # A node ended by SIGTERM hung in its teardown: its stacks are at the end of the output.
    assert set(nodes.returncodes.values()) == {0}, (nodes.returncodes, err.getvalue()[-6000:])
    assert not [pid for pid in pids if alive(pid)]
    assert '[omni_sim_node] ' in err.getvalue()


def test_node_set_children_die_with_a_killed_supervisor(graph, spawn):
    script = textwrap.dedent(f"""
        import os, time
        from modelo_omnidireccional import launching
        quiet = open(os.devnull, 'w')
        nodes = launching.NodeSet(launching.system_specs(executables={AVAILABLE[:2]!r}),
                                  stdout=quiet, stderr=quiet)
        nodes.start()
        print(' '.join(str(p) for p in nodes.pids.values()), flush=True)
        time.sleep(600)
    """)
    proc = spawn([sys.executable, '-c', script])
    pids = [int(p) for p in proc.stdout.readline().split()]
    assert len(pids) == 2, proc.communicate()
    assert graph.spin_until(lambda: node_names(AVAILABLE[:2]) <= graph.names(), 30.0)
    proc.send_signal(signal.SIGKILL)     # no chance to stop anything: PR_SET_PDEATHSIG does
    proc.wait(timeout=10)
    assert wait_until(lambda: not [pid for pid in pids if alive(pid)], 10.0)


def test_node_set_escalates_to_sigkill_and_says_so(tmp_path):
    stubborn = launching.ProcessSpec('stubborn', (
        sys.executable, '-c',
        'import signal, sys, time\n'
        'signal.signal(signal.SIGINT, signal.SIG_IGN)\n'
        'signal.signal(signal.SIGTERM, signal.SIG_IGN)\n'
        'print("ready", flush=True)\n'
        'time.sleep(600)\n'))
    quick = launching.ProcessSpec('quick', (sys.executable, '-c', 'print("bye")'))
    out = io.StringIO()
    nodes = launching.NodeSet([stubborn, quick], stdout=out, stop_timeout=0.3, term_timeout=0.3)
    nodes.start()
    assert nodes.wait(timeout=20) == ['quick']
    assert wait_until(lambda: '[stubborn] ready' in out.getvalue(), 20)
    nodes.stop()
    failures = nodes.failures()
    assert any(line.startswith('stubborn did not stop') for line in failures), failures
    assert any(line.startswith('quick exited early') for line in failures), failures
    assert '[quick] bye' in out.getvalue()
    assert not alive(nodes.pids['stubborn'])


def test_node_specs_in_a_namespace_and_at_the_root():
    """Every node of a namespaced set gets the namespace and the frame prefix (its own or the
    namespace's); at the root neither; the simulator waits for a count, never for names."""
    for kwargs, ns_args, prefix in (({}, [], None),
                                    ({'namespace': 'r2'}, ['-r', '__ns:=/r2'], 'r2/'),
                                    ({'namespace': '/fleet/r2', 'frame_prefix': 'x/'},
                                     ['-r', '__ns:=/fleet/r2'], 'x/'),
                                    ({'namespace': 'r2', 'frame_prefix': ''},
                                     ['-r', '__ns:=/r2'], None)):
        specs = launching.system_specs(executables=AVAILABLE, **kwargs)
        for spec in specs:
            argv = list(spec.argv)
            assert argv[len(argv) - len(ns_args):] == ns_args or not ns_args, argv
            assert ('-r' in argv) == bool(ns_args), argv
            if prefix is None:
                assert not any('frame_prefix' in a for a in argv), argv
            else:
                assert f'frame_prefix:={prefix}' in argv, argv
        sim = next(list(s.argv) for s in specs if s.name == launching.SIMULATOR)
        assert f'sync_participants:={len(AVAILABLE) - 1}' in sim
        assert not any('sync_nodes' in a for a in sim)


def test_node_specs_pass_defaults_then_the_extra_file_then_overrides(tmp_path):
    extra = tmp_path / 'extra.yaml'
    extra.write_text('/**:\n  ros__parameters: {}\n')
    specs = {s.name: s.argv for s in launching.system_specs(
        pose_source='ekf', real_time_factor=3.0, params_file=str(extra), executables=AVAILABLE)}
    follower = list(specs['trajectory_follower_node'])
    files = [follower[i + 1] for i, a in enumerate(follower) if a == '--params-file']
    assert files[0].endswith('config/trajectory_follower.yaml') and files[1] == str(extra)
    assert follower.index('use_sim_time:=true') > follower.index(str(extra))
    assert 'pose_source:=ekf' in follower
    sim = list(specs['omni_sim_node'])
    assert 'real_time_factor:=3.0' in sim and not any('use_sim_time' in a for a in sim)
    assert not any('pose_source' in a for a in specs['omni_odometry_node'])
    no_sim = [s.name for s in launching.system_specs(use_sim=False, executables=AVAILABLE[1:])]
    assert launching.SIMULATOR not in no_sim


# --- the launch file ----------------------------------------------------------------------------
def _constants(path: Path) -> dict:
    tree = ast.parse(path.read_text(), filename=str(path))
    values = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 \
                and isinstance(node.targets[0], ast.Name):
            try:
                values[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                pass
    return values


def test_launch_file_takes_the_packages_tables():
    """The launch file starts what ./omni up starts because it reads the same tables and the
    same plan of nodes (launching.node_plan: executables, namespaces, overrides)."""
    tree = ast.parse(LAUNCH_FILE.read_text(), filename=str(LAUNCH_FILE))
    imported = {alias.name for node in tree.body if isinstance(node, ast.ImportFrom)
                and node.module == 'modelo_omnidireccional.launching' for alias in node.names}
    assert {'CONFIG_FILES', 'PACKAGE', 'node_plan', 'options_from_launch_arguments'} <= imported
    c = _constants(LAUNCH_FILE)
    assert not {'NODES', 'SIMULATOR', 'NODE_NAMES', 'CHECKS', 'POSE_SOURCES'} & set(c), \
        'a table of its own'
    assert list(SYSTEM) == [launching.SIMULATOR, *launching.NODES]
    # Parameters files that exist are keyed by the node's own name, in any namespace.
    for exe, name in launching.CONFIG_FILES.items():
        path = PACKAGE_DIR / 'config' / name
        if path.exists():
            assert list(yaml.safe_load(path.read_text())) == [
                f'/**/{launching.NODE_NAMES[exe]}'], path
    rviz = yaml.safe_load((PACKAGE_DIR / 'config' / launching.RVIZ_CONFIG).read_text())
    assert rviz['Visualization Manager']['Global Options']['Fixed Frame'] == 'map'


def test_every_executable_of_the_system_is_a_console_script():
    setup = _constants(PACKAGE_DIR / 'setup.py')
    assert not set(SYSTEM) - set(setup['NODES']), \
        f'missing in setup.py NODES: {sorted(set(SYSTEM) - set(setup["NODES"]))}'
