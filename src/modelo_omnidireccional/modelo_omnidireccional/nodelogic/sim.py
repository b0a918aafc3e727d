"""omni_sim_node's logic: its parameters and configuration, the schedule of instants
(InstantStepper: how the physics steps from one instant to the next and what each instant
holds, in the order it is published), and the messages of the course scene's interface built
from the simulator's outputs (encoders, scans, ground truth, the static transforms, the map of
posts, /clock). The node owns the wall-time stepping, the lock-step phases (see the node's doc)
and the publishers; offline.pipeline runs the same InstantStepper in process."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigError
from ..sim import EncoderReading, GroundTruth, LandmarkScan, Scan
from ..sim.fleet import body_half_extents, check_one_world, show_each_other
from ..sim.world import default_world_path
from . import detector, ekf, follower, odometry
from .lockstep import node_key
from .messages import ODOMETRY_T, set_pose, stamp_msg, tf_msg
from .names import frame_prefix_param, namespace, prefixed, relative
from .params import Param

NODE_NAME = 'omni_sim'
EXECUTABLE = 'omni_sim_node'
CONFIG_FILE = 'omni_sim.yaml'   # config/: its defaults, generated from PARAMS
ENCODERS, SCAN, POSTS = '/robot/encoders', '/robot/front_laser/scan', '/posts'
GROUND_TRUTH, TF, TF_STATIC, CLOCK = '/robot/ground_truth', '/tf', '/tf_static', '/clock'
ENCODERS_T, SCAN_T = 'robmovil_msgs/msg/MultiEncoderTicks', 'sensor_msgs/msg/LaserScan'
POSE_ARRAY_T, POSE_T = 'geometry_msgs/msg/PoseArray', 'geometry_msgs/msg/Pose'
TF_T, CLOCK_T = 'tf2_msgs/msg/TFMessage', 'rosgraph_msgs/msg/Clock'
LANDMARKS_T, LANDMARK_T = 'robmovil_msgs/msg/LandmarkArray', 'robmovil_msgs/msg/Landmark'
LANDMARKS = '/landmarks'   # the landmark sensor's detections (as laser_detector_node's)

# The course system's nodes: the ones a lock-step run waits for.
SYSTEM_NODES = [odometry.NODE_NAME, detector.NODE_NAME, ekf.NODE_NAME, follower.NODE_NAME]
TIMEOUT_ACTIONS = ('continue', 'stop')

PARAMS = [
    Param('world', '', 'World file (YAML); empty: the default course-scene stand-in',
          read_only=True),
    Param('seed', -1, 'Random seed; -1: the world file\'s', (-1, 2**31 - 1), read_only=True),
    Param('real_time_factor', 1.0,
          'Simulated seconds per wall second; with sync, the most it paces to, and 0 (or '
          'max) as fast as the nodes answer', (0.0, 1000.0), aliases={'max': 0.0}),
    Param('sync', False,
          'Lock-step: advance the clock only once the nodes of sync_nodes have processed '
          'everything published up to it (see README, "Lock-step simulation")',
          read_only=True),
    Param('sync_nodes', list(SYSTEM_NODES),
          'Nodes a lock-step run waits for, when sync_participants is 0: fully qualified '
          'names, or relative ones resolved in this node\'s namespace (omni_odometry under '
          '/r2: /r2/omni_odometry)', read_only=True),
    Param('sync_participants', 0,
          'Lock-step: wait for this many participants, whatever their names and namespaces '
          '(each announces its fully qualified name when it acknowledges): every node that '
          'answers before the first instant is waited for, and sync_nodes is not used; 0: '
          'the nodes of sync_nodes', (0, 10_000), read_only=True),
    Param('sync_timeout', 10.0,
          'Lock-step: wall time to wait for the graph to settle before naming the nodes that '
          'did not answer [s]', (0.1, 3600.0)),
    Param('sync_start_timeout', 60.0,
          'Lock-step: wall time to wait for every node of sync_nodes to answer before the '
          'first instant (node start-up and DDS discovery) [s]', (0.1, 3600.0)),
    Param('sync_timeout_action', 'continue',
          'Lock-step, after sync_timeout: continue without the nodes that did not answer '
          '(until they catch up), or stop the simulation (exit status 1)',
          choices=TIMEOUT_ACTIONS),
    # Each tick publishes /clock to every node: 100 Hz of wall time keeps that load low while
    # the clock still advances in 4 x 10 ms = 40 ms steps at a real-time factor of 4.
    Param('step_period', 0.01,
          'Wall period of the stepping timer, and of /clock, without sync [s]',
          (1e-4, 0.1), read_only=True),
    Param('ground_truth_rate', 50.0, 'Rate of /robot/ground_truth (true pose in map) [Hz]',
          (1.0, 1000.0), read_only=True),
    # Every /tf subscriber receives this one too, so it is kept at the encoder rate.
    Param('ground_truth_tf_rate', 20.0,
          'Rate of the TF odom -> base_link_gt (map -> base_link_gt without map -> odom) [Hz]',
          (1.0, 1000.0), read_only=True),
    Param('publish_map_to_odom', True,
          'Publish map -> odom (the start pose) on /tf_static, as the course scene does; '
          'turn off when the EKF publishes it (REP 105 mode): the truth is then published as '
          'map -> base_link_gt, odom being the EKF\'s', read_only=True),
    Param('map_frame', 'map', 'World frame', read_only=True),
    Param('odom_frame', 'odom', 'Odometry frame (its origin is the start pose)', read_only=True),
    Param('base_frame', 'base_link', 'Robot body frame', read_only=True),
    Param('ground_truth_frame', 'base_link_gt', 'Frame of the true body pose', read_only=True),
    Param('laser_frame', 'front_laser', 'Frame of the LiDAR scans', read_only=True),
    frame_prefix_param(),
    Param('robots', '',
          "Robots stepped in this one world, each in a namespace of its own: entries 'NS' or "
          "'NS={x: X, y: Y, yaw_deg: YAW}' separated by ';' (e.g. 'r1; r2={x: 1.0, y: -1.0, "
          "yaw_deg: -90.0}'), NS relative to this node's namespace, the start pose in map [m, "
          "deg] (default: the world's); robot k (from 0) draws its random streams from seed + "
          "k, its topics are under NS and its frames get frame_prefix + NS/, and each one's "
          "LiDAR sees the others' bodies; empty: one robot in this node's namespace, as the "
          "course scene has", read_only=True),
]


@dataclass(frozen=True)
class SimNodeConfig:
    world: str
    seed: int
    real_time_factor: float      # 0: unpaced (sync only)
    sync: bool
    sync_nodes: tuple            # as given: relative names resolve in the node's namespace
    sync_participants: int       # > 0: wait for this many, whoever they are
    sync_timeout: float
    sync_start_timeout: float
    sync_timeout_action: str
    step_period: float
    ground_truth_rate: float
    ground_truth_tf_rate: float
    publish_map_to_odom: bool
    frames: dict
    robots: tuple = ()           # (Robot, ...); one Robot('', None) for the course scene's one
    frame_prefix: str = ''

    def robot_frames(self, robot: 'Robot') -> dict:
        """A robot's frames: frame_prefix + its namespace + '/' before each but the map."""
        if not robot.namespace:
            return self.frames
        return {
            name: frame if name == 'map_frame'
            else self.frame_prefix + robot.namespace + '/' + frame[len(self.frame_prefix):]
            for name, frame in self.frames.items()}


