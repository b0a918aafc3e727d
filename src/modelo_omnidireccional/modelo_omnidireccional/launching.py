"""The project's node set as separate processes over DDS, as `ros2 launch` would start it.

    specs = system_specs(pose_source='ekf', real_time_factor=2.0)
    with NodeSet(specs) as nodes:        # start(); stop() on leaving, whatever happened
        nodes.wait()                     # until a child exits (or wait(timeout=...))
    nodes.ok                             # False if a child crashed, died early or had to be killed

`./omni up` is a thin CLI over this module; experiments add their own processes (e.g. a bag
recorder) with `ProcessSpec`. launch/omni_ekf.launch.py starts the same set on a full ROS 2
install, from the same tables: what may be asked of a run (`SystemOptions`), the one table of
checks that refuses a run before anything starts (`CHECKS`, through `check_options`, each
front end naming its options its own way: `UP_SPELLING`, `LAUNCH_SPELLING`) and each node's
parameter overrides (`node_overrides`).

Supervision:
- every child runs in a process group of its own and gets PR_SET_PDEATHSIG(SIGKILL), so it dies
  if the supervising process dies, even by SIGKILL. Linux ties that signal to the THREAD that
  started the child: call start() from a thread that outlives the set (normally the main one);
- each line a child writes is copied to our stdout/stderr prefixed `[name] `;
- stop() sends SIGINT to each group, waits up to `stop_timeout`, then SIGTERM, waits up to
  `term_timeout`, then SIGKILL; nothing is left running when it returns.
"""
from __future__ import annotations

import ctypes
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import IO, Callable, Iterable, Mapping, Sequence

from .core.errors import OmniError
from .nodelogic import detector, ekf, follower, names, odometry, sim
from .nodelogic.params import yaml_float

PACKAGE = 'modelo_omnidireccional'

# The system's executables, each with its node logic (nodelogic/): node name, parameters.
SIMULATOR = sim.EXECUTABLE
# Start order after the simulator.
NODES = (odometry.EXECUTABLE, detector.EXECUTABLE, ekf.EXECUTABLE, follower.EXECUTABLE)
LOGIC = {module.EXECUTABLE: module for module in (sim, odometry, detector, ekf, follower)}
# The node name each executable gives itself (what `ros2 node list` shows, and the key of its
# parameters file config/<node name>.yaml); used to tell when a set is up.
NODE_NAMES = {exe: module.NODE_NAME for exe, module in LOGIC.items()}
CONFIG_FILES = {exe: module.CONFIG_FILE for exe, module in LOGIC.items()}
POSE_SOURCES = follower.POSE_SOURCES
# Who publishes map -> odom: 'static', the start pose on /tf_static, from the simulator as the
# course scene publishes it (the default tree); 'ekf', the EKF's correction on /tf (REP 105: odom,
# base_link and the laser are where the filter says; the simulator then publishes none).
MAP_TO_ODOM = ('static', 'ekf')
# Nodes that take pose_source; the simulator is the clock and never runs on sim time.
POSE_SOURCE_NODES = (follower.EXECUTABLE,)

_PR_SET_PDEATHSIG = 1


# Stopped before the others (NodeSet.stop): the simulator publishes most of the traffic.
STOP_FIRST = (SIMULATOR,)


class LaunchError(OmniError):
    """A node set that cannot be started as asked (missing executable, bad argument)."""


# --- what a run may be asked for, and the one table of checks -----------------------------------
RVIZ_PACKAGE = 'rviz2'
RVIZ_CONFIG = 'omni_ekf.rviz'


