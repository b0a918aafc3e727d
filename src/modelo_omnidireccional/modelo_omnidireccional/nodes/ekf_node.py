"""ekf_node (node ekf_localizer): odometry + LiDAR landmarks -> the robot's pose in map.

Subscribes  /robot/odometry (nav_msgs/Odometry: pose of base_link in odom, twist in base_link)
            /landmarks (robmovil_msgs/LandmarkArray: range [m] / bearing [rad] in base_link,
              stamped with the scan's stamp)
            /posts (geometry_msgs/PoseArray in map, transient-local): the map of posts
            /tf, /tf_static (via TransformCache): map -> odom, for the initial pose
Publishes   /tf: map -> base_link_ekf (ekf_frame), or map -> odom with publish_map_to_odom
            /robot/odometry_ekf (nav_msgs/Odometry in map, child ekf_frame: the estimate, its 3x3
              covariance in the (x, y, yaw) block of the 6x6 pose covariance, twist = the
              latest odometry twist)
            /ekf/diagnostics (diagnostic_msgs/DiagnosticArray, diagnostics_rate on the node
              clock): one status 'ekf_localizer' with the filter's counters and last NIS, and
              with estimate_odometry_scale the scale estimates scale_x/_y/_yaw and their std

The filter is core.localizer.EkfLocalizer (core.ekf.LandmarkEkf): odometry predicts, each scan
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

REP 105 mode (publish_map_to_odom true): the node publishes the correction map -> odom
(EkfLocalizer.map_to_odom()) instead of map -> base_link_ekf. The course scene already
publishes map -> odom, so the default is false; use it with a source that does not (e.g.
omni_sim_node publish_map_to_odom:=false) and initial_pose_source:=parameter.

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

import math
from dataclasses import dataclass, fields

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseArray
from nav_msgs.msg import Odometry
from rclpy.node import Node
from robmovil_msgs.msg import LandmarkArray
from tf2_msgs.msg import TFMessage

from ..core.ekf import ASSOCIATIONS, MOTION_MODELS, PROCESS_NOISE_MODELS, SCAN_TIMINGS, EkfConfig
from ..core.errors import ConfigError
from ..sim.config import DEFAULT_INITIAL_POSE
from ..nodelogic.ekf import COUNTER_KEYS, ODOMETRY_EKF, TF, EkfProcessor, load_map_file
from ..nodelogic.messages import RclpyMessages, all_finite
from ..ros import qos
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param, ParameterError
from ..ros.step_publisher import StepPublisher
from ..ros.tf_cache import TransformCache

NODE_NAME = 'ekf_localizer'
PRESETS = ('default', 'seed')
INITIAL_POSE_SOURCES = ('tf', 'parameter')
AXES = ('x', 'y', 'yaw')

_D = EkfConfig()
_SEED = EkfConfig.seed()
# The fields EkfConfig.seed() changes, with the seed's values (read from the core).
SEED_OVERRIDES = {f.name: getattr(_SEED, f.name) for f in fields(EkfConfig)
                  if getattr(_SEED, f.name) != getattr(_D, f.name)}

# EkfConfig triples -> parameter prefix (one parameter per axis: prefix_x, prefix_y, prefix_yaw).
TRIPLE_FIELDS = {'step_noise_std': 'step_noise_std', 'noise_density': 'noise_density',
                 'noise_per_distance': 'noise_per_distance',
                 'initial_covariance_diagonal': 'initial_variance',
                 'initial_scale_std': 'initial_scale_std',
                 'scale_noise_density': 'scale_noise_density',
                 'reacquire_std': 'reacquire_std'}
SCALAR_FIELDS = ('motion_model', 'process_noise', 'estimate_odometry_scale', 'range_std',
                 'bearing_std', 'association', 'gate_probability', 'ambiguity_margin',
                 'scan_timing', 'buffer_duration', 'reacquire_after_scans')


def _triple(prefix: str, values, description: str, units: tuple, value_range) -> list[Param]:
    return [Param(f'{prefix}_{axis}', float(value), f'{description}, {axis} [{unit}]', value_range)
            for axis, value, unit in zip(AXES, values, units)]


PARAMS = [
    Param('preset', 'default',
          "'seed': the seed's filter (EkfConfig.seed(): velocity model, per-step Q, L1 "
          "association, update on arrival, R 0.1 m / 5 deg, three states), overriding the "
          "parameters it differs in; 'default': the parameters as given", choices=PRESETS),
    Param('motion_model', _D.motion_model,
          'Prediction increment: the odometry pose increment, or the seed\'s twist * dt',
          choices=MOTION_MODELS),
    Param('process_noise', _D.process_noise,
          'Process noise Q: per_second (noise_density and noise_per_distance, independent of '
          'the odometry rate) or per_step (the seed\'s step_noise_std per odometry message)',
          choices=PROCESS_NOISE_MODELS),
    *_triple('step_noise_std', _D.step_noise_std,
             'Per-step Q standard deviation (process_noise per_step), map frame',
             ('m', 'm', 'rad'), (0.0, 100.0)),
    *_triple('noise_density', _D.noise_density,
             'Random slip density (process_noise per_second), body frame',
             ('m/sqrt(s)', 'm/sqrt(s)', 'rad/sqrt(s)'), (0.0, 100.0)),
    *_triple('noise_per_distance', _D.noise_per_distance,
             'Noise per distance travelled (process_noise per_second), body frame',
             ('sqrt(m)', 'sqrt(m)', 'sqrt(rad)'), (0.0, 100.0)),
    Param('estimate_odometry_scale', _D.estimate_odometry_scale,
          'Estimate the odometry\'s systematic scale factors (ground truth / odometry, body x, '
          'y, yaw) as three extra states'),
    *_triple('initial_scale_std', _D.initial_scale_std,
             'Prior std of the odometry scale factor around 1 (estimate_odometry_scale)',
             ('-', '-', '-'), (1e-9, 10.0)),
    *_triple('scale_noise_density', _D.scale_noise_density,
             'Random walk density of the odometry scale factor (estimate_odometry_scale)',
             ('1/sqrt(s)', '1/sqrt(s)', '1/sqrt(s)'), (0.0, 10.0)),
    Param('range_std', float(_D.range_std), 'Landmark range noise, 1 sigma [m]', (0.0, 100.0)),
    Param('bearing_std', float(_D.bearing_std), 'Landmark bearing noise, 1 sigma [rad]',
          (0.0, math.pi)),
    Param('association', _D.association,
          'Data association: chi^2-gated nearest neighbour (mahalanobis) or the seed\'s '
          'ungated min |d range| + |d bearing| (l1)', choices=ASSOCIATIONS),
    Param('gate_probability', float(_D.gate_probability),
          'Mahalanobis gate: a detection is accepted inside the chi^2 (2 DoF) quantile of this '
          'probability, in (0, 1)', (0.0, 1.0)),
    Param('ambiguity_margin', float(_D.ambiguity_margin),
          'A detection is ambiguous unless the runner-up post\'s squared Mahalanobis distance '
          'exceeds the best one\'s by this much [-]', (0.0, 1e6)),
    *_triple('initial_variance', _D.initial_covariance_diagonal,
             'Initial covariance diagonal (Sigma0)', ('m^2', 'm^2', 'rad^2'), (0.0, 1e6)),
    Param('scan_timing', _D.scan_timing,
          'Scans applied at their stamp (rewinding over newer odometry) or, as the seed, to the '
          'latest state on arrival', choices=SCAN_TIMINGS),
    Param('buffer_duration', float(_D.buffer_duration),
          'Odometry and scans kept for late scans [s]', (0.0, 60.0)),
    Param('reacquire_after_scans', _D.reacquire_after_scans,
          'Lost after this many consecutive scans with >= 2 posts outside the gate and more '
          'rejected than accepted: each one widens the pose covariance by reacquire_std^2; '
          '0: never',
          (0, 1000)),
    *_triple('reacquire_std', _D.reacquire_std,
             'Pose standard deviation added per lost scan', ('m', 'm', 'rad'), (0.0, 100.0)),

    Param('initial_pose_source', 'tf',
          'Initial pose: tf = (map -> odom from TF) o (first odometry pose), waiting for '
          'map -> odom; parameter = initial_pose', read_only=True, choices=INITIAL_POSE_SOURCES),
    Param('initial_pose', [float(v) for v in DEFAULT_INITIAL_POSE],
          'Initial pose [x m, y m, yaw rad] of base_link in map, used with initial_pose_source '
          'parameter (default: the course scene\'s start)', read_only=True),
    Param('map_file', '',
          'YAML map used until /posts arrives: a list of [x, y], or a world file (its '
          'posts.positions); empty: wait for /posts', read_only=True),
    Param('publish_map_to_odom', False,
          'REP 105: publish map -> odom (the correction) instead of map -> ekf_frame; off '
          'because the course scene publishes map -> odom'),
    Param('map_frame', 'map', 'Fixed frame of the posts and of the estimate', read_only=True),
    Param('odom_frame', 'odom', 'Frame of the odometry pose', read_only=True),
    Param('base_frame', 'base_link', 'Robot body frame of the odometry and the landmarks',
          read_only=True),
    Param('ekf_frame', 'base_link_ekf', 'Child frame of the published estimate', read_only=True),
    Param('diagnostics_rate', 1.0, 'Rate of /ekf/diagnostics, on the node clock [Hz]',
          (0.01, 100.0), read_only=True),
    Param('landmark_timeout', 5.0,
          'Diagnostics turn WARN when no landmark was accepted for this long (node clock) [s]',
          (0.0, 1e6)),
]

FILTER_PARAMS = {'preset', *SCALAR_FIELDS,
                 *(f'{prefix}_{axis}' for prefix in TRIPLE_FIELDS.values() for axis in AXES)}


@dataclass(frozen=True)
class EkfNodeConfig:
    ekf: EkfConfig
    preset: str
    initial_pose_source: str
    initial_pose: tuple
    map_file: str
    publish_map_to_odom: bool
    map_frame: str
    odom_frame: str
    base_frame: str
    ekf_frame: str
    diagnostics_rate: float
    landmark_timeout: float


def ekf_config(v: dict) -> EkfConfig:
    """The EkfConfig of the parameter values v (preset applied)."""
    values = {name: v[name] for name in SCALAR_FIELDS}
    for field, prefix in TRIPLE_FIELDS.items():
        values[field] = tuple(v[f'{prefix}_{axis}'] for axis in AXES)
    # LandmarkArray carries no per-detection covariance: R is always the configured one.
    values['measurement_noise'] = 'config'
    if v['preset'] == 'seed':
        values.update(SEED_OVERRIDES)
    return EkfConfig(**values)


def build_config(v: dict) -> EkfNodeConfig:
    ekf = ekf_config(v)
    try:
        initial_pose = tuple(float(x) for x in v['initial_pose'])
    except (TypeError, ValueError):
        raise ConfigError(f"initial_pose must be [x, y, yaw], got {v['initial_pose']!r}") from None
    if len(initial_pose) != 3 or not all_finite(initial_pose):
        raise ConfigError(f'initial_pose must be 3 finite numbers [x, y, yaw], got {initial_pose}')
    frames = {name: v[name] for name in ('map_frame', 'odom_frame', 'base_frame', 'ekf_frame')}
    for name, frame in frames.items():
        if not frame:
            raise ConfigError(f'{name} must not be empty')
    names = list(frames)
    for i, name in enumerate(names):
        for other in names[:i]:
            if frames[name] == frames[other]:
                raise ConfigError(f'{name} must differ from {other} (both {frames[name]!r})')
    if not v['landmark_timeout'] > 0.0:
        raise ConfigError(f"landmark_timeout must be positive, got {v['landmark_timeout']!r}")
    if not (math.isfinite(v['diagnostics_rate']) and v['diagnostics_rate'] > 0.0):
        raise ConfigError(f"diagnostics_rate must be positive, got {v['diagnostics_rate']!r}")
    return EkfNodeConfig(ekf, v['preset'], v['initial_pose_source'], initial_pose, v['map_file'],
                         v['publish_map_to_odom'], diagnostics_rate=v['diagnostics_rate'],
                         landmark_timeout=v['landmark_timeout'], **frames)


class EkfNode(Node):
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
        self.initialised_at = None            # node-clock Time of the filter's start
        self.last_accept_time = None          # node-clock Time of the last accepted landmark

        self.odom_pub = self.create_publisher(Odometry, ODOMETRY_EKF, qos.DEFAULT)
        self.tf_pub = self.create_publisher(TFMessage, TF, qos.TF)
        self.diagnostics_pub = self.create_publisher(DiagnosticArray, '/ekf/diagnostics',
                                                     qos.DEFAULT)
        self.emit = StepPublisher(self.get_logger(), {ODOMETRY_EKF: self.odom_pub,
                                                        TF: self.tf_pub})
        self.create_subscription(Odometry, '/robot/odometry', self.on_odometry, qos.DEFAULT)
        self.create_subscription(LandmarkArray, '/landmarks', self.on_landmarks, qos.DEFAULT)
        self.create_subscription(PoseArray, '/posts', self.on_posts, qos.LATCHED)
        self.create_timer(1.0 / cfg.diagnostics_rate, self.publish_diagnostics)

        log = self.get_logger()
        log.info(f'filter: {self.describe_filter(cfg)}')
        if cfg.initial_pose_source == 'tf':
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

    def on_odometry(self, msg: Odometry) -> None:
        waiting = self.processor.localizer is None
        step = self.processor.on_odometry(msg)
        if waiting and self.processor.localizer is not None:
            self.initialised_at = self.get_clock().now()
            # map -> odom was only needed for the start: no more /tf messages to handle.
            self.tf.stop_dynamic()
        self.emit(step)

    def on_landmarks(self, msg: LandmarkArray) -> None:
        localizer = self.processor.localizer
        accepted_before = localizer.counters.accepted if localizer is not None else None
        step = self.processor.on_landmarks(msg)
        if accepted_before is not None and localizer.counters.accepted > accepted_before:
            self.last_accept_time = self.get_clock().now()
        self.emit(step)

    # --- outputs --------------------------------------------------------------------------------
    def publish_diagnostics(self) -> None:
        cfg = self.params.config
        now = self.get_clock().now()
        counters = self.counters()
        status = DiagnosticStatus(name=NODE_NAME, hardware_id=self.get_fully_qualified_name())
        level, message = DiagnosticStatus.OK, 'tracking'
        since = None
        reference = self.last_accept_time or self.initialised_at
        if reference is not None:
            since = (now - reference).nanoseconds * 1e-9
        if self.localizer is None:
            level = DiagnosticStatus.WARN
            message = (f'waiting for the initial pose ({cfg.map_frame} -> {cfg.odom_frame} and '
                       'odometry)' if cfg.initial_pose_source == 'tf'
                       else 'waiting for the first odometry')
        elif self.posts is None:
            level, message = DiagnosticStatus.WARN, 'no map of posts (/posts or map_file)'
        elif since is not None and since > cfg.landmark_timeout:
            level = DiagnosticStatus.WARN
            message = (f'no landmark accepted for {since:.1f} s' if self.last_accept_time
                       else f'no landmark accepted since the start {since:.1f} s ago')
        status.level, status.message = level, message
        values = {key: str(counters[key]) for key in COUNTER_KEYS + ('odometry_waiting',)}
        values['late'] = str(counters['scans_late'])
        values['dropped'] = str(counters['scans_dropped'])
        nis = counters['last_nis']
        values['last_nis'] = 'none' if nis is None else f'{nis:.6g}'
        values['seconds_since_accepted'] = 'none' if since is None else f'{since:.3f}'
        values['posts'] = str(0 if self.posts is None else len(self.posts))
        values['map_source'] = self.map_source or 'none'
        values['posts_refused'] = str(self.posts_refused)
        values['initialised'] = str(self.localizer is not None).lower()
        if self.localizer is not None:
            pose, covariance = self.localizer.pose, self.localizer.covariance
            std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
            for axis, value, sigma in zip(AXES, pose, std):
                values[axis] = f'{value:.6g}'
                values[f'std_{axis}'] = f'{sigma:.6g}'
            values['stamp'] = f'{self.localizer.stamp:.9f}'
            if self.localizer.config.estimate_odometry_scale:
                scale_std = np.sqrt(np.clip(np.diag(self.localizer.scale_covariance), 0.0, None))
                for axis, value, sigma in zip(AXES, self.localizer.scales, scale_std):
                    values[f'scale_{axis}'] = f'{value:.6g}'
                    values[f'std_scale_{axis}'] = f'{sigma:.6g}'
        status.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray(status=[status])
        array.header.stamp = now.to_msg()
        self.diagnostics_pub.publish(array)


def main(args=None) -> int:
    return run(EkfNode, 'ekf_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