@dataclass(frozen=True)
class Robot:
    """One robot of the simulator: its namespace relative to the node's ('' the node's own)
    and its start pose (x [m], y [m], yaw [rad]) in map, None for the world's."""
    namespace: str
    pose: tuple | None = None

    def topic(self, topic: str) -> str:
        """The name this robot's publisher or subscription of a root-namespace topic constant
        uses: relative, under the robot's namespace; the graph-wide topics stay global."""
        name = relative(topic)
        if not self.namespace or name.startswith('/'):
            return name
        return self.namespace + '/' + name


def parse_robots(text: str) -> tuple:
    """The `robots` parameter as (Robot, ...), or ConfigError saying which entry is wrong."""
    import yaml
    entries = [e.strip() for e in (text or '').split(';')]
    if not any(entries):
        return (Robot(''),)
    robots = []
    for entry in entries:
        if not entry:
            raise ConfigError(f'robots: an empty entry in {text!r} (entries are separated by '
                              "one ';')")
        name, _, pose_text = entry.partition('=')
        name = name.strip()
        if name.startswith('/'):
            raise ConfigError(f'robots: {name!r} must be relative to the simulator\'s namespace '
                              '(no leading /)')
        try:
            namespace(name)
        except ConfigError:
            raise ConfigError(f'robots: {name!r} is not a namespace (letters, digits and '
                              'underscores, not starting with a digit, e.g. r2)') from None
        pose = None
        if pose_text.strip():
            try:
                mapping = yaml.safe_load(pose_text)
            except yaml.YAMLError:
                mapping = None
            keys = ('x', 'y', 'yaw_deg')
            if not isinstance(mapping, dict) or set(mapping) != set(keys) or not all(
                    isinstance(mapping[k], (int, float)) and not isinstance(mapping[k], bool)
                    and math.isfinite(mapping[k]) for k in keys):
                raise ConfigError(f'robots: the pose of {name} must be {{x: X, y: Y, yaw_deg: '
                                  f'YAW}} with finite numbers, got {pose_text.strip()!r}')
            pose = (float(mapping['x']), float(mapping['y']),
                    math.radians(float(mapping['yaw_deg'])))
        robots.append(Robot(name, pose))
    names = [r.namespace for r in robots]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ConfigError(f'robots: {", ".join(twice)} named twice: each robot needs a '
                          'namespace of its own')
    return tuple(robots)