@dataclass(frozen=True)
class SystemOptions:
    """What `./omni up` and the launch file let a user choose; None: the parameters files'."""
    use_sim: bool = True                    # start the simulator
    use_sim_time: bool | None = None        # nodes on /clock; None: as use_sim
    pose_source: str | None = None          # the follower's pose
    real_time_factor: float | None = None   # the simulator's; 0: as fast as the nodes answer
    params_file: str | None = None          # applied to every node after its defaults
    sync: bool = True                       # the simulator in lock-step with the nodes
    rviz: bool = False                      # also RViz (the launch file)
    map_to_odom: str = 'static'             # who publishes map -> odom (MAP_TO_ODOM)
    namespace: str = '/'                    # of every node ('r2' or '/r2'; '/' the root)
    frame_prefix: str | None = None         # of every robot frame; None: from the namespace
    robots: int = 1                         # 2: two robots in one world (ROBOT_COUNTS)

    @property
    def sim_time(self) -> bool:
        """Whether the nodes (not the simulator: it is the clock) run on /clock."""
        return self.use_sim if self.use_sim_time is None else self.use_sim_time

    @property
    def ros_namespace(self) -> str:
        """The namespace as ROS writes it: '/r2', or '/' for the root (checked by CHECKS)."""
        return names.namespace(self.namespace)

    @property
    def frames_prefix(self) -> str:
        """The frame prefix the nodes get: as given, else the namespace's ('/r2': 'r2/')."""
        if self.frame_prefix is not None:
            return self.frame_prefix
        return names.frame_prefix_for(self.namespace)


