"""ekf_node's logic: /posts, /robot/odometry and /landmarks -> /robot/odometry_ekf, /ekf/pose
and /tf (map -> ekf_frame, and map -> odom in REP 105 mode), with the initial pose from TF or a
parameter, the header stamps kept exactly, one estimate per stamp on every output, the
filter's restart on new parameters and the counters of the node's whole life; the /ekf/diagnostics message is built
here too (the node sends it on a timer of its clock, the replay on the bag's time).

The filter runs inside core.ekf.global_localizer.GlobalLocalizer (except with preset 'seed',
whose filter stays the seed's, exactly), either one behind core.ekf.localization.Localization,
so this logic has one code path and the counters count each input once: initialization 'known' starts one confirmed
hypothesis at the initial pose, 'global' finds the pose from the scans alone. Either way the
scans keep checking the pose: a kidnapping is detected and the pose searched for again, and
the localizer's state (INITIALIZING, LOCALIZED, DEGRADED, AMBIGUOUS, LOST) decides whether the
estimate is published: not while INITIALIZING, AMBIGUOUS or LOST. /initialpose resets the
filter to a given pose (trusted, as AMCL does), reinitialize() forces a global search."""
from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass, fields
from typing import NamedTuple, Optional

import numpy as np
import yaml

from ..core.ekf import (ASSOCIATIONS, INVALID, MOTION_MODELS, PROCESS_NOISE_MODELS, SCAN_TIMINGS,
                        EkfConfig, validate_posts)
from ..core.ekf.global_localizer import (AMBIGUOUS as STATE_AMBIGUOUS, DEGRADED,
                                         INITIALIZATIONS, INITIALIZING, LOCALIZED, LOST,
                                         GlobalLocalizer, GlobalLocalizerConfig)
from ..core.ekf.localization import COUNTER_KEYS, Localization
from ..core.ekf.timeline import EkfLocalizer
from ..core.errors import ConfigError
from ..core.geometry import compose
from ..sim.config import DEFAULT_INITIAL_POSE
from .messages import (Step, all_finite, covariance_3x3, odometry_msg, pose2d_of,
                       pose_with_covariance_of, set_pose, stamp_msg, stamp_to_seconds, tf_msg)
from .names import frame_prefix_param, prefixed
from .params import Param

NODE_NAME = 'ekf_localizer'
EXECUTABLE = 'ekf_node'
CONFIG_FILE = 'ekf.yaml'   # config/: its defaults, generated from PARAMS

ODOMETRY_EKF, TF = '/robot/odometry_ekf', '/tf'
HYPOTHESES = '/ekf/hypotheses'   # geometry_msgs/PoseArray of every hypothesis, for viewers
POSE = '/ekf/pose'   # geometry_msgs/PoseWithCovarianceStamped: the estimate, as AMCL's amcl_pose
INITIAL_POSE = '/initialpose'    # geometry_msgs/PoseWithCovarianceStamped (RViz, AMCL's)
POSE_ARRAY_T, POSE_T = 'geometry_msgs/msg/PoseArray', 'geometry_msgs/msg/Pose'
DIAGNOSTICS = '/ekf/diagnostics'
DIAGNOSTIC_ARRAY_T = 'diagnostic_msgs/msg/DiagnosticArray'
DIAGNOSTIC_STATUS_T = 'diagnostic_msgs/msg/DiagnosticStatus'
KEY_VALUE_T = 'diagnostic_msgs/msg/KeyValue'
# diagnostic_msgs/DiagnosticStatus levels, and the level of each state.
OK, WARN, ERROR = 0, 1, 2
STATE_LEVELS = {INITIALIZING: WARN, LOCALIZED: OK, DEGRADED: WARN, STATE_AMBIGUOUS: WARN,
                LOST: ERROR}
# The diagnostics' message for a state worse than the node's other checks.
STATE_MESSAGES = {
    INITIALIZING: 'initializing: searching for the pose (nothing published)',
    DEGRADED: 'degraded: few posts, a growing covariance or a high windowed NIS',
    STATE_AMBIGUOUS: 'ambiguous: {hypotheses} poses fit the scans (nothing published)',
    LOST: 'lost: the scans refute the pose, searching (nothing published)',
}
STAMPS_KEPT = 512   # header stamps remembered, to publish the filter's stamp exactly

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
                 'reacquire_std': 'reacquire_std',
                 'interpolation_accel_std': 'interpolation_accel_std'}
SCALAR_FIELDS = ('motion_model', 'process_noise', 'estimate_odometry_scale', 'invariant_update',
                 'range_std', 'bearing_std', 'association', 'gate_probability', 'ambiguity_margin',
                 'corroboration_risk', 'corroboration_window', 'corroboration_sightings',
                 'scan_timing', 'buffer_duration', 'reacquire_after_scans',
                 'max_process_noise_scale', 'process_noise_quantile')


def _triple(prefix: str, values, description: str, units: tuple, value_range) -> list[Param]:
    return [Param(f'{prefix}_{axis}', float(value), f'{description}, {axis} [{unit}]', value_range)
            for axis, value, unit in zip(AXES, values, units)]


_L = GlobalLocalizerConfig()
_SCANNER, _SCORING, _BANK, _SEARCH = _L.scanner, _L.scoring, _L.bank, _L.search

