"""The scene in rerun's web viewer, served on this machine (`./omni view --rerun [BAG]`; the
optional extra of `make setup-viewer`). The browser needs nothing from outside.

rerun-sdk's own serve functions listen on every interface, so the server is rerun's bundled
command line, `rerun --serve-web --bind HOST`, owned by this process (stopped with SIGTERM,
then SIGKILL) and run with its analytics off. This process logs to it over gRPC:

  /map/posts                   cylinders from /posts                          (static)
  /map/ekf                     the EKF pose (/robot/odometry_ekf), with the robot's box
  /map/ekf/laser/scan          the scan's points, in the laser frame (/tf_static)
  /map/ekf_covariance          the 3-sigma ellipse of the EKF's x-y covariance
  /map/paths/{truth,odometry,ekf}   the three paths (odometry moved into map by map -> odom)
  /map/waypoints               /trajectory_waypoints
  /errors/{position,yaw}       EKF minus ground truth, over sim time
  /wheels/{fl,fr,rl,rr}        the wheel commands
rerun's logging costs milliseconds per call, so poses and scans are logged at most POSE_HZ,
the covariance COVARIANCE_HZ and the paths PATHS_HZ (wall time): the view never falls behind
the graph, and the graph is not slowed by it.
"""
from __future__ import annotations

import collections
import importlib.util
import math
import os
import signal
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

from .server import ViewerError

INSTALL_HINT = ("the rerun viewer is an optional extra (about 700 MB): run 'make setup-viewer', "
                'then ./omni view --rerun again')
WEB_PORT = 9090
GRPC_PORT = 9876
MEMORY_LIMIT = '256MiB'     # what the server keeps for late browsers
POSE_HZ, COVARIANCE_HZ, PATHS_HZ = 20.0, 5.0, 1.0
PATH_POINTS = 1000          # a path is decimated to this many points per log
WHEELS = {'fl': 'front_left', 'fr': 'front_right', 'rl': 'rear_left', 'rr': 'rear_right'}
COLOURS = {'truth': (48, 209, 88), 'odometry': (255, 159, 10), 'ekf': (10, 132, 255)}
START_TIMEOUT = 30.0        # [s] for the server's ports to accept connections


def available() -> bool:
    return importlib.util.find_spec('rerun') is not None


def require() -> None:
    if not available():
        raise ViewerError(INSTALL_HINT)


def page_url(host: str, web_port: int, grpc_port: int) -> str:
    from urllib.parse import quote
    return (f'http://{host}:{web_port}/?url='
            + quote(f'rerun+http://{host}:{grpc_port}/proxy', safe=''))