def rviz_installed() -> bool:
    """rviz2 is in the ament index with its executable (where `ros2 run rviz2 rviz2` finds it)."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    try:
        prefix = get_package_prefix(RVIZ_PACKAGE)
    except PackageNotFoundError:
        return False
    return os.access(os.path.join(prefix, 'lib', RVIZ_PACKAGE, 'rviz2'), os.X_OK)


@dataclass(frozen=True)
class Check:
    """One reason to refuse a run: `refuses(options)` is true for options that cannot run;
    `reason` is a format string over the options' fields and the front end's spelling of
    each option (`{opt[real_time_factor]}`: `--rtf` for ./omni up, `real_time_factor` for the
    launch file)."""
    name: str
    refuses: Callable[[SystemOptions], bool]
    reason: str


def _refused_by(check: Callable[[str], object], value) -> bool:
    try:
        check(value)
    except OmniError:
        return True
    return False


def _bare_keys_in_a_namespace(o: SystemOptions) -> bool:
    """The parameters file keys entries by one of the system's node names alone ('ekf_localizer:'
    or '/ekf_localizer:'), which rcl matches at the root only: in a namespace the node would
    silently not read them."""
    if o.params_file is None or _refused_by(names.namespace, o.namespace) \
            or names.namespace(o.namespace) == '/':
        return False
    import yaml
    try:
        with open(o.params_file, encoding='utf-8') as f:
            document = yaml.safe_load(f)
    except (OSError, yaml.YAMLError):
        return False     # the node says why when it reads the file
    ours = set(NODE_NAMES.values())
    return isinstance(document, dict) and any(str(k).lstrip('/') in ours for k in document)


def _bad_rtf(o: SystemOptions) -> bool:
    return o.real_time_factor is not None and not (
        math.isfinite(o.real_time_factor) and o.real_time_factor >= 0)


# Robots one simulator can run here: one, or two in the default world's layout
# (nodelogic.sim.TWO_ROBOTS: each in namespace r1 / r2, each lapping its own square).
ROBOT_COUNTS = (1, 2)


# In order: the first that refuses gives the reason.
CHECKS: tuple[Check, ...] = (
    Check('pose_source',
          lambda o: o.pose_source is not None and o.pose_source not in POSE_SOURCES,
          '{opt[pose_source]} must be one of ' + ', '.join(POSE_SOURCES)
          + ', got {o.pose_source!r}'),
    Check('map_to_odom',
          lambda o: o.map_to_odom not in MAP_TO_ODOM,
          '{opt[map_to_odom]} must be one of ' + ', '.join(MAP_TO_ODOM)
          + ', got {o.map_to_odom!r}'),
    Check('map_to_odom_ekf_needs_sim',
          lambda o: o.map_to_odom == 'ekf' and not o.use_sim,
          '{opt[map_to_odom]} ekf needs the simulator: the course scene publishes map -> odom '
          'itself, and two publishers of one transform disagree (for a robot that publishes '
          'none, set publish_map_to_odom and initial_pose_source parameter on ekf_localizer in '
          'a parameters file)'),
    Check('params_file',
          lambda o: o.params_file is not None and not os.path.isfile(o.params_file),
          '{opt[params_file]} {o.params_file} does not exist'),
    Check('real_time_factor_needs_sim',
          lambda o: o.real_time_factor is not None and not o.use_sim,
          '{opt[real_time_factor]} needs the simulator, which {opt[no_sim]} does not start'),
    Check('real_time_factor_range', _bad_rtf,
          '{opt[real_time_factor]} must be a positive number or max, got {o.real_time_factor!r}'),
    Check('real_time_factor_max_needs_sync',
          lambda o: o.real_time_factor == 0 and not o.sync,
          '{opt[real_time_factor]} max (as fast as the nodes answer) needs lock-step, which '
          '{opt[no_sync]} turns off'),
    Check('lockstep_needs_sim_time',
          lambda o: o.use_sim and o.sync and o.use_sim_time is False,
          '{opt[no_sim_time]} with the simulator in lock-step: the nodes would not follow its '
          'clock and it would wait for them (add {opt[no_sync]}, or drop {opt[no_sim_time]})'),
    Check('namespace', lambda o: _refused_by(names.namespace, o.namespace),
          '{opt[namespace]} must be names of letters, digits and underscores, not starting '
          'with a digit, separated by single slashes (e.g. r2 or /fleet/r2), got '
          '{o.namespace!r}'),
    Check('frame_prefix',
          lambda o: o.frame_prefix is not None
          and _refused_by(names.check_frame_prefix, o.frame_prefix),
          "{opt[frame_prefix]} must be empty or end with '/' and not start with one (tf2 "
          "frame names have no leading slash), e.g. r2/, got {o.frame_prefix!r}"),
    Check('params_file_in_a_namespace', _bare_keys_in_a_namespace,
          '{opt[params_file]} {o.params_file} keys entries by bare node names, which the nodes '
          'in namespace {o.namespace} do not read: key them /**/NAME (any namespace), or with '
          'the namespace (/r2/ekf_localizer), or /** for every node'),
    Check('robots', lambda o: o.robots not in ROBOT_COUNTS,
          '{opt[robots]} must be one of ' + ', '.join(map(str, ROBOT_COUNTS))
          + ' (two: r1 on the 4 m square, r2 on the 2 m square inside it), got {o.robots!r}'),
    Check('robots_need_sim', lambda o: o.robots > 1 and not o.use_sim,
          '{opt[robots]} {o.robots} needs the simulator ({opt[no_sim]}: the course scene has '
          'one robot; start each robot\'s nodes with {opt[namespace]} instead)'),
    Check('robots_map_to_odom_ekf', lambda o: o.robots > 1 and o.map_to_odom == 'ekf',
          '{opt[robots]} {o.robots} with {opt[map_to_odom]} ekf is not supported: each EKF '
          'would need its robot\'s start pose as initial_pose (run the robots with the '
          'default static map -> odom)'),
    Check('rviz_root_namespace',
          lambda o: o.rviz and (o.namespace not in ('', '/') or bool(o.frame_prefix)
                                or o.robots > 1),
          '{opt[rviz]} shows the root namespace\'s topics and unprefixed frames (config/'
          + RVIZ_CONFIG + '); with {opt[namespace]} {o.namespace!r} and {opt[frame_prefix]} '
          '{o.frames_prefix!r} (or several robots) it would show nothing of a robot: start RViz '
          'yourself with its topics and frames'),
    Check('rviz_installed',
          lambda o: o.rviz and not rviz_installed(),
          '{opt[rviz]} needs RViz, but package ' + RVIZ_PACKAGE + ' is not installed (no '
          + RVIZ_PACKAGE + ' in the ament index); nothing was started'),
)

# How each front end names the options in its reasons.
UP_SPELLING = {'pose_source': '--pose-source', 'map_to_odom': '--map-to-odom',
               'params_file': 'parameters file',
               'real_time_factor': 'the real-time factor (--rtf)', 'no_sim': '--no-sim',
               'no_sync': '--no-sync', 'no_sim_time': '--no-sim-time', 'rviz': '--rviz',
               'namespace': '--namespace', 'frame_prefix': '--frame-prefix',
               'robots': '--robots'}
LAUNCH_SPELLING = {'pose_source': 'pose_source', 'map_to_odom': 'map_to_odom',
                   'params_file': 'params_file',
                   'real_time_factor': 'real_time_factor', 'no_sim': 'use_sim:=false',
                   'no_sync': 'sync:=false', 'no_sim_time': 'use_sim_time:=false',
                   'rviz': 'rviz:=true', 'namespace': 'namespace', 'frame_prefix': 'frame_prefix',
                   'robots': 'robots'}


def refusal(options: SystemOptions, spelling: Mapping[str, str] = UP_SPELLING) -> str | None:
    """The reason the first check that refuses these options gives, None if none does."""
    for check in CHECKS:
        if check.refuses(options):
            return check.reason.format(o=options, opt=spelling)
    return None


def check_options(options: SystemOptions, spelling: Mapping[str, str] = UP_SPELLING) -> None:
    """Raise LaunchError with the one-line reason when the options cannot run."""
    reason = refusal(options, spelling)
    if reason is not None:
        raise LaunchError(reason)


def _flag_text(name: str, text: str) -> bool | None:
    value = text.strip().lower()
    if value in ('true', '1', 'yes', 'on'):
        return True
    if value in ('false', '0', 'no', 'off'):
        return False
    raise LaunchError(f'launch argument {name} must be true or false, got {text!r}')


def options_from_launch_arguments(args: Mapping[str, str]) -> SystemOptions:
    """The launch file's arguments (text; empty: not given) as checked SystemOptions."""
    def text(name: str) -> str:
        return args.get(name, '').strip()

    def flag(name: str, default: bool | None) -> bool | None:
        return _flag_text(name, text(name)) if text(name) else default

    rtf_text = text('real_time_factor')
    real_time_factor = None
    if rtf_text:
        if rtf_text.lower() == 'max':
            real_time_factor = 0.0
        else:
            try:
                real_time_factor = float(rtf_text)
            except ValueError:
                raise LaunchError('launch argument real_time_factor must be a number or max, '
                                  f'got {rtf_text!r}') from None
    params_file = text('params_file') or None
    robots = 1
    if text('robots'):
        try:
            robots = int(text('robots'))
        except ValueError:
            raise LaunchError('launch argument robots must be a whole number, got '
                              f'{text("robots")!r}') from None
    options = SystemOptions(
        use_sim=flag('use_sim', True), use_sim_time=flag('use_sim_time', None),
        pose_source=text('pose_source') or None, real_time_factor=real_time_factor,
        params_file=os.path.abspath(params_file) if params_file else None,
        sync=flag('sync', True), rviz=flag('rviz', False),
        map_to_odom=text('map_to_odom') or 'static',
        namespace=text('namespace') or '/', frame_prefix=text('frame_prefix') or None,
        robots=robots)
    check_options(options, LAUNCH_SPELLING)
    return options