# The sensor model (what the sensor should see, how often it misses, how much clutter):
# used by the joint association, the evidence against a pose and the global search. Defaults:
# the course LiDAR with the circle-fit detector.
SENSOR_PARAMS = [
    Param('sensor_mount_x', _SCANNER.laser_x, 'Sensor position in base_link, x [m]',
          (-100.0, 100.0), read_only=True),
    Param('sensor_mount_y', _SCANNER.laser_y, 'Sensor position in base_link, y [m]',
          (-100.0, 100.0), read_only=True),
    Param('sensor_mount_yaw', _SCANNER.laser_yaw, 'Sensor heading in base_link [rad]',
          (-math.pi, math.pi), read_only=True),
    Param('sensor_angle_min', _SCANNER.angle_min,
          'Field of view of the landmark sensor, first bearing in the sensor frame [rad]',
          (-math.pi, math.pi), read_only=True),
    Param('sensor_angle_max', _SCANNER.angle_max,
          'Field of view of the landmark sensor, last bearing in the sensor frame [rad]',
          (-math.pi, math.pi), read_only=True),
    Param('sensor_range_min', _SCANNER.visible_range_min,
          'Nearest range at which the sensor reports a landmark [m]', (0.0, 1000.0),
          read_only=True),
    Param('sensor_range_max', _SCANNER.visible_range_max,
          'Farthest range at which the sensor reports a landmark reliably [m] (the course '
          'LiDAR: 5.2 m of its 5.6 m)', (1e-3, 1000.0), read_only=True),
    Param('sensor_fov_margin', _SCANNER.fov_margin,
          'A landmark counts as in view only this far inside the field of view [rad]',
          (0.0, math.pi), read_only=True),
    Param('sensor_occlusion_margin', _SCANNER.occlusion_margin_beams * _SCANNER.angle_increment,
          'A landmark is hidden when a nearer one comes within this angle of it [rad]',
          (0.0, math.pi), read_only=True),
    Param('landmark_radius', _SCANNER.post_radius,
          'Radius of the landmarks, for occlusion [m]', (0.0, 100.0), read_only=True),
    Param('detection_probability', _SCORING.detection_probability,
          'Probability that the sensor reports a landmark in view [-]', (1e-6, 1.0 - 1e-6),
          read_only=True),
    Param('clutter_per_scan', _SCORING.false_detections_per_scan,
          'Expected false detections per scan (clutter, outliers, objects not in the map) '
          'over the field of view and range [-]', (1e-9, 1e6), read_only=True),
]