# --- the scene ------------------------------------------------------------------------------
def _yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def _seconds(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


class _Every:
    """True at most `hz` times per wall second."""

    def __init__(self, hz: float):
        self.period, self.next = 1.0 / hz, 0.0

    def __call__(self) -> bool:
        now = time.monotonic()
        if now < self.next:
            return False
        self.next = now + self.period
        return True


class Scene:
    """Logs messages (rclpy's or rosbags': the same fields) to the current rerun recording."""

    def __init__(self, say=print):
        import rerun as rr
        self.rr = rr
        self.say = say
        self.refused: set[str] = set()
        self.truth = None
        self.map_to_odom = None      # (x, y, yaw)
        self.paths = {k: collections.deque(maxlen=20000) for k in COLOURS}
        self.pose_due, self.scan_due = _Every(POSE_HZ), _Every(POSE_HZ)
        self.cov_due, self.paths_due = _Every(COVARIANCE_HZ), _Every(PATHS_HZ)
        self.sim = 0.0
        rr.log('/map', rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rr.log('/map/ekf/body', rr.Boxes3D(half_sizes=[[0.2, 0.15, 0.05]],
                                           centers=[[0, 0, 0.05]], colors=[COLOURS['ekf']],
                                           fill_mode='solid'), static=True)
        rr.log('/errors/position', rr.SeriesLines(names='EKF position error [m]'), static=True)
        rr.log('/errors/yaw', rr.SeriesLines(names='EKF yaw error [rad]'), static=True)
        self.handlers = {
            '/posts': self.posts, '/tf_static': self.tf_static,
            '/robot/front_laser/scan': self.scan, '/robot/odometry_ekf': self.ekf,
            '/robot/odometry': self.odometry, '/robot/ground_truth': self.ground_truth,
            '/trajectory_waypoints': self.waypoints, '/clock': self.clock}
        for short, name in WHEELS.items():
            self.handlers[f'/robot/{name}_wheel/cmd_vel'] = (
                lambda msg, short=short: self.wheel(short, msg))

    def on(self, topic: str, msg) -> None:
        handler = self.handlers.get(topic)
        if handler is not None:
            try:
                handler(msg)
            except (AttributeError, TypeError, ValueError, IndexError) as exc:
                # a message of another shape (another robot's types): say so once, go on
                if topic not in self.refused:
                    self.refused.add(topic)
                    self.say(f'{topic} not shown: {type(exc).__name__}: {exc}')
        if self.paths_due():
            self.log_paths()

    def _at(self, stamp) -> None:
        self.sim = _seconds(stamp)
        self.rr.set_time('sim', duration=self.sim)

    def clock(self, msg) -> None:
        self.sim = _seconds(msg.clock)

    def posts(self, msg) -> None:
        rr = self.rr
        centres = [[p.position.x, p.position.y, 0.25] for p in msg.poses]
        rr.log('/map/posts', rr.Cylinders3D(lengths=[0.5] * len(centres),
                                            radii=[0.05] * len(centres), centers=centres,
                                            colors=[(200, 140, 40)] * len(centres)),
               static=True)

    def tf_static(self, msg) -> None:
        rr = self.rr
        for t in msg.transforms:
            tr, q = t.transform.translation, t.transform.rotation
            pair = (t.header.frame_id.lstrip('/'), t.child_frame_id.lstrip('/'))
            if pair == ('base_link', 'front_laser'):
                rr.log('/map/ekf/laser', rr.Transform3D(
                    translation=[tr.x, tr.y, tr.z], quaternion=rr.Quaternion(
                        xyzw=[q.x, q.y, q.z, q.w])), static=True)
            elif pair == ('map', 'odom'):
                self.map_to_odom = (tr.x, tr.y, _yaw(q))

    def scan(self, msg) -> None:
        import numpy as np
        if not self.scan_due():
            return
        r = np.asarray(msg.ranges, dtype=np.float32)
        a = msg.angle_min + msg.angle_increment * np.arange(len(r), dtype=np.float32)
        ok = np.isfinite(r) & (r >= msg.range_min) & (r <= msg.range_max)
        points = np.c_[r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok]), np.zeros(ok.sum())]
        self._at(msg.header.stamp)
        self.rr.log('/map/ekf/laser/scan', self.rr.Points3D(points, radii=0.02,
                                                            colors=(255, 59, 48)))

    def ekf(self, msg) -> None:
        import numpy as np
        rr = self.rr
        p, yaw = msg.pose.pose.position, _yaw(msg.pose.pose.orientation)
        self.paths['ekf'].append((p.x, p.y, 0.01))
        if self.truth is not None:
            tx, ty, tyaw = self.truth
            self._at(msg.header.stamp)
            rr.log('/errors/position', rr.Scalars(math.hypot(p.x - tx, p.y - ty)))
            rr.log('/errors/yaw', rr.Scalars(math.remainder(yaw - tyaw, math.tau)))
        if self.pose_due():
            self._at(msg.header.stamp)
            rr.log('/map/ekf', rr.Transform3D(translation=[p.x, p.y, 0.0], quaternion=(
                rr.Quaternion(xyzw=[0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)]))))
        if self.cov_due():
            c = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)[:2, :2]
            w, v = np.linalg.eigh(c)
            w = np.sqrt(np.clip(w, 0.0, None))
            angle = math.atan2(v[1, 1], v[0, 1])
            self._at(msg.header.stamp)
            rr.log('/map/ekf_covariance', rr.Ellipsoids3D(
                centers=[[p.x, p.y, 0.02]], half_sizes=[[3 * w[1], 3 * w[0], 0.001]],
                quaternions=[rr.Quaternion(xyzw=[0, 0, math.sin(angle / 2),
                                                 math.cos(angle / 2)])],
                colors=[COLOURS['ekf']], fill_mode='majorwireframe'))

    def odometry(self, msg) -> None:
        if self.map_to_odom is None:
            return
        x0, y0, a = self.map_to_odom
        p = msg.pose.pose.position
        self.paths['odometry'].append((x0 + math.cos(a) * p.x - math.sin(a) * p.y,
                                       y0 + math.sin(a) * p.x + math.cos(a) * p.y, 0.01))

    def ground_truth(self, msg) -> None:
        p = msg.pose.pose.position
        self.truth = (p.x, p.y, _yaw(msg.pose.pose.orientation))
        self.paths['truth'].append((p.x, p.y, 0.01))

    def waypoints(self, msg) -> None:
        rr = self.rr
        poses = [getattr(p, 'pose', p) for p in msg.poses]   # PoseArray or Path
        points = [[p.position.x, p.position.y, 0.005] for p in poses]
        if len(points) > 1:
            rr.log('/map/waypoints', rr.LineStrips3D([points + points[:1]],
                                                     colors=[(142, 142, 147)], radii=[0.008]),
                   static=True)

    def wheel(self, short: str, msg) -> None:
        self.rr.set_time('sim', duration=self.sim)
        self.rr.log(f'/wheels/{short}', self.rr.Scalars(msg.data))

    def log_paths(self) -> None:
        import numpy as np
        rr = self.rr
        rr.set_time('sim', duration=self.sim)
        for name, points in self.paths.items():
            if len(points) > 1:
                array = np.asarray(points)[::max(1, len(points) // PATH_POINTS)]
                rr.log(f'/map/paths/{name}', rr.LineStrips3D([array], colors=[COLOURS[name]],
                                                             radii=[0.01]))


def blueprint():
    import rerun.blueprint as rrb
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name='map', origin='/map', eye_controls=rrb.EyeControls3D(
                position=(0.5, -6.5, 7.5), look_target=(0, 0, 0))),
            rrb.Vertical(rrb.TimeSeriesView(name='EKF error', origin='/errors'),
                         rrb.TimeSeriesView(name='wheel commands [rad/s]', origin='/wheels')),
            column_shares=[2, 1]),
        collapse_panels=True)