def system_executables(options: SystemOptions) -> list[str]:
    """The executables a run starts, in start order (the simulator first, when use_sim)."""
    return list((SIMULATOR,) if options.use_sim else ()) + list(NODES)


def node_overrides(options: SystemOptions, executable: str,
                   participants: int) -> dict[str, object]:
    """The parameters a run sets on one executable over its parameters files: the simulator's
    pace and lock-step (waiting for `participants` nodes, whatever their names), every other
    node's use_sim_time, the follower's pose_source, every node's frame_prefix when there is
    one, and with map_to_odom 'ekf' who publishes map -> odom (the EKF, from its initial_pose
    parameter, since no start pose is then on TF; not the simulator)."""
    overrides: dict[str, object] = {}
    if executable == SIMULATOR:
        # The simulator is the clock: it always runs on wall time.
        if options.real_time_factor is not None:
            overrides['real_time_factor'] = float(options.real_time_factor)
        overrides['sync'] = bool(options.sync)
        if options.sync:
            overrides['sync_participants'] = int(participants)
    elif options.use_sim_time is not None:
        overrides['use_sim_time'] = bool(options.use_sim_time)
    elif options.use_sim:
        overrides['use_sim_time'] = True
    if options.pose_source is not None and executable in POSE_SOURCE_NODES:
        overrides['pose_source'] = options.pose_source
    if options.map_to_odom == 'ekf':
        if executable == SIMULATOR:
            overrides['publish_map_to_odom'] = False
        elif executable == ekf.EXECUTABLE:
            overrides['publish_map_to_odom'] = True
            overrides['initial_pose_source'] = 'parameter'
    if options.frames_prefix:
        overrides['frame_prefix'] = options.frames_prefix
    return overrides