# The localizer around the filter: evidence, status, hypotheses (core.ekf.global_localizer,
# hypotheses). (parameter, section of GlobalLocalizerConfig or '' for its own fields, field)
_LOCALIZER_FIELDS = [
    ('confirm_scans', '', 'confirm_scans',
     'Consecutive consistent scans before a hypothesis alone is published [-]', (1, 1000)),
    ('min_posts_to_confirm', '', 'min_posts_to_confirm',
     'Posts matched in one scan that confirm a pose [-]', (2, 1000)),
    ('confirm_views', '', 'confirm_views',
     'Or: viewpoints (view_distance / view_angle apart) with posts matched that confirm a '
     'pose while the robot moves [-]; 0: off (not yet safe: it confirmed wrong relocalized '
     'poses with a moved post)', (0, 1000)),
    ('run_posts_to_confirm', '', 'run_posts_to_confirm',
     'Or: distinct posts matched over a consistent run while the hypothesis is alone, from '
     'the scans it explains whole, one or two a scan while the robot moves [-]; 0: off',
     (0, 1000)),
    ('reconfirm_posts', '', 'reconfirm_posts',
     'Distinct posts over confirm_scans consistent scans that confirm again a pose refuted '
     'for a moment while alone (lost_after_scans inconsistent scans: a slip burst, a moved '
     'post) [-]; 0: off, confirmed again only as a new pose', (0, 1000)),
    ('lost_after_scans', '', 'lost_after_scans',
     'Consecutive inconsistent scans after which a confirmed pose is LOST [-]', (1, 1000)),
    ('window_scans', '', 'window_scans', 'Scans of the windowed NIS in the diagnostics [-]',
     (1, 100000)),
    ('window_nis_probability', '', 'window_nis_probability',
     'Upper bound (chi^2 quantile) of the windowed NIS: above it, DEGRADED [-]', (1e-6, 1.0 - 1e-9)),
    ('degraded_min_posts', '', 'degraded_min_posts',
     'Fewer posts matched over the last window_scans scans: DEGRADED [-]', (0, 1000)),
    ('degraded_position_sigmas', '', 'degraded_position_sigmas',
     'DEGRADED when the largest position std exceeds this many range_std [-]', (1e-6, 1e6)),
    ('degraded_yaw_sigmas', '', 'degraded_yaw_sigmas',
     'DEGRADED when the yaw std exceeds this many bearing_std [-]', (1e-6, 1e6)),
    ('lost_position_std', '', 'lost_position_std',
     'LOST when the largest position std exceeds this [m]; 0: never on the covariance alone, '
     'only on the evidence of the scans', (0.0, 1e6)),
    ('jump_probability', '', 'jump_probability',
     'Prior probability that the robot jumped away from a confirmed, tracked pose between two '
     'scans (carried, or its odometry failed): a search candidate outside the tracked pose\'s '
     'prior starts with these odds against it, so a pose refuted for one scan is not left '
     'AMBIGUOUS against a mirror pose the odometry gives no reason for; a kidnap still '
     'switches within a scan or two [-]; 0: off', (0.0, 1.0 - 1e-9)),
    ('wide_prior_probability', '', 'wide_prior_probability',
     'A tracked pose whose prior is wider than the DEGRADED limits also runs the search on a '
     'scan of two or more detections, and the candidates inside this region of the prior '
     '(chi^2, 3 DoF) join as rivals (all of them while no pose is confirmed), so a wide '
     'prior is not matched to the wrong landmarks unchallenged [-]; 0: off',
     (0.0, 1.0 - 1e-9)),
    ('sensor_extent_detections', '', 'extent_detections',
     'Detections after which the field of view and range learned from them (every detection '
     'lies inside the true ones) replace the configured sensor model where it is wider; until '
     'then no landmark counts as missed against a tracked pose [-]; 0: the configured model '
     'only', (0, 1000000)),
    ('detection_prior_posts', 'bank', 'detection_prior_posts',
     'The evidence\'s detection probability is learned from the posts the tracked pose '
     'expects and sees (never above detection_probability), with detection_probability as '
     'prior worth this many posts [-]; 0: detection_probability only', (0.0, 1e9)),
    ('clutter_prior_scans', 'bank', 'clutter_prior_scans',
     "The filter's association weighs with a clutter (false detections per scan) learned "
     'from the detections the tracked pose refuses (never below clutter_per_scan; the '
     'evidence keeps clutter_per_scan), with clutter_per_scan as prior worth this many '
     'scans, and with the learned detection probability and sensor window [-]; 0: '
     'clutter_per_scan only', (0.0, 1e9)),
    ('inconsistency_log_ratio', 'bank', 'inconsistency_log_ratio',
     "Evidence against a pose (Page's CUSUM of the scans' log-likelihood ratios) that makes "
     'it inconsistent [-]', (1e-6, 1e6)),
    ('visibility_sigmas', 'bank', 'visibility_sigmas',
     'A landmark counts as expected only where in view by this many std of its predicted '
     'range and bearing [-]', (0.0, 100.0)),
    ('distinct_post_sigmas', 'bank', 'distinct_post_sigmas',
     'Posts closer together than this many range_std count as one towards '
     'min_posts_to_confirm (a cluster fixes the pose no better than one landmark); 0: every '
     'post counts [-]', (0.0, 1e6)),
    ('map_errors_kept', 'bank', 'map_errors_kept',
     'A tracked pose remembers the discrepancies it sees on a consistent scan whose other '
     'detections it matched (a landmark expected and not seen, a detection refused: a post '
     'moved or gone, a landmark the map lacks); the same discrepancy seen again is no new '
     'evidence against it. Places of refused detections remembered at most [-]; 0: off, '
     'every discrepancy counts on every scan', (0, 100000)),
    ('map_error_sightings', 'bank', 'map_error_sightings',
     'Supported scans that must show a discrepancy before it is remembered (a map error comes '
     'back, a false detection or a chance miss rarely does at the same place) [-]',
     (1, 100000)),
    ('map_error_sigmas', 'bank', 'map_error_sigmas',
     "A refused detection is at a remembered place within this many std of its position in "
     "map (the pose's position std, range_std and bearing_std) [-]", (0.0, 1e3)),
    ('view_distance', 'bank', 'view_distance',
     'Distance between two viewpoints of the multi-view confirmation [m]', (1e-6, 1e3)),
    ('view_angle', 'bank', 'view_angle',
     'Turn between two viewpoints of the multi-view confirmation [rad]', (1e-6, 10.0)),
    ('hypotheses_capacity', 'bank', 'capacity', 'Pose hypotheses kept at most [-]', (1, 10000)),
    ('hypotheses_history_scans', 'bank', 'history_scans',
     'Scan scores kept per hypothesis for comparisons [-]', (1, 100000)),
    ('hypotheses_merge_distance', 'bank', 'merge_distance',
     'Hypotheses closer than this are one [m]', (1e-6, 100.0)),
    ('hypotheses_merge_angle', 'bank', 'merge_angle',
     'Hypotheses closer than this in heading are one [rad]', (1e-6, 10.0)),
    ('ambiguity_log_ratio', 'scoring', 'ambiguity_log_ratio',
     'Poses whose log-likelihoods differ by less than this fit equally well: all are kept, '
     'the state AMBIGUOUS [-]', (1e-6, 1e6)),
    ('search_pair_tolerance_sigmas', 'search', 'pair_tolerance_sigmas',
     'Global search: a detection pair matches a map pair within this many std of its '
     'distance [-]', (1e-6, 100.0)),
    ('search_pair_tolerance_margin', 'search', 'pair_tolerance_margin',
     'Global search: plus this margin (map error) [m]', (0.0, 100.0)),
    ('search_min_pair_baseline', 'search', 'min_pair_baseline',
     'Global search: detection pairs closer than this are not used [m]', (0.0, 100.0)),
    ('search_pairing_radius', 'search', 'pairing_radius',
     'Global search: pairing radius of a raw candidate [m]', (1e-6, 100.0)),
    ('search_pairing_sigmas', 'search', 'pairing_sigmas',
     'Global search: plus this many std of the detection and the heading lever [-]',
     (1e-6, 100.0)),
    ('search_inlier_slack', 'search', 'inlier_slack',
     'Global search: pairings within this many pairs of the best are refined [-]', (0, 100)),
    ('search_max_refinements', 'search', 'max_refinements',
     'Global search: refinements per scan at most [-]', (1, 100000)),
    ('search_max_raw_candidates', 'search', 'max_raw_candidates',
     'Global search: candidate poses per scan at most [-]', (1, 10000000)),
    ('search_refine_iterations', 'search', 'refine_iterations',
     'Global search: Gauss-Newton iterations per refinement [-]', (1, 1000)),
    ('search_individual_probability', 'search', 'individual_probability',
     'Global search: individual chi^2 gate probability [-]', (1e-6, 1.0 - 1e-12)),
    ('search_joint_probability', 'search', 'joint_probability',
     'Global search: joint compatibility test probability [-]', (1e-6, 1.0 - 1e-12)),
    ('search_min_pairings', 'search', 'min_pairings',
     'Global search: fewest paired detections of a candidate [-]', (2, 1000)),
    ('search_merge_distance', 'search', 'merge_distance',
     'Global search: candidates closer than this are one [m]', (1e-6, 100.0)),
    ('search_merge_angle', 'search', 'merge_angle',
     'Global search: candidates closer than this in heading are one [rad]', (1e-6, 10.0)),
    ('search_max_candidates', 'search', 'max_candidates',
     'Global search: candidates returned at most [-]', (1, 10000)),
    ('search_region_margin', 'search', 'region_margin',
     'Global search: the robot is within the posts\' bounding box grown by this [m]',
     (1e-6, 1e4)),
]


def _localizer_default(section: str, name: str):
    owner = _L if not section else getattr(_L, section)
    value = getattr(owner, name)
    return float(value) if isinstance(value, float) else value


LOCALIZER_PARAMS = [Param(param, _localizer_default(section, name), description, value_range,
                          read_only=True)
                    for param, section, name, description, value_range in _LOCALIZER_FIELDS]