# --- the server -------------------------------------------------------------------------------
def _port_free(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _die_with_parent():
    import ctypes
    try:
        ctypes.CDLL(None).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _binary() -> str:
    """rerun's own executable. Not the `rerun` console script: that is a Python wrapper that
    runs the binary as its child, so stopping the wrapper leaves the server running."""
    spec = importlib.util.find_spec('rerun_cli')
    if spec is None or not spec.origin:
        raise ViewerError(INSTALL_HINT)
    path = Path(spec.origin).parent / 'rerun'
    if not os.access(path, os.X_OK):
        raise ViewerError(f'{path} is missing: reinstall the extra with make setup-viewer')
    return str(path)


def start_server(host: str, web_port: int, grpc_port: int, config_dir: Path):
    """The `rerun --serve-web` process, both ports on `host`, once they accept connections."""
    for port in (web_port, grpc_port):
        if not _port_free(host, port):
            raise ViewerError(f'cannot listen on {host}:{port}: port {port} is already in use '
                              '(another viewer? pick the page port with --port)')
    exe = _binary()
    env = dict(os.environ, XDG_CONFIG_HOME=str(config_dir),
               XDG_DATA_HOME=str(config_dir / 'data'))
    subprocess.run([exe, 'analytics', 'disable'], env=env, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL, timeout=START_TIMEOUT, check=False)
    log = open(config_dir / 'server.log', 'w')
    proc = subprocess.Popen(
        [exe, '--serve-web', '--bind', host, '--port', str(grpc_port), '--web-viewer-port',
         str(web_port), '--server-memory-limit', MEMORY_LIMIT, '--hide-welcome-screen'],
        env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=log, preexec_fn=_die_with_parent)
    log.close()
    deadline = time.monotonic() + START_TIMEOUT
    for port in (grpc_port, web_port):
        while True:
            try:
                socket.create_connection((host, port), timeout=0.2).close()
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    stop_server(proc)
                    raise ViewerError('the rerun server did not start: '
                                      + (config_dir / 'server.log').read_text()[-300:].strip())
                time.sleep(0.1)
    return proc


def stop_server(proc) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _disconnect(rr) -> None:
    """Bounded: a slow browser can keep rerun's flush waiting for many seconds."""
    try:
        rr.get_global_data_recording().flush(timeout_sec=2.0)
    except RuntimeError:
        pass
    thread = threading.Thread(target=rr.disconnect, daemon=True)
    thread.start()
    thread.join(3.0)


# --- sources --------------------------------------------------------------------------------
def _live(scene: Scene, stop) -> None:
    import rclpy
    from rclpy.context import Context
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from ..offline.bags import LATCHED_TOPICS
    from ..offline.recorder import message_class
    from ..ros.node_main import make_executor
    latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    volatile = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    context = Context()
    rclpy.init(context=context, signal_handler_options=SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node('omni_viewer_rerun', context=context)
        executor = make_executor(context=context)
        executor.add_node(node)
        subscribed: set[str] = set()
        next_poll = 0.0
        while not stop:
            if time.monotonic() >= next_poll:
                next_poll = time.monotonic() + 0.5
                for topic, types in node.get_topic_names_and_types():
                    if topic in scene.handlers and topic not in subscribed:
                        publishers = node.get_publishers_info_by_topic(topic)
                        if not publishers:
                            continue   # its QoS is not known yet
                        subscribed.add(topic)
                        transient = topic in LATCHED_TOPICS or all(
                            p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                            for p in publishers)
                        node.create_subscription(
                            message_class(types[0]), topic,
                            lambda msg, topic=topic: scene.on(topic, msg),
                            latched if transient else volatile)
            executor.spin_once(timeout_sec=0.05)
        executor.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def _bag(scene: Scene, stop, bag, rate: float) -> None:
    from ..offline.bags import deserialize, ensure_types, open_bag, typestore
    from .server import PlaybackClock
    reader = open_bag(bag)
    try:
        store = typestore()
        connections = [c for c in reader.connections if c.topic in scene.handlers]
        ensure_types(store, {c.msgtype for c in connections})
        clock = PlaybackClock(int(reader.start_time), speed=rate)
        clock.start(time.monotonic())
        for connection, t, raw in reader.messages(connections=connections):
            while not stop and (delay := clock.due(t) - time.monotonic()) > 0:
                time.sleep(min(delay, 0.05))
            if stop:
                return
            scene.on(connection.topic, deserialize(store, raw, connection.msgtype))
    finally:
        reader.close()


def run(host: str, port: int | None, stop, bag=None, rate: float = 1.0, say=print) -> None:
    """Serve the web viewer on host:port (default 9090, gRPC on 9876) and log the live graph,
    or `bag` at `rate`, until `stop` is true (or the bag ends: the page keeps it until Ctrl-C)."""
    require()
    import rerun as rr
    web_port = WEB_PORT if port is None else port
    grpc_port = GRPC_PORT if port is None else port + 1
    with tempfile.TemporaryDirectory(prefix='omni-rerun-') as tmp:
        server = start_server(host, web_port, grpc_port, Path(tmp))
        try:
            rr.init('omni_view', spawn=False)
            rr.connect_grpc(f'rerun+http://{host}:{grpc_port}/proxy',
                            default_blueprint=blueprint())
            scene = Scene(say)
            say(f'open {page_url(host, web_port, grpc_port)} in a browser; Ctrl-C stops')
            if bag is None:
                _live(scene, stop)
            else:
                _bag(scene, stop, bag, rate)
                if not stop:
                    scene.log_paths()
                    say('end of the bag; the page keeps it until Ctrl-C')
                while not stop:
                    time.sleep(0.1)
            _disconnect(rr)
        finally:
            stop_server(server)