def robots_text(robots) -> str:
    """The `robots` parameter of (Robot, ...): parse_robots' inverse."""
    def entry(robot: Robot) -> str:
        if robot.pose is None:
            return robot.namespace
        x, y, yaw = robot.pose
        return f'{robot.namespace}={{x: {x!r}, y: {y!r}, yaw_deg: {math.degrees(yaw)!r}}}'
    return '; '.join(entry(r) for r in robots)


def check_apart(robots, configs) -> None:
    """ConfigError if two robots start with their bodies overlapping (their footprints'
    circumscribed circles intersect): configs[k] is robot k's SimConfig."""
    for i in range(len(configs)):
        for j in range(i + 1, len(configs)):
            a, b = configs[i], configs[j]
            gap = math.dist(a.initial_pose[:2], b.initial_pose[:2])
            need = math.hypot(*body_half_extents(a)) + math.hypot(*body_half_extents(b))
            if gap <= need:
                raise ConfigError(
                    f'robots: {robots[i].namespace or "(this namespace)"} and '
                    f'{robots[j].namespace or "(this namespace)"} start {gap:.2f} m apart, '
                    f'closer than their bodies allow ({need:.2f} m): give each a pose')


# Two robots in the default world (./omni up --robots 2, the square experiment's --robots 2,
# offline.fleet): r1 laps the seed's 4 m square from the world's start pose, r2 the course
# statement's 2 m square inside it from the corner opposite r1's start. The paths are 1 m
# apart (less the bodies) and the inner robot's LiDAR, facing out as the waypoints do, has the
# outer robot in view for much of its lap.
INNER_HALF_SIDE = 1.0                       # [m] the course statement's 2 m square
INNER_START = (1.0, -1.0, -0.5 * math.pi)   # its corner opposite the world's start pose
TWO_ROBOTS = (Robot('r1'), Robot('r2', INNER_START))
TWO_ROBOT_HALF_SIDES = (2.0, INNER_HALF_SIDE)   # [m] each one's square (the follower's)