def localizer_config(v: dict, initialization: str = 'known') -> GlobalLocalizerConfig:
    """The GlobalLocalizerConfig of the parameter values v: the sensor model, the evidence,
    the status thresholds, the hypotheses and the search."""
    angle_min, angle_max = v['sensor_angle_min'], v['sensor_angle_max']
    if not angle_max > angle_min:
        raise ConfigError(f'sensor_angle_max ({angle_max!r}) must exceed sensor_angle_min '
                          f'({angle_min!r})')
    if not v['sensor_range_max'] > v['sensor_range_min']:
        raise ConfigError(f"sensor_range_max ({v['sensor_range_max']!r}) must exceed "
                          f"sensor_range_min ({v['sensor_range_min']!r})")
    increment = _SCANNER.angle_increment
    scanner = dataclasses.replace(
        _SCANNER, laser_x=v['sensor_mount_x'], laser_y=v['sensor_mount_y'],
        laser_yaw=v['sensor_mount_yaw'], angle_min=angle_min, angle_max=angle_max,
        visible_range_min=v['sensor_range_min'], visible_range_max=v['sensor_range_max'],
        fov_margin=v['sensor_fov_margin'], post_radius=v['landmark_radius'],
        angle_increment=increment,
        occlusion_margin_beams=v['sensor_occlusion_margin'] / increment)
    sections = {'scoring': {'detection_probability': v['detection_probability'],
                            'false_detections_per_scan': v['clutter_per_scan']},
                'bank': {}, 'search': {}, '': {}}
    for param, section, name, _, _ in _LOCALIZER_FIELDS:
        sections[section][name] = v[param]
    return GlobalLocalizerConfig(
        scanner=scanner, scoring=dataclasses.replace(_SCORING, **sections['scoring']),
        bank=dataclasses.replace(_BANK, **sections['bank']),
        search=dataclasses.replace(_SEARCH, **sections['search']),
        initialization=initialization, **sections[''])


def clutter_density(v: dict) -> float:
    """lambda [1 / (m rad)]: clutter_per_scan over the sensor's range x bearing window."""
    return v['clutter_per_scan'] / (v['sensor_range_max']
                                    * (v['sensor_angle_max'] - v['sensor_angle_min']))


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
    Param('invariant_update', _D.invariant_update,
          'After each update, carry the covariance to the corrected pose as the invariant EKF '
          'does (the right-invariant error on SE(2)), so one landmark seen again and again '
          'gives no information about the rotation around it; false: the textbook update'),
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
    Param('corroboration_risk', float(_D.corroboration_risk),
          'A detection whose probability of being clutter under the filter\'s prior exceeds '
          'this moves the pose only once corroboration_sightings other scans saw the same '
          'object (after a stretch without landmarks a wide prior puts a post in the gate of '
          'any false detection); it is then applied in its place; 1: never asked [-]',
          (0.0, 1.0)),
    Param('corroboration_window', float(_D.corroboration_window),
          'How far before or after a risky detection its other sightings may be (at most '
          'buffer_duration is kept) [s]', (1e-3, 60.0)),
    Param('corroboration_sightings', _D.corroboration_sightings,
          'Other scans that must have seen a risky detection\'s object (the same point in '
          'odom, within the gate) [-]', (1, 100)),
    *_triple('initial_variance', _D.initial_covariance_diagonal,
             'Initial covariance diagonal (Sigma0)', ('m^2', 'm^2', 'rad^2'), (0.0, 1e6)),
    Param('scan_timing', _D.scan_timing,
          'Scans applied at their stamp (rewinding over newer odometry) or, as the seed, to the '
          'latest state on arrival', choices=SCAN_TIMINGS),
    Param('buffer_duration', float(_D.buffer_duration),
          'Odometry and scans kept for late scans [s]', (0.0, 60.0)),
    Param('max_process_noise_scale', float(_D.max_process_noise_scale),
          'Q is multiplied by a factor learned from the scans (never below 1, at most this), '
          'so odometry noisier than noise_density / noise_per_distance assume does not make '
          'the covariance too small; 1: Q as configured [-]', (1.0, 1e6)),
    Param('process_noise_quantile', float(_D.process_noise_quantile),
          'The factor on Q used is this quantile of its posterior over the scans: higher errs '
          'towards too much noise (wide ellipses), lower towards accuracy where few scans '
          'inform it (a sparse sensor), in (0, 1) [-]', (0.0, 1.0)),
    *_triple('interpolation_accel_std', _D.interpolation_accel_std,
             'Unknown acceleration inside an odometry gap (1 sigma): a scan stamped there is '
             'applied at the interpolated pose with noise a T^2 f (1 - f) / 2 common to its '
             'detections', ('m/s^2', 'm/s^2', 'rad/s^2'), (0.0, 1000.0)),
    Param('reacquire_after_scans', _D.reacquire_after_scans,
          'Lost after this many consecutive scans with >= 2 posts outside the gate and more '
          'rejected than accepted: each one widens the pose covariance by reacquire_std^2; '
          '0: never',
          (0, 1000)),
    *_triple('reacquire_std', _D.reacquire_std,
             'Pose standard deviation added per lost scan', ('m', 'm', 'rad'), (0.0, 100.0)),

    *SENSOR_PARAMS,
    *LOCALIZER_PARAMS,
    Param('initialization', 'known',
          "Start: 'known' from the initial pose (initial_pose_source), 'global' from the scans "
          'alone against the map of posts (no initial pose needed; nothing is published until '
          'a single pose is confirmed). Ignored with preset seed', read_only=True,
          choices=INITIALIZATIONS),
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
          'REP 105: also publish map -> odom (the correction), beside map -> ekf_frame; off '
          'because the course scene publishes map -> odom'),
    Param('map_frame', 'map', 'Fixed frame of the posts and of the estimate', read_only=True),
    Param('odom_frame', 'odom', 'Frame of the odometry pose', read_only=True),
    Param('base_frame', 'base_link', 'Robot body frame of the odometry and the landmarks',
          read_only=True),
    Param('ekf_frame', 'base_link_ekf', 'Child frame of the published estimate', read_only=True),
    frame_prefix_param(),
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
    localizer: GlobalLocalizerConfig
    preset: str
    initialization: str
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
    values['detection_probability'] = v['detection_probability']
    if v['sensor_angle_max'] > v['sensor_angle_min'] and v['sensor_range_max'] > 0.0:
        values['clutter_density'] = clutter_density(v)
    if v['preset'] == 'seed':
        values.update(SEED_OVERRIDES)
    return EkfConfig(**values)


