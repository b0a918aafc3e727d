"""omni_sim_node: the built-in stand-in for the course's CoppeliaSim scene, same topics and frames.

Subscribes  /robot/{front_left,front_right,rear_left,rear_right}_wheel/cmd_vel (std_msgs/Float64, rad/s)
            /lockstep/ack (robmovil_msgs/LockstepAck), with sync
Publishes   /robot/encoders (robmovil_msgs/MultiEncoderTicks, 20 Hz)
            /robot/front_laser/scan (sensor_msgs/LaserScan, frame front_laser, 10 Hz)
            /landmarks (robmovil_msgs/LandmarkArray in base_link), only when the world has a
            landmark sensor (sim/landmarks.py): its detections, at its rate
            /posts (geometry_msgs/PoseArray in map, transient-local)
            /robot/ground_truth (nav_msgs/Odometry in map, child base_link_gt, 50 Hz)
            /tf: odom -> base_link_gt;  /tf_static: map -> odom, base_link -> front_laser
              (publish_map_to_odom false: no map -> odom, and the truth is map -> base_link_gt)
            /clock (rosgraph_msgs/Clock): the simulation time, for nodes run with use_sim_time

Topics are relative, named here as they resolve at the root namespace (under /r2:
/r2/robot/...); /tf, /tf_static, /clock and /lockstep/* are global. frame_prefix (e.g. r2/) prefixes every
frame of the node but map (nodelogic/names.py).

Several robots in one world (the robots parameter, e.g. 'r1; r2={x: 1.0, y: -1.0, yaw_deg:
-90.0}'): every robot's topics above under its namespace (/r1/robot/encoders, /r1/posts, ...),
its frames prefixed frame_prefix + r1/, its wheel commands its own, its random streams from
seed + k; one /clock and one lock-step for all, each robot's LiDAR seeing the others' bodies
(sim/fleet.py), its encoder readings and scans published in one batch with the others' of the
same instant (each robot's nodes take only their own).

This node is the clock; it runs on wall time itself. Two ways to move the clock:
- wall time (sync false): a wall timer steps the simulator so that sim time runs
  real_time_factor times faster than wall time, whether or not the nodes keep up;
- lock-step (sync true): the simulator publishes the /clock of an instant (with the
  ground-truth samples since the last one), waits until the graph has settled
  (nodelogic.lockstep: every node waited for (sync_participants of them, whoever answers
  before the first instant, or those named in sync_nodes) has acknowledged it and taken every
  message sent to it), publishes the encoder reading of that instant, waits again, publishes the
  scan, waits again (then the landmark sensor's detections, with one), and only then steps the
  physics to the next instant at which something happens: a reading, a scan, or the earliest
  timer of a node (nodelogic.sim.InstantStepper, the schedule offline.pipeline runs too). The
  run is then the same whatever the machine's speed or load. real_time_factor paces it at most that fast; 0 (or 'max') not at
  all. A node that does not answer within sync_timeout (wall seconds) is named in a warning
  and no longer waited for until it catches up (sync_timeout_action continue), or the
  simulator stops with status 1 (stop).
"""
from __future__ import annotations

import array
import dataclasses
import time

from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from robmovil_msgs.msg import LandmarkArray, LockstepAck, MultiEncoderTicks
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import LaserScan
from std_msgs.msg import Float64
from tf2_msgs.msg import TFMessage

from ..core.errors import ConfigError
from ..core.kinematics import WHEEL_NAMES
from ..nodelogic.lockstep import ACK_TOPIC, INSTANT_TOPIC, Ack, Coordinator
from ..nodelogic.messages import RclpyMessages
from ..nodelogic.names import relative, resolve_node
from ..nodelogic.sim import (CLOCK, ENCODERS, GROUND_TRUTH, LANDMARKS, NODE_NAME, PARAMS, POSTS,
                             SCAN, TF, TF_STATIC, InstantStepper, Robot, SimMessages,
                             SimNodeConfig, build_config, check_apart)
from ..ros import qos
from ..ros.lockstep import ACK_QOS, LockstepNode, LockstepParticipant
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, ParameterError
from ..sim import Simulator, load_world


def _float32_array(values) -> array.array:
    """A float32 numpy array as rclpy takes it for a float32[] field, without a copy per
    element."""
    out = array.array('f')
    out.frombytes(values.tobytes())
    return out