def build_config(v: dict) -> SimNodeConfig:
    frames = {k: v[k] for k in ('map_frame', 'odom_frame', 'base_frame', 'ground_truth_frame',
                                'laser_frame')}
    for name, frame in frames.items():
        if not frame:
            raise ConfigError(f'{name} must not be empty')
    frames = prefixed(frames, v['frame_prefix'])
    rtf = v['real_time_factor']
    if not (math.isfinite(rtf) and rtf >= 0):
        raise ConfigError(f'real_time_factor must be positive (or 0 / max with sync), got {rtf!r}')
    if rtf == 0 and not v['sync']:
        raise ConfigError('real_time_factor 0 (max: as fast as the nodes answer) needs sync: '
                          'true; without it the clock follows the wall')
    participants = v['sync_participants']
    nodes = tuple(n.strip() for n in v['sync_nodes'] if n.strip()) if not participants else ()
    if v['sync'] and not nodes and not participants:
        raise ConfigError('sync needs at least one node in sync_nodes, or sync_participants')
    keys = [node_key(n) for n in nodes]
    if len(set(keys)) != len(keys):
        raise ConfigError(f'sync_nodes names a node twice: {keys}')
    return SimNodeConfig(v['world'] or str(default_world_path()), v['seed'], rtf, v['sync'],
                         nodes, participants, v['sync_timeout'], v['sync_start_timeout'],
                         v['sync_timeout_action'], v['step_period'],
                         v['ground_truth_rate'], v['ground_truth_tf_rate'],
                         v['publish_map_to_odom'], frames, parse_robots(v['robots']),
                         v['frame_prefix'])


class SimMessages:
    """The simulator's outputs as messages (through a message factory: rclpy's in the node)."""

    def __init__(self, config: SimNodeConfig, messages, float32_array=lambda a: a,
                 robot: Robot | None = None):
        self.config = config
        # The frames of one robot (the node's own, or one of its robots: robot_frames).
        self.frames = config.frames if robot is None else config.robot_frames(robot)
        self.messages = messages
        self.float32_array = float32_array   # a float32 numpy array as the factory wants it

    def encoders(self, reading):
        msg = self.messages.new(ENCODERS_T)
        msg.header.stamp = stamp_msg(self.messages, reading.stamp)
        msg.header.frame_id = self.frames['base_frame']
        msg.ticks = reading.ticks.astype(int).tolist()
        return msg

    def scan(self, scan):
        msg = self.messages.new(SCAN_T)
        msg.header.stamp = stamp_msg(self.messages, scan.stamp)
        msg.header.frame_id = self.frames['laser_frame']
        msg.angle_min, msg.angle_max = float(scan.angle_min), float(scan.angle_max)
        msg.angle_increment = float(scan.angle_increment)
        msg.time_increment, msg.scan_time = float(scan.time_increment), float(scan.scan_time)
        msg.range_min, msg.range_max = float(scan.range_min), float(scan.range_max)
        msg.ranges = self.float32_array(scan.ranges.astype('<f4'))
        return msg

    def truth(self, gt, odometry: bool, transform: bool) -> list:
        """(topic, message) of the ground truth at its stamp: /robot/ground_truth (Odometry in
        map, child base_link_gt) and/or the TF odom -> base_link_gt, or map -> base_link_gt
        when this simulator does not publish map -> odom (odom is then the EKF's, which moves
        with its corrections: the truth hung off it would not be the truth)."""
        f = self.frames
        out = []
        if odometry:
            msg = self.messages.new(ODOMETRY_T)   # no covariance: the truth is certain
            msg.header.stamp = stamp_msg(self.messages, gt.stamp)
            msg.header.frame_id = f['map_frame']
            msg.child_frame_id = f['ground_truth_frame']
            set_pose(msg.pose.pose, gt.pose_map)
            msg.twist.twist.linear.x = float(gt.twist_body[0])
            msg.twist.twist.linear.y = float(gt.twist_body[1])
            msg.twist.twist.angular.z = float(gt.twist_body[2])
            out.append((GROUND_TRUTH, msg))
        if transform:
            parent, pose = ((f['odom_frame'], gt.pose_odom) if self.config.publish_map_to_odom
                            else (f['map_frame'], gt.pose_map))
            out.append((TF, tf_msg(self.messages, parent, f['ground_truth_frame'], pose,
                                   stamp_msg(self.messages, gt.stamp))))
        return out

    def static_transforms(self, laser_pose, map_to_odom):
        """/tf_static: base_link -> laser, and map -> odom (the start pose) when published."""
        f = self.frames
        zero = stamp_msg(self.messages, 0.0)
        msg = tf_msg(self.messages, f['base_frame'], f['laser_frame'], laser_pose, zero)
        if self.config.publish_map_to_odom:
            msg.transforms = list(msg.transforms) + list(
                tf_msg(self.messages, f['map_frame'], f['odom_frame'], map_to_odom,
                       zero).transforms)
        return msg

    def landmarks(self, scan):
        """/landmarks (robmovil_msgs/LandmarkArray in base_link) of the landmark sensor's
        scan (sim.landmarks.LandmarkScan): what a landmark detector would publish."""
        msg = self.messages.new(LANDMARKS_T)
        msg.header.stamp = stamp_msg(self.messages, scan.stamp)
        msg.header.frame_id = self.frames['base_frame']
        items = []
        for r, b in zip(scan.ranges.tolist(), scan.bearings.tolist()):
            landmark = self.messages.new(LANDMARK_T)
            landmark.range, landmark.bearing = float(r), float(b)
            items.append(landmark)
        msg.landmarks = items
        return msg

    def posts(self, posts):
        msg = self.messages.new(POSE_ARRAY_T)
        msg.header.frame_id = self.frames['map_frame']
        msg.header.stamp = stamp_msg(self.messages, 0.0)
        items = []
        for x, y in np.asarray(posts, dtype=float):
            pose = self.messages.new(POSE_T)
            set_pose(pose, (x, y, 0.0))
            items.append(pose)
        msg.poses = items
        return msg

    def clock(self, clock_ns: int):
        msg = self.messages.new(CLOCK_T)
        msg.clock.sec, msg.clock.nanosec = divmod(int(clock_ns), 1_000_000_000)
        return msg