def build_config(v: dict) -> EkfNodeConfig:
    localizer = localizer_config(v, v['initialization'])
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
    frames = prefixed(frames, v['frame_prefix'])
    names = list(frames)
    for i, name in enumerate(names):
        for other in names[:i]:
            if frames[name] == frames[other]:
                raise ConfigError(f'{name} must differ from {other} (both {frames[name]!r})')
    if not v['landmark_timeout'] > 0.0:
        raise ConfigError(f"landmark_timeout must be positive, got {v['landmark_timeout']!r}")
    if not (math.isfinite(v['diagnostics_rate']) and v['diagnostics_rate'] > 0.0):
        raise ConfigError(f"diagnostics_rate must be positive, got {v['diagnostics_rate']!r}")
    return EkfNodeConfig(ekf, localizer, v['preset'], v['initialization'], v['initial_pose_source'],
                         initial_pose, v['map_file'],
                         v['publish_map_to_odom'], diagnostics_rate=v['diagnostics_rate'],
                         landmark_timeout=v['landmark_timeout'], **frames)


def load_map_file(path: str) -> np.ndarray:
    """Post centres (N, 2) in map [m] from a YAML map file: a list of [x, y] (or [x, y,
    diameter]), or a mapping whose `posts` is such a list or a world file's
    `posts: {positions: [...]}`. ConfigError with the reason otherwise."""
    try:
        with open(path, encoding='utf-8') as f:
            document = yaml.safe_load(f)
    except OSError as error:
        raise ConfigError(f'cannot read {path}: {error.strerror}') from None
    except yaml.YAMLError as error:
        raise ConfigError(f'{path} is not valid YAML: {" ".join(str(error).split())}') from None
    entries = document
    if isinstance(entries, dict):
        entries = entries.get('posts')
        if isinstance(entries, dict):
            entries = entries.get('positions')
    if not isinstance(entries, list) or not entries:
        raise ConfigError(f'{path}: expected a non-empty list of [x, y] (or a world file with '
                          'posts.positions)')
    centres = []
    for index, entry in enumerate(entries):
        if not isinstance(entry, (list, tuple)) or len(entry) not in (2, 3):
            raise ConfigError(f'{path}: post {index} must be [x, y] or [x, y, diameter], '
                              f'got {entry!r}')
        centres.append(entry[:2])
    try:
        return validate_posts(centres)
    except ConfigError as error:
        raise ConfigError(f'{path}: {error}') from None


def fmt_pose(pose) -> str:
    return f'({pose[0]:.4g} m, {pose[1]:.4g} m, {pose[2]:.4g} rad)'


class _Odom(NamedTuple):
    stamp: float
    pose: np.ndarray
    twist: np.ndarray
    twist_msg: object     # the message's TwistWithCovariance, republished as it came