@dataclass(frozen=True)
class PlannedNode:
    """One node of a run: what ./omni up and the launch file start, from one plan."""
    executable: str
    namespace: str                 # as ROS writes it ('/', '/r1')
    overrides: dict                # over its parameters files
    label: str                     # names it in output and reports ('ekf_node', 'r1/ekf_node')


def node_plan(options: SystemOptions, executables: Iterable[str] | None = None,
              extra_participants: int = 0) -> list[PlannedNode]:
    """The nodes a run starts, in start order: the simulator (when use_sim) and each robot's
    four nodes. One robot: every node in the run's namespace. Two (robots 2): the simulator in
    the run's namespace stepping both (its `robots` parameter, nodelogic.sim.TWO_ROBOTS), and
    robot k's nodes in NS/rk with frame prefix PREFIX + rk/ and its own square (the
    follower's half_side). With sync the simulator waits for every node started here plus
    `extra_participants` (an experiment's recorder)."""
    chosen = system_executables(options)
    if executables is not None:
        wanted = list(executables)
        unknown = set(wanted) - set(chosen)
        if unknown:
            raise LaunchError(f'not part of the system: {", ".join(sorted(unknown))}')
        chosen = [exe for exe in chosen if exe in wanted]
    robot_nodes = [exe for exe in chosen if exe != SIMULATOR]
    participants = len(robot_nodes) * options.robots + extra_participants
    ns = options.ros_namespace
    if options.robots == 1:
        return [PlannedNode(exe, ns, node_overrides(options, exe, participants), exe)
                for exe in chosen]
    plan = []
    if SIMULATOR in chosen:
        overrides = node_overrides(options, SIMULATOR, participants)
        overrides['robots'] = sim.robots_text(sim.TWO_ROBOTS)
        plan.append(PlannedNode(SIMULATOR, ns, overrides, SIMULATOR))
    for robot, half_side in zip(sim.TWO_ROBOTS, sim.TWO_ROBOT_HALF_SIDES):
        robot_ns = ('' if ns == '/' else ns) + '/' + robot.namespace
        for exe in robot_nodes:
            overrides = node_overrides(options, exe, participants)
            overrides['frame_prefix'] = options.frames_prefix + robot.namespace + '/'
            if exe == follower.EXECUTABLE:
                overrides['half_side'] = float(half_side)
            plan.append(PlannedNode(exe, robot_ns, overrides, f'{robot.namespace}/{exe}'))
    return plan


# --- what to start ------------------------------------------------------------------------------
@dataclass(frozen=True)
class ProcessSpec:
    """One child process: `name` prefixes its output and names it in reports."""
    name: str
    argv: tuple[str, ...]
    env: Mapping[str, str] | None = None    # added to the supervisor's environment