# --- the schedule of instants ------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class TruthSample:
    """The ground truth at a physics step where one of its rates is due."""

    step: int                    # physics step count at the sample
    ground_truth: GroundTruth
    odometry: bool               # /robot/ground_truth is due (ground_truth_rate)
    transform: bool              # the truth TF is due (ground_truth_tf_rate)


@dataclass(frozen=True, eq=False)
class Instant:
    """What one instant holds: its clock, the ground-truth samples of the steps since the
    previous instant (this one's included), and the sensor readings taken (or delivered) at
    its step, each None when there is none."""

    step: int                    # physics step count at the instant
    clock_ns: int                # [ns] its /clock
    truth: tuple                 # (TruthSample, ...) in step order
    encoders: EncoderReading | None
    scan: Scan | None
    landmarks: LandmarkScan | None

    @property
    def batches(self) -> tuple:
        """((topic, reading), ...): the sensor batches in the order they are published, each
        one waited for in turn (lock-step): the encoders, then the LiDAR scan, then the
        landmark sensor's scan."""
        return tuple((topic, reading) for topic, reading in (
            (ENCODERS, self.encoders), (SCAN, self.scan), (LANDMARKS, self.landmarks))
            if reading is not None)


class InstantStepper:
    """The simulator's schedule of instants, written once for omni_sim_node's lock-step and
    offline.pipeline: ``advance(limit)`` steps the physics to the next instant at which
    something happens (an encoder reading, a scan delivered, a landmark-sensor scan, or the
    physics step ``limit``: the caller's earliest timer; at most a second of sim time) and
    returns it as an Instant. truth_every / truth_tf_every: physics steps between two
    ground-truth samples for /robot/ground_truth and for the truth TF (0: none)."""

    def __init__(self, sim, truth_every: int = 0, truth_tf_every: int = 0):
        # One Simulator, or several sharing one world (sim.fleet.check_one_world): those are
        # stepped together, each one's LiDAR given the others' bodies before every physics step
        # (sim.fleet's rule), and advance_all gives an Instant per robot.
        self.sims = tuple(sim) if isinstance(sim, (list, tuple)) else (sim,)
        if len(self.sims) > 1:
            check_one_world([s.config for s in self.sims])
        self.sim = self.sims[0]
        self._extents = [body_half_extents(s.config) for s in self.sims]
        self.truth_every = int(truth_every)
        self.truth_tf_every = int(truth_tf_every)
        rate = self.sim.config.physics_rate
        self._rate = rate
        self.ns_per_step = 1e9 / rate
        self._max_steps = round(1e9 / self.ns_per_step)   # a second of sim time

    @classmethod
    def at_rates(cls, sim, ground_truth_rate: float,
                 ground_truth_tf_rate: float) -> 'InstantStepper':
        """The node's stepper: the truth rates [Hz] rounded to whole physics steps."""
        physics = (sim[0] if isinstance(sim, (list, tuple)) else sim).config.physics_rate
        return cls(sim, max(1, round(physics / ground_truth_rate)),
                   max(1, round(physics / ground_truth_tf_rate)))

    def clock_ns(self, step: int) -> int:
        """[ns] sim time at physics step `step`: step / physics_rate, rounded."""
        return round(step * 1e9 / self._rate)

    def step_at(self, ns: int) -> int:
        """The first physics step whose time is at or after `ns` [ns] (a timer's call)."""
        return math.ceil(ns / self.ns_per_step - 1e-6)

    def advance(self, limit: int | None = None) -> Instant:
        """Step to the next instant; limit: the physics step of the earliest timer (None:
        none). The physics always steps at least once. One robot's Instant (the first's, when
        there are several: see advance_all)."""
        if len(self.sims) > 1:
            return self.advance_all(limit)[0]
        sim = self.sim
        advance = sim.advance
        step = sim.step_count
        last = self._last_step(step, limit)
        every, tf_every = self.truth_every, self.truth_tf_every
        truth = []
        while True:
            _, encoders, scan = advance()
            step = sim.step_count
            if every or tf_every:
                odometry = bool(every) and step % every == 0
                transform = bool(tf_every) and step % tf_every == 0
                if odometry or transform:
                    truth.append(TruthSample(step, sim.ground_truth(), odometry, transform))
            landmarks = sim.landmarks
            if encoders is not None or scan is not None or landmarks is not None \
                    or step >= last:
                break
        return Instant(step, self.clock_ns(step), tuple(truth), encoders, scan, landmarks)

    def advance_all(self, limit: int | None = None) -> tuple:
        """advance() for every robot: (Instant, ...) in the robots' order, all at one step.
        The instant is the next step at which any robot has a reading (or `limit`); the robots
        of one world share their sensors' rates, so they read at the same steps."""
        sims = self.sims
        if len(sims) == 1:
            return (self.advance(limit),)
        sim = sims[0]
        step = sim.step_count
        last = self._last_step(step, limit)
        every, tf_every = self.truth_every, self.truth_tf_every
        truths = [[] for _ in sims]
        extents = self._extents
        while True:
            show_each_other(sims, extents)
            readings = [s.advance() for s in sims]
            step = sim.step_count
            if every or tf_every:
                odometry = bool(every) and step % every == 0
                transform = bool(tf_every) and step % tf_every == 0
                if odometry or transform:
                    for out, s in zip(truths, sims):
                        out.append(TruthSample(step, s.ground_truth(), odometry, transform))
            landmarks = [s.landmarks for s in sims]
            if step >= last or any(r[1] is not None or r[2] is not None for r in readings) \
                    or any(scan is not None for scan in landmarks):
                break
        clock = self.clock_ns(step)
        return tuple(Instant(step, clock, tuple(truth), r[1], r[2], scan)
                     for truth, r, scan in zip(truths, readings, landmarks))

    def _last_step(self, step: int, limit: int | None) -> int:
        last = step + self._max_steps
        if limit is not None:
            last = min(last, max(step + 1, limit))
        return last