class EkfProcessor:
    """`config` is the node's EkfNodeConfig (replace it when parameters change, then call
    restart_filter if the filter's changed); `tf` a TransformTree; `posts` the map until /posts
    arrives (None: wait for it) and `map_source` where it came from. global_layer False: the
    plain filter, no status and no relocalization (an offline estimator beside the node's;
    preset seed always is). Either way one core.ekf.localization.Localization does the work,
    behind one interface."""

    def __init__(self, config, messages, tf, posts: Optional[np.ndarray] = None,
                 map_source: str = '', global_layer: bool = True):
        self.config = config
        self._global_layer = global_layer
        self.localization: Optional[Localization] = None   # from the first usable odometry
        self.messages = messages
        self.tf = tf
        self.posts = posts
        self.map_source = map_source
        self.posts_refused = 0                   # /posts messages refused (empty, NaN, frame)
        self.scans_received = 0                  # /landmarks messages taken, whatever became
        self.last_odom: Optional[_Odom] = None   # newest accepted odometry
        # Refusals before the localization exists and the counts of previous ones (restarts).
        self._carried = dict.fromkeys(COUNTER_KEYS + ('odometry_waiting',), 0)
        self._last_nis = None
        self._stamps: OrderedDict = OrderedDict()
        self._last_stamp = -math.inf     # stamp of the last published estimate
        # (stamp, updates) of the scans the last input applied for the first time (a scan
        # stamped after the newest odometry is applied by the odometry that covers it).
        self.applied_scans: tuple = ()
        # Node-clock times [s] the diagnostics read (given with the inputs, see on_odometry):
        # when the filter started, when a landmark was last accepted.
        self.started_at: Optional[float] = None
        self.accepted_at: Optional[float] = None

    # --- the filter -----------------------------------------------------------------------------
    @property
    def uses_global_layer(self) -> bool:
        return self._global_layer and self.config.preset != 'seed'

    @property
    def started(self) -> bool:
        """The filter exists (from the first usable odometry message on)."""
        return self.localization is not None

    @property
    def tracker(self) -> Optional[GlobalLocalizer]:
        """The global layer, when it runs (None before the start, or with the plain filter)."""
        return None if self.localization is None else self.localization.global_localizer

    @property
    def localizer(self) -> Optional[EkfLocalizer]:
        """The EkfLocalizer the outputs describe: the plain filter, or the reported
        hypothesis' (None before the start, or while there is no hypothesis)."""
        return None if self.localization is None else self.localization.estimate

    @property
    def state(self) -> str:
        """INITIALIZING, LOCALIZED, DEGRADED, AMBIGUOUS or LOST. The plain filter (preset
        seed) has no search: LOCALIZED once started, INITIALIZING before."""
        return INITIALIZING if self.localization is None else self.localization.status

    @property
    def publishing(self) -> bool:
        """Whether the estimate is published now (not while INITIALIZING, AMBIGUOUS, LOST)."""
        return self.localization is not None and self.localization.published

    @property
    def waiting_scans(self) -> int:
        """Scans stamped after the newest odometry, waiting for it."""
        return 0 if self.localization is None else self.localization.waiting_scans

    def status_values(self) -> dict:
        """The localization's state for the diagnostics: state, hypotheses, the windowed NIS
        (sum over the last N scans, its dof 2 x accepted updates and its 99 % bound), the
        fraction of detections unassociated over the window, searches run."""
        localization = self.localization
        if localization is None:
            nis, dof, bound, unassociated, hypotheses, searches = 0.0, 0, math.inf, 0.0, 0, 0
        else:
            nis, dof, bound, unassociated = localization.window()
            hypotheses, searches = len(localization.hypotheses), localization.searches
        return {'state': self.state, 'hypotheses': hypotheses, 'window_nis': nis,
                'window_dof': dof, 'window_nis_bound': bound,
                'unassociated_fraction': unassociated, 'searches': searches}

    def _new_localization(self, pose=None, covariance=None) -> Localization:
        """A Localization on the current map: the global layer (known at pose, else global)
        or the plain filter at pose."""
        cfg = self.config
        return Localization(cfg.ekf, self.posts,
                            cfg.localizer if self.uses_global_layer else None, pose, covariance)

    def counters(self) -> dict:
        """Counters of the node's whole life: the filters' plus refusals before they started."""
        values = dict(self._carried)
        last_nis = self._last_nis
        if self.localization is not None:
            counts = self.localization.counters()
            for key in COUNTER_KEYS:
                values[key] += counts[key]
            if counts['last_nis'] is not None:
                last_nis = counts['last_nis']
        values['last_nis'] = last_nis
        return values

    # --- parameters -----------------------------------------------------------------------------
    def restart_filter(self) -> Step:
        """Restart the filter with config.ekf (see Localization.restarted); the replay buffer
        is forgotten."""
        step = Step()
        old = self.localization
        if old is None or self.last_odom is None:
            return step
        if self.config.ekf == old.ekf_config:
            step.log('info', f'the filter is unchanged (preset {self.config.preset} fixes '
                             'those parameters)')
            return step
        published = old.published
        try:
            new = old.restarted(self.config.ekf)
        except ConfigError as error:
            step.log('error', f'filter not restarted, keeping the previous parameters: {error}')
            return step
        counts = old.counters()
        for key in COUNTER_KEYS:
            self._carried[key] += counts[key]
        if counts['last_nis'] is not None:
            self._last_nis = counts['last_nis']
        self.localization = new
        if not new.searches_globally:
            how = 'from its current estimate'
        else:
            how = 'from its current estimate' if published else \
                '(global search: there was no published estimate)'
        step.log('info', f'filter restarted with the new parameters {how}')
        return step

    # --- AMCL's conventions ---------------------------------------------------------------------
    def on_initial_pose(self, msg) -> Step:
        """geometry_msgs/PoseWithCovarianceStamped in map: start again from that pose, with its
        (x, y, yaw) covariance (the filter's initial one when it is not positive definite)."""
        step = Step()
        cfg = self.config
        frame = msg.header.frame_id
        if frame and frame != cfg.map_frame:
            step.refuse('initialpose_frame', f'{INITIAL_POSE} refused: frame {frame!r}, '
                                             f'expected {cfg.map_frame!r}')
            return step
        pose = pose2d_of(msg.pose.pose)
        covariance = covariance_3x3(msg.pose.covariance)
        if not all_finite(pose, covariance):
            step.refuse('initialpose_non_finite', f'{INITIAL_POSE} refused: pose and covariance '
                                                  'must be finite')
            return step
        covariance = 0.5 * (covariance + covariance.T)
        if np.any(np.linalg.eigvalsh(covariance) <= 0.0):
            covariance = None     # RViz sends a fixed diagonal; a zero one means "no idea"
        try:
            if self.localization is None:
                self.localization = self._new_localization(pose, covariance)
            else:
                self.localization.reset(pose, covariance)
        except ConfigError as error:
            step.refuse('initialpose_invalid', f'{INITIAL_POSE} refused: {error}')
            return step
        step.log('info', f'filter reset to {fmt_pose(pose)} from {INITIAL_POSE}')
        return step

    def reinitialize(self) -> Step:
        """Forget the pose and find it again from the next scans (a forced global search)."""
        step = Step()
        if not self.uses_global_layer:
            step.refuse('reinitialize_unsupported', 'global localization is not available with '
                                                    'preset seed: nothing reinitialized')
            return step
        if self.localization is None:
            self.localization = self._new_localization()
        else:
            self.localization.reinitialize()
        step.log('info', 'global localization reinitialized: searching from the next scans')
        return step

    # --- inputs ---------------------------------------------------------------------------------
    def on_posts(self, msg) -> Step:
        step = Step()
        cfg = self.config
        keeping = f'keeping the previous map ({len(self.posts)} posts)' \
            if self.posts is not None else 'still no map'
        problem = ''
        if msg.header.frame_id and msg.header.frame_id != cfg.map_frame:
            problem = f'frame {msg.header.frame_id!r}, expected {cfg.map_frame!r}'
        elif not msg.poses:
            problem = 'empty'
        else:
            try:
                posts = validate_posts([[p.position.x, p.position.y] for p in msg.poses])
            except ConfigError as error:
                problem = str(error)
        if problem:
            self.posts_refused += 1
            step.refuse('posts_refused', f'/posts refused: {problem}; {keeping}', throttle=5.0)
            return step
        if self.posts is not None and posts.shape == self.posts.shape \
                and np.array_equal(posts, self.posts):
            self.map_source = '/posts'
            return step
        if self.localization is not None:
            reason = self.localization.set_map(posts)
            if reason:      # validated above; kept for safety
                self.posts_refused += 1
                step.refuse('posts_rejected', f'/posts refused: {reason}; {keeping}',
                            throttle=5.0)
                return step
        replaced = '' if self.posts is None else f', replacing {len(self.posts)} posts ' \
            f'from {self.map_source}'
        self.posts, self.map_source = posts, '/posts'
        step.log('info', f'map: {len(posts)} posts from /posts{replaced}')
        return step

    def _wrong_frame(self, msg, expected: str, what: str, counter: str, step: Step) -> bool:
        """True (refused, counted) when msg has a frame_id and it is not `expected`."""
        frame = msg.header.frame_id
        if not frame or frame == expected:
            return False
        self._carried[counter] += 1
        step.refuse(f'{what}_frame', f'{what} refused: frame {frame!r}, expected {expected!r}')
        return True

    def on_odometry(self, msg, now: Optional[float] = None) -> Step:
        """One odometry message; now: the node clock [s] (for the diagnostics), if known."""
        waiting = not self.started
        accepted = self._accepted()
        step = self._on_odometry(msg)
        if now is not None:
            if waiting and self.started:
                self.started_at = now
            if self._accepted() > accepted:     # a scan that waited for this odometry
                self.accepted_at = now
        return step

    def on_landmarks(self, msg, now: Optional[float] = None) -> Step:
        """One scan's landmarks; now: the node clock [s] (for the diagnostics), if known."""
        self.scans_received += 1
        accepted = self._accepted()
        step = self._on_landmarks(msg)
        if now is not None and self._accepted() > accepted:
            self.accepted_at = now
        return step

    def _accepted(self) -> int:
        """Landmark updates accepted by the current localization so far."""
        return 0 if self.localization is None else self.localization.counters()['accepted']

    def _on_odometry(self, msg) -> Step:
        step = Step()
        cfg = self.config
        self.applied_scans = ()
        if self._wrong_frame(msg, cfg.odom_frame, 'odometry', 'odometry_refused', step):
            return step
        stamp = stamp_to_seconds(msg.header.stamp)
        pose = pose2d_of(msg.pose.pose)
        t = msg.twist.twist
        twist = np.array([t.linear.x, t.linear.y, t.angular.z])
        if not self.started:
            if not all_finite(pose, twist):
                self._carried['odometry_refused'] += 1
                step.refuse('odometry_non_finite',
                            'odometry refused: pose and twist must be finite')
                return step
            if not self._start(pose, step):
                return step
        before = self.state
        outcome = self.localization.on_odometry(stamp, pose, twist)
        self.applied_scans = outcome.scans
        self._state_change(before, step)
        if not outcome.accepted:
            step.refuse('odometry_rejected', f'odometry refused: {outcome.reason}')
            return step
        for _, updates in self.applied_scans:   # scans that waited for this odometry
            self._refuse_invalid(updates, step)
        if self.applied_scans:
            self._publish_hypotheses(step, msg.header.stamp)
        if self.last_odom is None or stamp > self.last_odom.stamp:
            self.last_odom = _Odom(stamp, pose, twist, msg.twist)
        self._remember(stamp, msg.header.stamp)
        self._publish_estimate(step)
        return step

    def _state_change(self, before: str, step: Step) -> None:
        after = self.state
        if after != before:
            # The diagnostics carry the state; the log says when it changes, loudly only when
            # the pose is lost.
            level = 'warn' if after == LOST else 'info'
            step.log(level, f'localization {before} -> {after}'
                     + ('' if after in (LOCALIZED, DEGRADED) else
                        ': the estimate is not published until one pose is confirmed'))

    def _start(self, odom_pose: np.ndarray, step: Step) -> bool:
        """Create the localization at (map -> odom) o odom_pose, or at initial_pose, or (global
        initialization) with no pose; False to wait."""
        cfg = self.config
        if self.uses_global_layer and cfg.initialization == 'global':
            self.localization = self._new_localization()
            step.log('info', 'global localization: finding the pose from the scans against '
                             f'the map (nothing published until it is confirmed)')
            return True
        if cfg.initial_pose_source == 'parameter':
            pose, origin = np.array(cfg.initial_pose), 'parameter initial_pose'
        else:
            found = self.tf.lookup(cfg.map_frame, cfg.odom_frame)
            if found is None:
                self._carried['odometry_waiting'] += 1
                step.log('warn', f'waiting for the initial pose: no transform {cfg.map_frame} -> '
                                 f'{cfg.odom_frame} on /tf or /tf_static yet (initial_pose_source '
                                 'tf); odometry is not used until it arrives',
                         key='waiting', throttle=2.0)
                return False
            pose = compose(found.pose, odom_pose)
            origin = (f'{cfg.map_frame} -> {cfg.odom_frame} ({fmt_pose(found.pose)}) o first '
                      f'odometry ({fmt_pose(odom_pose)})')
        self.localization = self._new_localization(pose)
        step.log('info', f'filter started at {fmt_pose(self.localizer.pose)} in {cfg.map_frame} '
                         f'from {origin}')
        return True

    def _on_landmarks(self, msg) -> Step:
        step = Step()
        cfg = self.config
        self.applied_scans = ()
        if self._wrong_frame(msg, cfg.base_frame, 'landmarks', 'scans_refused', step):
            return step
        if self.posts is None:
            self._carried['scans_refused'] += 1
            step.refuse('landmarks_no_map',
                        'landmarks refused: no map of posts yet (/posts or map_file)')
            return step
        if not self.started:
            self._carried['scans_dropped'] += 1
            step.refuse('landmarks_waiting',
                        'landmarks dropped: the filter waits for its initial pose')
            return step
        detections = np.array([[lm.range, lm.bearing] for lm in msg.landmarks],
                              dtype=float).reshape(-1, 2)
        stamp = stamp_to_seconds(msg.header.stamp)
        before = self.state
        outcome = self.localization.on_landmarks(stamp, detections)
        self._state_change(before, step)
        self.applied_scans = outcome.scans
        if not outcome.accepted:
            step.refuse('landmarks_rejected', f'landmarks refused: {outcome.reason}')
            return step
        self._refuse_invalid(outcome.updates, step)
        if not outcome.pending:
            self._publish_hypotheses(step, msg.header.stamp)
        if len(detections) and not outcome.pending:
            # A scan stamped after the newest odometry waits for it (the estimate is unchanged
            # until then): the odometry message that covers it publishes its result.
            self._remember(stamp, msg.header.stamp)
            self._publish_estimate(step)
        return step

    @staticmethod
    def _refuse_invalid(updates, step: Step) -> None:
        invalid = [u for u in updates if u.status == INVALID]
        if invalid:
            step.refuse('landmarks_invalid', f'{len(invalid)} of {len(updates)} landmarks '
                                             f'refused: {invalid[0].reason}')

    def _remember(self, stamp: float, msg_stamp) -> None:
        self._stamps[stamp] = msg_stamp
        while len(self._stamps) > STAMPS_KEPT:
            self._stamps.popitem(last=False)

    # --- outputs --------------------------------------------------------------------------------
    def diagnostics(self, now: float, hardware_id: str = NODE_NAME):
        """The /ekf/diagnostics message (a DiagnosticArray of one status, NODE_NAME) at node
        clock now [s]: the level and message (waiting, no map, no landmark accepted for
        landmark_timeout, or the state when worse), the counters, the localization's state
        and windowed NIS, the estimate with its std and the odometry scales. The node sends it
        at diagnostics_rate; the replay at the same rate on the bag's time."""
        cfg, messages = self.config, self.messages
        counters = self.counters()
        level, message = OK, 'tracking'
        reference = self.accepted_at if self.accepted_at is not None else self.started_at
        since = None if reference is None else now - reference
        if not self.started:
            level = WARN
            message = (f'waiting for the initial pose ({cfg.map_frame} -> {cfg.odom_frame} and '
                       'odometry)' if cfg.initial_pose_source == 'tf'
                       else 'waiting for the first odometry')
        elif self.posts is None:
            level, message = WARN, 'no map of posts (/posts or map_file)'
        elif since is not None and since > cfg.landmark_timeout:
            level = WARN
            message = (f'no landmark accepted for {since:.1f} s' if self.accepted_at is not None
                       else f'no landmark accepted since the start {since:.1f} s ago')
        localization = self.status_values()
        state = localization['state']
        if self.started and STATE_LEVELS[state] > level:
            level = STATE_LEVELS[state]
            message = STATE_MESSAGES[state].format(**localization)
        values = {key: str(counters[key]) for key in COUNTER_KEYS + ('odometry_waiting',)}
        values['late'] = str(counters['scans_late'])
        values['dropped'] = str(counters['scans_dropped'])
        nis = counters['last_nis']
        values['last_nis'] = 'none' if nis is None else f'{nis:.6g}'
        values['seconds_since_accepted'] = 'none' if since is None else f'{since:.3f}'
        values['posts'] = str(0 if self.posts is None else len(self.posts))
        values['map_source'] = self.map_source or 'none'
        values['posts_refused'] = str(self.posts_refused)
        values['initialised'] = str(self.started).lower()
        values['state'] = state
        for key in ('hypotheses', 'window_dof', 'searches'):
            values[key] = str(localization[key])
        for key in ('window_nis', 'window_nis_bound', 'unassociated_fraction'):
            value = localization[key]   # the bound is infinite while the window is empty
            values[key] = f'{value:.6g}' if math.isfinite(value) else 'none'
        localizer = self.localizer
        if localizer is not None:
            pose, covariance = localizer.pose, localizer.covariance
            std = np.sqrt(np.clip(np.diag(covariance), 0.0, None))
            for axis, value, sigma in zip(AXES, pose, std):
                values[axis] = f'{value:.6g}'
                values[f'std_{axis}'] = f'{sigma:.6g}'
            values['stamp'] = f'{localizer.stamp:.9f}'
            if localizer.config.estimate_odometry_scale:
                scale_std = np.sqrt(np.clip(np.diag(localizer.scale_covariance), 0.0, None))
                for axis, value, sigma in zip(AXES, localizer.scales, scale_std):
                    values[f'scale_{axis}'] = f'{value:.6g}'
                    values[f'std_scale_{axis}'] = f'{sigma:.6g}'
        status = messages.new(DIAGNOSTIC_STATUS_T)
        status.name, status.hardware_id = NODE_NAME, hardware_id
        # A 'byte' field: bytes in rclpy's classes, an int in rosbags'.
        status.level = bytes([level]) if isinstance(status.level, bytes) else level
        status.message = message
        items = []
        for key, value in values.items():
            item = messages.new(KEY_VALUE_T)
            item.key, item.value = key, value
            items.append(item)
        status.values = items
        array = messages.new(DIAGNOSTIC_ARRAY_T)
        array.header.stamp = stamp_msg(messages, now)
        array.status = [status]
        return array

    def _publish_hypotheses(self, step: Step, stamp) -> None:
        """Every hypothesis' pose, for viewers (empty while there is none)."""
        msg = self.messages.new(POSE_ARRAY_T)
        msg.header.frame_id, msg.header.stamp = self.config.map_frame, stamp
        items = []
        for x in self.localization.hypotheses:
            pose = self.messages.new(POSE_T)
            set_pose(pose, x)
            items.append(pose)
        msg.poses = items
        step.publish(HYPOTHESES, msg)

    def _publish_estimate(self, step: Step) -> None:
        # Nothing while INITIALIZING, AMBIGUOUS or LOST: a pose nobody can vouch for is worse
        # than none (the follower then stops, as on a stale pose).
        if not self.publishing:
            return
        cfg, localizer = self.config, self.localizer
        t = localizer.stamp
        if not t > self._last_stamp:
            # One estimate per stamp, on every output: the first one computed at it. A scan
            # at the stamp of the odometry just published (the simulator's and the course
            # scene's scans share the encoders' instants) or a late scan corrects a stamp
            # already out: its correction is in the next estimate, at the next odometry.
            return
        stamp = self._stamps.get(t)
        if stamp is None:
            stamp = stamp_msg(self.messages, t)
        pose, covariance = localizer.pose, localizer.covariance
        if not all_finite(pose, covariance):   # the core refuses such states; never publish one
            step.refuse('estimate_non_finite', 'estimate is not finite: not published',
                        level='error')
            return
        odom = odometry_msg(self.messages, stamp, cfg.map_frame, cfg.ekf_frame, pose, covariance)
        if self.last_odom is not None:
            odom.twist = self.last_odom.twist_msg
        self._last_stamp = t
        step.publish(ODOMETRY_EKF, odom)
        step.publish(POSE, pose_with_covariance_of(self.messages, odom))
        tf = tf_msg(self.messages, cfg.map_frame, cfg.ekf_frame, pose, stamp)
        if cfg.publish_map_to_odom:   # REP 105 as well: odom and base_link where we say
            tf.transforms = list(tf_msg(self.messages, cfg.map_frame, cfg.odom_frame,
                                        localizer.map_to_odom(), stamp).transforms) \
                + list(tf.transforms)
        step.publish(TF, tf)