def install_prefix() -> str:
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    try:
        return get_package_prefix(PACKAGE)
    except PackageNotFoundError:
        raise LaunchError(f'package {PACKAGE} is not in the ament index: was the workspace '
                          'built and sourced (./omni does both)?') from None


def executable_path(executable: str) -> str:
    """Where `ros2 run modelo_omnidireccional EXECUTABLE` finds it."""
    path = os.path.join(install_prefix(), 'lib', PACKAGE, executable)
    if not os.access(path, os.X_OK):
        raise LaunchError(f'executable {executable} is not installed ({path}): is it listed '
                          'in setup.py and was the workspace rebuilt?')
    return path


def config_path(executable: str) -> str | None:
    """The executable's installed parameters file (share/<pkg>/config), None if it has none."""
    from ament_index_python.packages import get_package_share_directory
    name = CONFIG_FILES.get(executable)
    if name is None:
        return None
    path = os.path.join(get_package_share_directory(PACKAGE), 'config', name)
    return path if os.path.isfile(path) else None


def ros_value(value) -> str:
    """A Python value as `-p name:=VALUE` text (YAML)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return yaml_float(value)    # 1.0e-06: YAML 1.1 reads 1e-06 as text
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(ros_value(v) for v in value) + ']'
    if isinstance(value, str) and not _reads_as_itself(value):
        # rcl reads the value as YAML: a text YAML would read otherwise is single-quoted.
        return "'" + value.replace("'", "''") + "'"
    return str(value)


def _reads_as_itself(text: str) -> bool:
    import yaml
    try:
        return bool(text) and yaml.safe_load(text) == text
    except yaml.YAMLError:
        return False


def node_spec(executable: str, *, params_files: Sequence[str] = (),
              overrides: Mapping[str, object] | None = None,
              ros_args: Sequence[str] = (), name: str | None = None) -> ProcessSpec:
    """`EXE --ros-args --params-file <its yaml> [--params-file F]... [-p k:=v]... [ros_args]`:
    later files override earlier ones, `-p` overrides every file (rcl applies them in order)."""
    argv = [executable_path(executable), '--ros-args']
    default = config_path(executable)
    for path in ([default] if default else []) + list(params_files):
        argv += ['--params-file', path]
    for key, value in (overrides or {}).items():
        argv += ['-p', f'{key}:={ros_value(value)}']
    argv += list(ros_args)
    return ProcessSpec(name or executable, tuple(argv))


def system_specs(*, use_sim: bool = True, pose_source: str | None = None,
                 real_time_factor: float | None = None, params_file: str | None = None,
                 executables: Iterable[str] | None = None, sync: bool = True,
                 sync_extra: Sequence[str] = (), use_sim_time: bool | None = None,
                 map_to_odom: str = 'static',
                 namespace: str = '/', frame_prefix: str | None = None, robots: int = 1,
                 spelling: Mapping[str, str] = UP_SPELLING) -> list[ProcessSpec]:
    """The course system: the simulator (when use_sim) and the four nodes, with use_sim_time on
    every node but the simulator when use_sim (use_sim_time: True or False sets it either way,
    e.g. True without the simulator for the course scene, which publishes /clock).
    pose_source / real_time_factor override the parameters files only when given (a factor of
    0: as fast as the nodes answer, sync only); params_file applies to every node after its
    defaults. `executables` restricts the set (default: all). With sync (and use_sim) the
    simulator runs lock-step and waits for as many participants as nodes are started here
    plus those of sync_extra (e.g. an experiment's recorder), whatever their names. Every node
    goes into `namespace` ('/' the root), with frame_prefix (default: the namespace's, 'r2/'
    for '/r2'). map_to_odom 'ekf': the EKF publishes map -> odom (REP 105), the simulator
    none. Options that cannot run are refused by CHECKS, before anything starts."""
    options = SystemOptions(use_sim=use_sim, use_sim_time=use_sim_time, pose_source=pose_source,
                            real_time_factor=real_time_factor, params_file=params_file,
                            sync=sync, map_to_odom=map_to_odom, namespace=namespace,
                            frame_prefix=frame_prefix, robots=robots)
    check_options(options, spelling)
    files = [os.path.abspath(params_file)] if params_file else []
    return [node_spec(n.executable, params_files=files, overrides=n.overrides,
                      ros_args=[] if n.namespace == '/' else ['-r', f'__ns:={n.namespace}'],
                      name=n.label)
            for n in node_plan(options, executables, len(sync_extra))]


# --- supervision --------------------------------------------------------------------------------
def _pdeathsig_preexec():
    """A preexec_fn that makes the child die with its parent (Linux); a no-op elsewhere."""
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec():
        prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent:      # the parent died before prctl: nobody would stop us
            os._exit(1)
    return preexec


@dataclass
class _Child:
    spec: ProcessSpec
    proc: subprocess.Popen
    readers: list[threading.Thread] = field(default_factory=list)
    early: bool = False       # exited before stop() began
    killed: bool = False      # needed SIGKILL
    signalled: bool = False   # we sent it a stop signal


class NodeSet:
    """Starts ProcessSpecs as children, copies their output with a prefix, stops them all."""

    def __init__(self, specs: Sequence[ProcessSpec], *, stdout: IO[str] | None = None,
                 stderr: IO[str] | None = None, stop_timeout: float = 10.0,
                 term_timeout: float = 5.0, env: Mapping[str, str] | None = None):
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise LaunchError(f'process names must be unique: {names}')
        self.specs = list(specs)
        self.stdout = stdout
        self.stderr = stderr
        self.stop_timeout = stop_timeout
        self.term_timeout = term_timeout
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault('PYTHONUNBUFFERED', '1')
        self.children: list[_Child] = []
        self._lock = threading.Lock()
        self._stopping = False
        self._hurry = False

    # --- lifecycle ------------------------------------------------------------------------------
    def start(self) -> 'NodeSet':
        if self.children:
            raise LaunchError('this node set was started already')
        out = self.stdout or sys.stdout
        err = self.stderr or sys.stderr
        env = dict(self.env)
        if hasattr(out, 'isatty') and out.isatty():
            env.setdefault('RCUTILS_COLORIZED_OUTPUT', '1')
        preexec = _pdeathsig_preexec()
        try:
            for spec in self.specs:
                proc = subprocess.Popen(
                    spec.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE, env={**env, **(spec.env or {})},
                    process_group=0, preexec_fn=preexec, close_fds=True)
                child = _Child(spec, proc)
                self.children.append(child)
                for pipe, sink in ((proc.stdout, out), (proc.stderr, err)):
                    reader = threading.Thread(target=self._copy, args=(spec.name, pipe, sink),
                                              name=f'output of {spec.name}', daemon=True)
                    reader.start()
                    child.readers.append(reader)
        except OSError as exc:
            self.stop()
            raise LaunchError(f'cannot start {spec.name}: {exc}') from None
        return self

    def _copy(self, name: str, pipe, sink) -> None:
        prefix = f'[{name}] '
        with pipe:
            for raw in iter(pipe.readline, b''):
                line = raw.decode('utf-8', errors='replace').rstrip('\n')
                with self._lock:
                    try:
                        sink.write(prefix + line + '\n')
                        sink.flush()
                    except (OSError, ValueError):    # closed or broken sink: keep draining
                        pass

    def exited(self) -> list[str]:
        """Names of the children that are no longer running."""
        return [c.spec.name for c in self.children if c.proc.poll() is not None]

    def running(self) -> list[str]:
        return [c.spec.name for c in self.children if c.proc.poll() is None]

    def wait(self, timeout: float | None = None, poll_period: float = 0.05) -> list[str]:
        """Until a child exits (returns the names of those that did) or `timeout` passes ([])."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            gone = self.exited()
            if gone or not self.children:
                return gone
            if deadline is not None and time.monotonic() >= deadline:
                return []
            time.sleep(poll_period if deadline is None
                       else max(0.0, min(poll_period, deadline - time.monotonic())))

    def hurry(self) -> None:
        """Make a stop() in progress skip its remaining grace periods (a second Ctrl-C)."""
        self._hurry = True

    def stop(self) -> None:
        """SIGINT, bounded waits, then SIGTERM and SIGKILL: first to STOP_FIRST, then to the
        other children; reaps them all."""
        if not self._stopping:
            self._stopping = True
            for child in self.children:
                if child.proc.poll() is not None:
                    child.early = True
        # The data source first, alone, while its readers still acknowledge: a reliable
        # writer whose readers are all going away at once can block inside the middleware
        # (Fast DDS) and then never see the signal. With the source gone the rest is quiet.
        first = [c for c in self.children if c.spec.name in STOP_FIRST and c.proc.poll() is None]
        if first:
            self._stop_group(first)
        self._stop_group([c for c in self.children if c.proc.poll() is None])
        for child in self.children:
            child.proc.wait()
            # Anything the child left in its group (it was the leader) goes with it.
            self._signal(child, signal.SIGKILL)
            for reader in child.readers:
                reader.join(timeout=2.0)

    def _stop_group(self, alive: list[_Child]) -> None:
        """SIGINT, then SIGTERM, each with its grace period, then SIGKILL."""
        for sig, grace in ((signal.SIGINT, self.stop_timeout),
                           (signal.SIGTERM, self.term_timeout)):
            for child in alive:
                child.signalled = True
                self._signal(child, sig)
            alive = self._wait_all(alive, grace)
            if not alive:
                break
        for child in alive:
            child.killed = True
            self._signal(child, signal.SIGKILL)

    def _wait_all(self, children: list[_Child], grace: float) -> list[_Child]:
        deadline = time.monotonic() + grace
        alive = children
        while alive and time.monotonic() < deadline and not self._hurry:
            time.sleep(0.02)
            alive = [c for c in alive if c.proc.poll() is None]
        return [c for c in alive if c.proc.poll() is None]

    @staticmethod
    def _signal(child: _Child, sig: int) -> None:
        try:
            os.killpg(child.proc.pid, sig)
        except (ProcessLookupError, PermissionError):
            pass

    # --- results --------------------------------------------------------------------------------
    @property
    def pids(self) -> dict[str, int]:
        return {c.spec.name: c.proc.pid for c in self.children}

    @property
    def returncodes(self) -> dict[str, int | None]:
        return {c.spec.name: c.proc.poll() for c in self.children}

    def failures(self) -> list[str]:
        """One line per child that did not end well: crashed, died early, or had to be killed."""
        lines = []
        stop_signals = {-signal.SIGINT, -signal.SIGTERM}
        for c in self.children:
            code = c.proc.poll()
            if code is None:
                lines.append(f'{c.spec.name} is still running')
            elif c.killed:
                lines.append(f'{c.spec.name} did not stop within '
                             f'{self.stop_timeout + self.term_timeout:g} s and was killed')
            elif c.early:
                lines.append(f'{c.spec.name} exited early with status {_status(code)}')
            elif code != 0 and not (c.signalled and code in stop_signals):
                lines.append(f'{c.spec.name} exited with status {_status(code)}')
        return lines

    @property
    def ok(self) -> bool:
        return not self.failures()

    def __enter__(self) -> 'NodeSet':
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


def supervise(nodes: NodeSet, stop, say) -> None:
    """Start the set, run until `stop` is true or a child exits, then stop them all."""
    try:
        nodes.start()
        say(f'started {", ".join(s.name for s in nodes.specs)}; Ctrl-C stops them')
        gone: list[str] = []
        while not stop and not gone:
            gone = nodes.wait(timeout=0.2)
        if gone:
            say(f'{", ".join(gone)} exited; stopping the others')
        else:
            say(f'{stop.name}: stopping')
    finally:
        nodes.stop()


def _status(code: int) -> str:
    if code < 0:
        try:
            return f'{code} ({signal.Signals(-code).name})'
        except ValueError:
            return str(code)
    return str(code)