class _RobotIO:
    """One robot of the simulator: its Simulator, messages (its frames) and publishers, its
    topics under its namespace (Robot.topic)."""

    def __init__(self, node, robot: Robot, sim: Simulator, cfg: SimNodeConfig,
                 landmark_sensor: bool):
        self.robot, self.sim = robot, sim
        self.build = SimMessages(cfg, RclpyMessages(), _float32_array, robot)
        name = robot.topic
        self.encoder_pub = node.create_publisher(MultiEncoderTicks, name(ENCODERS), qos.DEFAULT)
        self.scan_pub = node.create_publisher(LaserScan, name(SCAN), qos.DEFAULT)
        # The world's landmark sensor, when it has one: its detections straight on /landmarks
        # (what a landmark detector publishes), after the scan of the same instant.
        self.landmarks_pub = None
        if landmark_sensor:
            self.landmarks_pub = node.create_publisher(LandmarkArray, name(LANDMARKS),
                                                       qos.DEFAULT)
        self.truth_pub = node.create_publisher(Odometry, name(GROUND_TRUTH), qos.DEFAULT)
        self.posts_pub = node.create_publisher(PoseArray, name(POSTS), qos.LATCHED)
        # Each sensor topic of an instant: its publisher (None: not published) and message.
        self.outputs = {ENCODERS: (self.encoder_pub, self.build.encoders),
                        SCAN: (self.scan_pub, self.build.scan),
                        LANDMARKS: (self.landmarks_pub, self.build.landmarks)}
        self.label = robot.namespace or 'the robot'

    def sensor_messages(self, instant) -> list:
        """(topic, publisher, message) of an instant's readings, in the stepper's order."""
        out = []
        for topic, reading in instant.batches:
            publisher, build = self.outputs[topic]
            if publisher is not None:
                out.append((topic, publisher, build(reading)))
        return out


