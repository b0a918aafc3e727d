"""ekf_node (node ekf_localizer): odometry + LiDAR landmarks -> the robot's pose in map.

Subscribes  /robot/odometry (nav_msgs/Odometry: pose of base_link in odom, twist in base_link)
            /landmarks (robmovil_msgs/LandmarkArray: range [m] / bearing [rad] in base_link,
              stamped with the scan's stamp)
            /posts (geometry_msgs/PoseArray in map, transient-local): the map of posts
            /tf, /tf_static (via TransformCache): map -> odom, for the initial pose
            /initialpose (geometry_msgs/PoseWithCovarianceStamped in map, RViz's "2D Pose
              Estimate"): reset the filter to that pose, as AMCL does
Service     ~/reinitialize_global_localization (std_srvs/srv/Empty): forget the pose and find
              it again from the scans (AMCL's name)
Publishes   /tf: map -> base_link_ekf (ekf_frame), and map -> odom with publish_map_to_odom
            /robot/odometry_ekf (nav_msgs/Odometry in map, child ekf_frame: the estimate, its 3x3
              covariance in the (x, y, yaw) block of the 6x6 pose covariance, twist = the
              latest odometry twist)
            /ekf/pose (geometry_msgs/PoseWithCovarianceStamped in map: the same estimate and
              covariance, as AMCL's amcl_pose; RViz and the Foxglove-family 3D panels draw it)
            /ekf/diagnostics (diagnostic_msgs/DiagnosticArray, diagnostics_rate on the node
              clock): one status 'ekf_localizer' with the filter's counters and last NIS, and
              with estimate_odometry_scale the scale estimates scale_x/_y/_yaw and their std;
              always the localization's `state` (INITIALIZING / LOCALIZED / DEGRADED /
              AMBIGUOUS / LOST, level WARN / OK / WARN / WARN / ERROR), `hypotheses`, the
              windowed NIS (`window_nis`, `window_dof`, `window_nis_bound`) and
              `unassociated_fraction` over the window
            /ekf/hypotheses (geometry_msgs/PoseArray in map): every pose hypothesis, after each
              scan (several while AMBIGUOUS)

Topics are relative, named here as they resolve at the root namespace (under /r2:
/r2/robot/...); /tf, /tf_static and /clock are global. frame_prefix (e.g. r2/) prefixes every
frame of the node but map (nodelogic/names.py).

Nothing goes out on /robot/odometry_ekf, /ekf/pose or /tf while the state is INITIALIZING,
AMBIGUOUS or LOST (initialization 'global' before the pose is confirmed, a kidnapping being
resolved): the follower then stops as on a stale pose, and resumes when the pose returns.

The filter is core.ekf.timeline.EkfLocalizer (core.ekf.LandmarkEkf): odometry predicts, each scan
updates at its stamp (rewinding over newer odometry when late). The estimate is published
after every accepted odometry message and every scan with detections, stamped with the
filter's stamp (the header stamp of the input that produced it, kept exactly). /tf is only
published when that stamp is newer than the last one sent (a late scan corrects the estimate
at an older stamp: its result reaches /tf with the next odometry), so TF listeners never see
a repeated stamp; /robot/odometry_ekf is published every time.

Initial pose (never the origin by default): with initial_pose_source 'tf' it is
(map -> odom) o (odom -> base_link of the first odometry message): the node WAITS, with a
throttled warning, until map -> odom is known (the course scene and omni_sim_node publish it);
with 'parameter' it is initial_pose [x, y, yaw], whose default is the course scene's start.

REP 105 mode (publish_map_to_odom true): the node also publishes the correction map -> odom
(EkfLocalizer.map_to_odom()), in the same /tf message as map -> base_link_ekf, so odom,
base_link and the sensors hanging off it are where the filter says, in any viewer, and
base_link_ekf stays for those that follow it. The course scene already publishes map -> odom,
so the default is false; use it with a source that does not (omni_sim_node
publish_map_to_odom:=false: `./omni up --map-to-odom ekf`, the launch file's
map_to_odom:=ekf) and initial_pose_source:=parameter.

Map: /posts replaces the map whenever it changes; an empty or invalid /posts is refused and the
previous map kept. Until /posts arrives, map_file (if set) is the map: a YAML holding either a
list of [x, y] (or [x, y, diameter]) in map [m], or a mapping whose `posts` is such a list or a
world file's `posts: {positions: [...]}` (so worlds/*.yaml work as they are).

Filter parameters mirror core.ekf.EkfConfig (defaults read from it; triples as _x, _y, _yaw).
preset 'seed' sets the fields in which EkfConfig.seed() differs from the defaults (motion_model
velocity, process_noise per_step, association l1, scan_timing arrival, the seed's R and no
scale estimation) whatever those parameters say; with every other parameter at its default
the filter is exactly EkfConfig.seed(). Filter parameters may change at run time: the filter
restarts from its current estimate and covariance, scale estimates included when both
filters estimate them (the replay buffer is forgotten; the counters carry on). Frames, the initial-pose
source, map_file and diagnostics_rate are read-only.
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseArray, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from robmovil_msgs.msg import LandmarkArray
from std_srvs.srv import Empty
from tf2_msgs.msg import TFMessage

from ..core.errors import ConfigError
from ..nodelogic.ekf import (DIAGNOSTICS, FILTER_PARAMS, HYPOTHESES, INITIAL_POSE,
                             NODE_NAME, ODOMETRY_EKF, PARAMS, POSE, TF, EkfNodeConfig,
                             EkfProcessor, build_config, load_map_file)
from ..nodelogic.messages import RclpyMessages
from ..nodelogic.names import relative
from ..ros import qos
from ..ros.lockstep import LockstepNode
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, ParameterError
from ..ros.step_publisher import StepPublisher
from ..ros.tf_cache import TransformCache


class EkfNode(LockstepNode):
    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters)
        cfg = self.params.config
        posts, map_source = None, ''
        if cfg.map_file:
            try:
                posts = load_map_file(cfg.map_file)
            except ConfigError as error:
                raise ParameterError(f'map_file: {error}') from None
            map_source = cfg.map_file
        # /tf only for map -> odom at the start (see on_odometry); /tf_static always.
        self.tf = TransformCache(self, dynamic=cfg.initial_pose_source == 'tf')
        self.processor = EkfProcessor(cfg, RclpyMessages(), self.tf, posts, map_source)

        self.odom_pub = self.create_publisher(Odometry, relative(ODOMETRY_EKF), qos.DEFAULT)
        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, relative(POSE),
                                              qos.DEFAULT)
        self.tf_pub = self.create_publisher(TFMessage, TF, qos.TF)
        self.diagnostics_pub = self.create_publisher(
            DiagnosticArray, relative(DIAGNOSTICS), qos.DEFAULT)
        self.hypotheses_pub = self.create_publisher(PoseArray, relative(HYPOTHESES), qos.DEFAULT)
        self.emit = StepPublisher(self.get_logger(), {ODOMETRY_EKF: self.odom_pub,
                                                        POSE: self.pose_pub,
                                                        TF: self.tf_pub,
                                                        HYPOTHESES: self.hypotheses_pub})
        self.create_subscription(Odometry, relative('/robot/odometry'), self.on_odometry,
                                 qos.DEFAULT)
        self.create_subscription(LandmarkArray, relative('/landmarks'), self.on_landmarks,
                                 qos.DEFAULT)
        self.create_subscription(PoseArray, relative('/posts'), self.on_posts, qos.LATCHED)
        self.create_subscription(PoseWithCovarianceStamped, relative(INITIAL_POSE),
                                 self.on_initial_pose, qos.DEFAULT)
        self.create_service(Empty, '~/reinitialize_global_localization', self.on_reinitialize)
        self.create_timer(1.0 / cfg.diagnostics_rate, self.publish_diagnostics)

        log = self.get_logger()
        log.info(f'filter: {self.describe_filter(cfg)}')
        if cfg.initialization == 'global' and cfg.preset != 'seed':
            log.info('initialization global: the pose is found from the scans against the map')
        elif cfg.initial_pose_source == 'tf':
            log.info(f'initial pose: ({cfg.map_frame} -> {cfg.odom_frame} from TF) o (first '
                     'odometry pose); waiting for both')
            if cfg.publish_map_to_odom:
                log.warn('publish_map_to_odom with initial_pose_source tf: some other source must '
                         f'publish the start {cfg.map_frame} -> {cfg.odom_frame}, and it will '
                         'conflict with ours; initial_pose_source:=parameter is the usual choice')
        else:
            log.info(f'initial pose from parameter initial_pose: {cfg.initial_pose}')
        log.info(f'map: {len(self.posts)} posts from {self.map_source} until /posts arrives'
                 if self.posts is not None else 'map: waiting for /posts')

    # The processor's state, read by the diagnostics, tests and tools as the node's.
    localizer = property(lambda self: self.processor.localizer)
    posts = property(lambda self: self.processor.posts)
    map_source = property(lambda self: self.processor.map_source)
    posts_refused = property(lambda self: self.processor.posts_refused)

    def counters(self) -> dict:
        """Counters of the node's whole life: the filter's plus refusals before it started."""
        return self.processor.counters()

    @staticmethod
    def describe_filter(cfg: EkfNodeConfig) -> str:
        e = cfg.ekf
        association = e.association + (f' (gate p {e.gate_probability:g})'
                                        if e.association == 'mahalanobis' else '')
        return (f'preset {cfg.preset}: motion {e.motion_model}, process noise {e.process_noise}, '
                f'association {association}, scan timing {e.scan_timing}, '
                f'range std {e.range_std:g} m, bearing std {e.bearing_std:g} rad, '
                f'odometry scale {"estimated" if e.estimate_odometry_scale else "fixed at 1"}')

    # --- parameters -----------------------------------------------------------------------------
    def on_parameters(self, cfg: EkfNodeConfig, changed: set[str]) -> None:
        self.processor.config = cfg   # publish_map_to_odom and landmark_timeout change at run time
        if not changed & FILTER_PARAMS:
            return
        self.get_logger().info(f'filter parameters changed '
                               f'({", ".join(sorted(changed & FILTER_PARAMS))}): '
                               f'{self.describe_filter(cfg)}')
        self.emit(self.processor.restart_filter())

    # --- inputs ---------------------------------------------------------------------------------
    def on_posts(self, msg: PoseArray) -> None:
        self.emit(self.processor.on_posts(msg))

    def on_initial_pose(self, msg: PoseWithCovarianceStamped) -> None:
        self.emit(self.processor.on_initial_pose(msg))

    def on_reinitialize(self, request, response):
        self.emit(self.processor.reinitialize())
        return response

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def on_odometry(self, msg: Odometry) -> None:
        waiting = not self.processor.started
        step = self.processor.on_odometry(msg, self._now())
        if waiting and self.processor.started:
            # map -> odom was only needed for the start: no more /tf messages to handle.
            self.tf.stop_dynamic()
        self.emit(step)

    def on_landmarks(self, msg: LandmarkArray) -> None:
        self.emit(self.processor.on_landmarks(msg, self._now()))

    # --- outputs --------------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        now = self.get_clock().now().nanoseconds * 1e-9
        self.diagnostics_pub.publish(
            self.processor.diagnostics(now, self.get_fully_qualified_name()))


def main(args=None) -> int:
    return run(EkfNode, 'ekf_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