class OmniSimNode(LockstepNode):
    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_change)
        cfg = self.params.config
        if self.get_parameter('use_sim_time').value:
            # The simulator is the clock; on sim time it would wait for itself forever.
            self.set_parameters([Parameter('use_sim_time', value=False)])
            self.get_logger().warn('use_sim_time ignored: this node publishes /clock')
        try:
            sim_config = load_world(cfg.world)
        except ConfigError as exc:
            raise ParameterError(f'world: {exc}') from None
        # Robot k: the world's configuration at its start pose, its random streams from the
        # seed + k (the first robot's exactly the lone robot's).
        configs = [sim_config if r.pose is None else dataclasses.replace(sim_config,
                                                                          initial_pose=r.pose)
                   for r in cfg.robots]
        try:
            check_apart(cfg.robots, configs)
        except ConfigError as exc:
            raise ParameterError(str(exc)) from None
        base_seed = sim_config.seed if cfg.seed < 0 else cfg.seed
        sims = [Simulator(c, seed=(None if cfg.seed < 0 else cfg.seed) if k == 0
                          else base_seed + k) for k, c in enumerate(configs)]
        self.sim = sims[0]
        self.stepper = InstantStepper.at_rates(sims, cfg.ground_truth_rate,
                                               cfg.ground_truth_tf_rate)
        self.build = SimMessages(cfg, RclpyMessages(), _float32_array)   # the clock's
        self.robots = [_RobotIO(self, r, sim, cfg, sim_config.landmark_sensor.enabled)
                       for r, sim in zip(cfg.robots, sims)]
        self.clock_pub = self.create_publisher(Clock, relative(CLOCK), qos.DEFAULT)
        self.tf_pub = self.create_publisher(TFMessage, relative(TF), qos.TF)
        self.tf_static_pub = self.create_publisher(TFMessage, relative(TF_STATIC), qos.TF_STATIC)
        for io in self.robots:
            for index, name in enumerate(WHEEL_NAMES):
                self.create_subscription(
                    Float64, io.robot.topic(f'/robot/{name}_wheel/cmd_vel'),
                    lambda msg, i=index, r=io: self.on_wheel_command(r, i, msg), qos.DEFAULT)
        self.lockstep = None
        if cfg.sync:
            self.lockstep = Coordinator([resolve_node(n, self.get_namespace())
                                         for n in cfg.sync_nodes], cfg.sync_participants)
            self.create_subscription(LockstepAck, ACK_TOPIC, self.on_ack, ACK_QOS)
            self.instant_pub = self.create_publisher(Clock, INSTANT_TOPIC, ACK_QOS)
            # Our own messages, counted from here on, the latched ones below included.
            self.counter = LockstepParticipant(self, acknowledge=False)

        static = None
        for io in self.robots:   # one latched /tf_static message holds every robot's
            msg = io.build.static_transforms(io.sim.laser_pose, io.sim.map_to_odom)
            if static is None:
                static = msg
            else:
                static.transforms = list(static.transforms) + list(msg.transforms)
        self.tf_static_pub.publish(static)
        for io in self.robots:
            io.posts_pub.publish(io.build.posts(io.sim.posts))

        self.anchor_wall = time.monotonic()
        self.anchor_sim = self.sim.time
        self.report_wall, self.report_sim = self.anchor_wall, self.anchor_sim
        if cfg.sync:
            self._start_lockstep()
        else:
            self.publish_clock()
            self.create_timer(cfg.step_period, self.on_step_timer)
        rate = 'as fast as the nodes answer' if cfg.real_time_factor == 0 \
            else f'real-time factor {cfg.real_time_factor:g}'
        mode = ''
        if cfg.sync:
            waited = ', '.join(sorted(self.lockstep.expected)) if cfg.sync_nodes \
                else f'{cfg.sync_participants} participants'
            mode = f'lock-step with {waited}, '
        robots = '' if len(self.robots) == 1 and not cfg.robots[0].namespace else \
            f'robots {", ".join(f"{io.label} (seed {io.sim.seed})" for io in self.robots)}, '
        self.get_logger().info(
            f'world {cfg.world}, seed {self.sim.seed}, {len(self.sim.posts)} posts, '
            f'{robots}{mode}{rate}')

    def on_change(self, config: SimNodeConfig, changed: set[str]) -> None:
        if 'real_time_factor' in changed:   # re-anchor so sim time does not jump
            self.anchor_wall, self.anchor_sim = time.monotonic(), self.sim.time

    def on_wheel_command(self, io: _RobotIO, wheel: int, msg: Float64) -> None:
        result = io.sim.set_wheel_command(wheel, msg.data)
        if not result.accepted:
            where = '' if len(self.robots) == 1 else f'{io.label}: '
            self.get_logger().warn(f'{where}{WHEEL_NAMES[wheel]} wheel command refused: '
                                   f'{result.reason}', throttle_duration_sec=2.0)
        if self.lockstep is not None and self._phase == 'settling':
            self._sync_check()   # this may have been the last message the instant waited for

    # --- wall-time stepping -------------------------------------------------------------------
    def on_step_timer(self) -> None:
        cfg = self.params.config
        wall = time.monotonic()
        target = self.anchor_sim + cfg.real_time_factor * (wall - self.anchor_wall)
        # Never catch up more than a quarter of a wall second at once: if the machine cannot
        # keep the factor, sim time slows down instead of the node freezing in a backlog.
        max_steps = max(1, int(0.25 * cfg.real_time_factor / self.sim.dt))
        outputs = []   # the robots' Instants per physics step, in the stepper's order
        while self.sim.time + 0.5 * self.sim.dt <= target and len(outputs) < max_steps:
            outputs.append(self.stepper.advance_all(self.sim.step_count + 1))
        if len(outputs) == max_steps and self.sim.time + self.sim.dt < target:
            self.get_logger().warn(
                f'cannot keep real_time_factor {cfg.real_time_factor:g}: running slower',
                throttle_duration_sec=10.0)
            self.anchor_wall, self.anchor_sim = wall, self.sim.time
        if not outputs:
            return
        self.publish_clock()
        for instants in outputs:
            for io, instant in zip(self.robots, instants):
                self.publish_instant(io, instant)
        self._report_rate(wall)

    def _report_rate(self, wall: float) -> None:
        if wall - self.report_wall >= 10.0:
            achieved = (self.sim.time - self.report_sim) / (wall - self.report_wall)
            self.get_logger().info(f'sim time {self.sim.time:.1f} s, real-time factor '
                                   f'{achieved:.2f} over the last {wall - self.report_wall:.0f} s')
            self.report_wall, self.report_sim = wall, self.sim.time

    # --- lock-step ----------------------------------------------------------------------------
    # _phase: 'joining' (waiting for every node before the first instant), 'settling' (waiting
    # after a publication), 'pacing' (waiting for the wall clock), 'stopped'.
    def _start_lockstep(self) -> None:
        self._phase = 'joining'
        self._batches: list = []          # what is still to publish at this instant
        self._truth: list = []            # ground truth, published with the next clock
        self._clock_ns = 0
        self._phase_wall = time.monotonic()
        self._clock_sent_wall = self._phase_wall
        self._pacing_timer = None
        self.create_timer(0.25, self._on_watchdog)

    def on_ack(self, msg: LockstepAck) -> None:
        try:
            ack = Ack.from_msg(msg)
        except ValueError as exc:
            self.get_logger().warn(f'lock-step acknowledgement refused: {exc}',
                                   throttle_duration_sec=5.0)
            return
        self.lockstep.receive(ack)
        if self._phase == 'settling' and ack.node not in self.lockstep.awaited \
                and ack.node in self.lockstep.expected:
            self._readmit()
        if self._phase in ('joining', 'settling'):
            self._sync_check()

    def _readmit(self) -> None:
        self._own_counts()
        back = self.lockstep.readmit()
        if back:
            self.get_logger().info(f'lock-step: {", ".join(back)} answers again; waiting '
                                   'for it again')

    def _own_counts(self) -> None:
        subscriptions, publishers = self.counter.counts()
        matched = self.counter.matched() if self._phase == 'joining' else ((), ())
        self.lockstep.own(subscriptions, publishers, *matched)

    def _sync_check(self) -> None:
        self._own_counts()
        if self._phase == 'joining':
            if self.lockstep.start_blockers():
                return
            self.lockstep.start()
            self.get_logger().info('lock-step: every node answered ('
                                   + ', '.join(sorted(self.lockstep.expected))
                                   + '); the clock starts')
            self._batches = []
            self._publish_clock_now()
            self._own_counts()
            if not self.lockstep.settled(self._clock_ns):
                return
        elif not self.lockstep.settled(self._clock_ns):
            return
        self._next_phase()

    def _next_phase(self) -> None:
        """Publish what comes next, for as long as nobody has to answer it."""
        while True:
            if self._batches:
                for publisher, msg in self._batches.pop(0):
                    publisher.publish(msg)
                self._phase, self._phase_wall = 'settling', time.monotonic()
            else:
                self._advance_to_next_instant()
                if self._paced():
                    return
                self._publish_clock_now()
            self._own_counts()
            if not self.lockstep.settled(self._clock_ns):
                return

    def _publish_clock_now(self) -> None:
        """The instant's /clock, then its ground truth (one burst: it needs no answer of its
        own, and a node taking both acknowledges once)."""
        self._send_clock()
        for publisher, msg in self._truth:
            publisher.publish(msg)
        self._truth = []
        self._phase, self._phase_wall = 'settling', self._clock_sent_wall
        self._report_rate(self._phase_wall)

    def _send_clock(self) -> None:
        msg = self.build.clock(self._clock_ns)
        self.instant_pub.publish(msg)   # first: every node learns it before any reaction
        self.clock_pub.publish(msg)
        self._clock_sent_wall = time.monotonic()

    def _paced(self) -> bool:
        """True if the wall clock must catch up first (a timer then resumes the run)."""
        rtf = self.params.config.real_time_factor
        if rtf == 0:
            return False
        due = self.anchor_wall + (self._clock_ns * 1e-9 - self.anchor_sim) / rtf
        wait = due - time.monotonic()
        if wait <= 0:
            if wait < -0.25:   # fell behind the pace: do not race to catch up
                self.anchor_wall, self.anchor_sim = time.monotonic(), self._clock_ns * 1e-9
            return False
        self._phase = 'pacing'
        self._pacing_timer = self.create_timer(wait, self._on_paced)
        return True

    def _on_paced(self) -> None:
        if self._pacing_timer is not None:
            self.destroy_timer(self._pacing_timer)
            self._pacing_timer = None
        if self._phase != 'pacing':
            return
        self._publish_clock_now()
        self._own_counts()
        if self.lockstep.settled(self._clock_ns):
            self._next_phase()

    def _advance_to_next_instant(self) -> None:
        """Step the physics to the next instant that matters (the stepper's schedule: an
        encoder reading, a scan, the earliest timer of an awaited node, at most a second of
        sim time) and queue what it holds. The ground-truth samples on the way go out with the
        instant's clock; bag stamps therefore lag their header stamps by up to the instant
        spacing. Then one batch per sensor reading, in the stepper's order."""
        stepper = self.stepper
        next_timer = self.lockstep.next_timer_ns()
        instants = stepper.advance_all(None if next_timer is None
                                       else stepper.step_at(next_timer))
        self._clock_ns = instants[0].clock_ns
        self._truth = [item for io, instant in zip(self.robots, instants)
                       for sample in instant.truth
                       for item in self.truth_messages(io, sample.ground_truth,
                                                       sample.odometry, sample.transform)]
        # One batch per sensor topic, every robot's reading of it together: each robot's
        # nodes take only their own, so the robots' reactions do not depend on each other.
        batches: dict = {}
        for io, instant in zip(self.robots, instants):
            for topic, publisher, msg in io.sensor_messages(instant):
                batches.setdefault(topic, []).append((publisher, msg))
        self._batches = list(batches.values())

    def _on_watchdog(self) -> None:
        """Wall-time checks of a lock-step run: nodes that do not answer, lost clocks."""
        cfg = self.params.config
        now = time.monotonic()
        if self._phase == 'joining':
            if now - self._phase_wall <= cfg.sync_start_timeout:
                return
            self._own_counts()
            blockers = '; '.join(self.lockstep.start_blockers())
            if cfg.sync_timeout_action == 'stop':
                self.get_logger().error(f'lock-step: cannot start after '
                                        f'{cfg.sync_start_timeout:g} s: {blockers}; stopping '
                                        '(sync_timeout_action stop)')
                self._phase, self.exit_status = 'stopped', 1
                return
            absent = sorted(self.lockstep.expected - set(self.lockstep.acks))
            self.get_logger().warn(f'lock-step: starting after {cfg.sync_start_timeout:g} s '
                                   f'without what is missing: {blockers}')
            self.lockstep.drop(absent, self._clock_ns)
            self.lockstep.forgive()
            self.lockstep.start()
            self._publish_clock_now()
            self._sync_check()
            return
        if self._phase != 'settling':
            return
        self._readmit()
        if now - self._clock_sent_wall > 0.5 and self.lockstep.behind(self._clock_ns):
            # /clock is best effort (rclpy subscribes it so): a lost one is sent again, also
            # to a node that owes only messages (it holds what it takes until that clock).
            self._send_clock()
        if now - self._phase_wall <= cfg.sync_timeout:
            return
        self._own_counts()
        owed = self.lockstep.owed(self._clock_ns)
        if cfg.sync_timeout_action == 'stop':
            self.get_logger().error(f'lock-step: no answer within {cfg.sync_timeout:g} s at '
                                    f'{self._clock_ns * 1e-9:.3f} s of sim time: '
                                    + '; '.join(owed) + '; stopping (sync_timeout_action stop)')
            self._phase = 'stopped'
            self.exit_status = 1
            return
        behind = self.lockstep.behind(self._clock_ns)
        self.get_logger().warn(f'lock-step: no answer within {cfg.sync_timeout:g} s at '
                               f'{self._clock_ns * 1e-9:.3f} s of sim time: '
                               + '; '.join(owed) + '; going on without '
                               + (', '.join(behind) if behind else 'the missing messages')
                               + ' until it catches up')
        self.lockstep.drop(behind, self._clock_ns)
        self.lockstep.forgive()
        self._sync_check()

    # --- messages -----------------------------------------------------------------------------
    def publish_clock(self) -> None:
        self.clock_pub.publish(self.build.clock(self.stepper.clock_ns(self.sim.step_count)))

    def publish_instant(self, io: _RobotIO, instant) -> None:
        """Everything an instant of one physics step holds for one robot, at once (wall
        time): its sensor readings in the stepper's order, then its ground truth."""
        for _topic, publisher, msg in io.sensor_messages(instant):
            publisher.publish(msg)
        for sample in instant.truth:
            for publisher, msg in self.truth_messages(io, sample.ground_truth,
                                                      sample.odometry, sample.transform):
                publisher.publish(msg)

    def truth_messages(self, io: _RobotIO, gt, odometry: bool, transform: bool) -> list:
        """A robot's ground-truth messages due (the stepper says which): (publisher,
        message). /robot/ground_truth is for observers (recorders, viewers): built only for
        them."""
        odometry = odometry and io.truth_pub.get_subscription_count() > 0
        if not (odometry or transform):
            return []
        publisher = {GROUND_TRUTH: io.truth_pub, TF: self.tf_pub}
        return [(publisher[topic], msg) for topic, msg in io.build.truth(gt, odometry,
                                                                        transform)]


def main(args=None) -> int:
    return run(OmniSimNode, 'omni_sim_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
