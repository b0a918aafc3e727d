"""EkfConfig: the filter's parameters (motion and process noise, odometry scales, measurement,
association, initial uncertainty, time handling, re-acquisition), validated on creation."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Mapping

import numpy as np

from .. import validation as check
from ..errors import ConfigError
from .association import chi2_threshold_2dof
from .models import body_to_map_noise

MOTION_MODELS = ('pose_increment', 'velocity')
PROCESS_NOISE_MODELS = ('per_second', 'per_step')
ASSOCIATIONS = ('joint', 'mahalanobis', 'l1')
MEASUREMENT_NOISE_SOURCES = ('config', 'detector')
SCAN_TIMINGS = ('stamp', 'arrival')


def _check_vector(name: str, value, length: int, positive: bool = False) -> tuple:
    return check.vector(name, value, length, minimum=0.0, strict=positive)


def _check_scalar(name: str, value, low: float, high: float = math.inf,
                  low_open: bool = True, high_open: bool = True) -> float:
    """A number in the interval (low, high), each end open or closed."""
    v = check.number(name, value, minimum=low, strict=low_open)
    if not (v < high if high_open else v <= high):
        lo, hi = ('(' if low_open else '['), (')' if high_open else ']')
        raise check.FieldError(name, f'must be in {lo}{low}, {high}{hi}, got {value!r}')
    return v


def _check_whole(name: str, value, lowest: int) -> int:
    """A whole number (not a bool) >= lowest, as an int; ConfigError otherwise."""
    if (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer))
            or value < lowest):
        raise ConfigError(f'{name} must be a whole number >= {lowest}, got {value!r}')
    return int(value)


@dataclass(frozen=True)
class EkfConfig:
    """Parameters of the filter and of its time handling (the Localizer reads the last group).

    Units: [m], [rad], [s]. The defaults are the improved filter; ``EkfConfig.seed()`` is
    the seed's baseline, kept exactly.
    """

    # --- motion and process noise ---------------------------------------------------------
    # 'pose_increment': delta = odometry pose increment between two messages (default: it is
    # what the odometry integrated, whatever the twist or the message rate); 'velocity': the
    # seed's delta = twist * dt.
    motion_model: str = 'pose_increment'
    # 'per_second' (default): body-frame Q = diag(q^2 dt + k^2 |delta|) rotated to map, so the
    # filter does not depend on the odometry rate; 'per_step': the seed's fixed Q per message.
    process_noise: str = 'per_second'
    # Seed's per-step standard deviations (x [m], y [m], theta [rad]), map frame.
    step_noise_std: tuple = (0.05, 0.05, math.radians(2.0))
    # Random slip density, body frame: sigma^2 grows by q^2 per second [m/sqrt(s), m/sqrt(s),
    # rad/sqrt(s)]. Measured on the scene 0.009, 0.005, 0.017; ~1.15x margin.
    noise_density: tuple = (0.010, 0.006, 0.020)
    # Per-distance term, body frame: sigma^2 grows by k^2 |delta_i| per axis [sqrt(m), sqrt(m),
    # sqrt(rad)]. The systematic scale errors (ground truth / odometry 0.98 x, 0.90 y, 1.10
    # yaw on the scene) are estimated as states (estimate_odometry_scale), so this only
    # covers what the scale model misses; 0.15x the values that covered unestimated scales
    # (0.03, 0.10, 0.10). Measured on 20 runs: NEES 2.49 with it, 2.71 without.
    noise_per_distance: tuple = (0.0045, 0.015, 0.015)
    # Learn a factor on Q (adaptive.ProcessNoiseScale): another robot's odometry is noisier
    # than the densities above (measured on the course scene), and a filter that assumes too
    # little noise publishes ellipses that miss the truth after every stretch without
    # landmarks. Q is multiplied by the factor, never below 1, up to max_process_noise_scale
    # (1: off) [-].
    max_process_noise_scale: float = 100.0
    # The factor used is this quantile of its posterior (adaptive.py): above the median errs
    # towards too much noise (ellipses a little wide) rather than too little (ellipses that
    # miss), at a cost in accuracy where few scans inform it (a sparse sensor) [-].
    process_noise_quantile: float = 0.9

    # --- odometry scale estimation ------------------------------------------------------------
    # Augment the state with the odometry's scale factors (s_x, s_y, s_theta): see the module doc.
    estimate_odometry_scale: bool = True
    # Prior std of each scale factor around 1 [-]: the scene's 0.98 / 0.90 / 1.10 are 0.2-1 sigma.
    initial_scale_std: tuple = (0.1, 0.1, 0.1)
    # Random walk of the scales, sigma^2 grows by q^2 per second [1/sqrt(s)]: the simulator's
    # are constant, a real floor's are not quite; small so the estimate still averages slip.
    scale_noise_density: tuple = (0.001, 0.001, 0.001)
    # Carry the covariance to the corrected estimate after each update as the right-invariant
    # error on SE(2) moves (the invariant EKF's update, LandmarkEkf.carry): the additive EKF
    # keeps the prior's correlation of position and heading about the old estimate, so a
    # landmark seen again from the corrected one gives information about the rotation around
    # it that no measurement gave, and a filter that sees one landmark at a time grows
    # confident while it drifts (its 99 % ellipse missed the truth on a third of the poses of
    # such stretches, measured). Off in the seed's preset.
    invariant_update: bool = True

    # --- measurement ------------------------------------------------------------------------
    measurement_noise: str = 'config'         # 'config': R below; 'detector': one R per detection
    # The circle-fit detector's error on the simulator, measured against the truth (~5 mm,
    # ~2 mrad; the seed's 0.1 m / 5 deg are ~20x that and made the NIS ~0.015).
    range_std: float = 0.005                  # [m]
    bearing_std: float = 0.002                # [rad]

    # --- data association ---------------------------------------------------------------------
    # 'joint' (default): the scan's detections associated jointly, with clutter, a detection
    # that fits several close posts informing the pose by as much as the ambiguity allows
    # (joint.py); 'mahalanobis': chi^2-gated nearest neighbour, ambiguous detections dropped;
    # 'l1': the seed's ungated min |d range| + |d bearing|.
    association: str = 'joint'
    gate_probability: float = 0.99            # gate = chi2.ppf(p, 2) = -2 ln(1 - p)
    # The sensor's detection model, for 'joint': probability that a post in view is detected
    # [-], and the density of false detections (clutter, outliers, objects not in the map)
    # over range x bearing [1 / (m rad)]: 0.1 per scan over the course LiDAR's 5.2 m x 240 deg.
    detection_probability: float = 0.9
    clutter_density: float = 0.1 / (5.2 * math.radians(240.0))
    # A detection is ambiguous unless every other post's squared Mahalanobis distance exceeds
    # the nearest one's by this margin. 2 ln 100 = 9.21: the runner-up is >= 100 times less
    # likely (equal S); any margin >= the gate also makes "two posts in the gate" ambiguous.
    ambiguity_margin: float = 2.0 * math.log(100.0)
    # Second sighting, for 'joint': a detection whose probability of being clutter, under
    # the filter's own prior and sensor model, exceeds corroboration_risk moves the pose
    # only once corroboration_sightings other scans within corroboration_window seconds of
    # it (before it, or after it: the track then replays from it) saw the same object (the
    # same point in odom, within the gate of both detections' noise and the odometry's in
    # between). The model's odds ignore the scans that saw nothing there: after a stretch
    # without landmarks a wide prior puts a post in the gate of nearly every false
    # detection, and one of them then pulls the pose metres off. A real landmark is seen
    # again within a few scans; a false one or an outlier is not, and two unrelated ones
    # agree by chance on a few % of pairs (a camera's 0.8 m^2 gate at 8 m in its 38 m^2
    # view), hence two sightings. Only scans the timeline still holds count (a window longer
    # than buffer_duration is cut to it). Risk 1 disables it [-], window [s], sightings [-].
    corroboration_risk: float = 1e-3
    corroboration_window: float = 1.0
    corroboration_sightings: int = 2

    # --- initial uncertainty ------------------------------------------------------------------
    initial_covariance_diagonal: tuple = (0.01, 0.01, 0.01)   # Sigma0 [m^2, m^2, rad^2] seed

    # --- time handling (Localizer) ------------------------------------------------------------
    # 'stamp': landmarks applied at their scan stamp (rewinding over newer odometry);
    # 'arrival': the seed's behaviour, applied on arrival to the latest state.
    scan_timing: str = 'stamp'
    buffer_duration: float = 1.0              # [s] of odometry/scans kept for late scans
    # A scan stamped inside an odometry gap (a lost or dropped odometry message) is applied
    # at the pose interpolated between the two messages around it; the robot's unknown
    # acceleration within the gap makes that pose uncertain by a T^2 f (1 - f) / 2 (gap T,
    # fraction f), taken as noise common to the scan's detections. 1 sigma [m/s^2, m/s^2,
    # rad/s^2], body frame: the square's follower accelerates at 0.5-1.1 m/s^2 (p95), its
    # starts and stops up to the motors' 2.5 m/s^2. Unused where scans fall on odometry
    # stamps (the simulator; the seed's arrival timing).
    interpolation_accel_std: tuple = (1.0, 1.0, 1.0)

    # --- re-acquisition (Localizer) -----------------------------------------------------------
    # A filter whose pose jumped away from the truth (a kidnapping, a slip nothing predicted)
    # gates out every post from then on and never recovers. After this many consecutive scans
    # with >= 2 detections outside the gate and more rejected than accepted, each such scan adds
    # reacquire_std^2 to the pose covariance, so the gate widens until the posts are matched
    # again. 0 disables it (the seed).
    reacquire_after_scans: int = 3
    reacquire_std: tuple = (0.1, 0.1, 0.05)   # [m, m, rad] added per lost scan

    def __post_init__(self):
        check.choice('motion_model', self.motion_model, MOTION_MODELS)
        check.choice('process_noise', self.process_noise, PROCESS_NOISE_MODELS)
        check.choice('measurement_noise', self.measurement_noise, MEASUREMENT_NOISE_SOURCES)
        check.choice('association', self.association, ASSOCIATIONS)
        check.choice('scan_timing', self.scan_timing, SCAN_TIMINGS)
        # Normalise sequences to tuples of floats so the frozen config stays hashable.
        if not isinstance(self.estimate_odometry_scale, (bool, np.bool_)):
            raise ConfigError('estimate_odometry_scale must be true or false, got '
                              f'{self.estimate_odometry_scale!r}')
        object.__setattr__(self, 'estimate_odometry_scale', bool(self.estimate_odometry_scale))
        if not isinstance(self.invariant_update, (bool, np.bool_)):
            raise ConfigError(f'invariant_update must be true or false, got '
                              f'{self.invariant_update!r}')
        object.__setattr__(self, 'invariant_update', bool(self.invariant_update))
        object.__setattr__(self, 'initial_scale_std',
                           _check_vector('initial_scale_std', self.initial_scale_std, 3,
                                         positive=True))
        for name in ('step_noise_std', 'noise_density', 'noise_per_distance',
                     'scale_noise_density', 'interpolation_accel_std'):
            object.__setattr__(self, name, _check_vector(name, getattr(self, name), 3))
        object.__setattr__(self, 'initial_covariance_diagonal',
                           _check_vector('initial_covariance_diagonal',
                                         self.initial_covariance_diagonal, 3, positive=True))
        object.__setattr__(self, 'range_std', _check_scalar('range_std', self.range_std, 0.0))
        object.__setattr__(self, 'bearing_std',
                           _check_scalar('bearing_std', self.bearing_std, 0.0, math.pi,
                                                          high_open=False))
        object.__setattr__(self, 'gate_probability',
                           _check_scalar('gate_probability', self.gate_probability, 0.0, 1.0))
        object.__setattr__(self, 'detection_probability',
                           _check_scalar('detection_probability', self.detection_probability,
                                         0.0, 1.0))
        object.__setattr__(self, 'corroboration_risk',
                           _check_scalar('corroboration_risk', self.corroboration_risk, 0.0, 1.0,
                                         low_open=False, high_open=False))
        object.__setattr__(self, 'corroboration_window',
                           _check_scalar('corroboration_window', self.corroboration_window, 0.0,
                                         low_open=True))
        object.__setattr__(self, 'corroboration_sightings', _check_whole(
            'corroboration_sightings', self.corroboration_sightings, 1))
        object.__setattr__(self, 'clutter_density',
                           _check_scalar('clutter_density', self.clutter_density, 0.0))
        object.__setattr__(self, 'ambiguity_margin',
                           _check_scalar('ambiguity_margin', self.ambiguity_margin, 0.0,
                                         low_open=False))
        object.__setattr__(self, 'buffer_duration',
                           _check_scalar('buffer_duration', self.buffer_duration, 0.0))
        object.__setattr__(self, 'max_process_noise_scale',
                           _check_scalar('max_process_noise_scale', self.max_process_noise_scale,
                                         1.0, 1e6, low_open=False))
        object.__setattr__(self, 'process_noise_quantile',
                           _check_scalar('process_noise_quantile', self.process_noise_quantile,
                                         0.0, 1.0, high_open=True))
        object.__setattr__(self, 'reacquire_after_scans',
                           _check_whole('reacquire_after_scans', self.reacquire_after_scans, 0))
        object.__setattr__(self, 'reacquire_std',
                           _check_vector('reacquire_std', self.reacquire_std, 3))

    @classmethod
    def seed(cls, **overrides) -> 'EkfConfig':
        """The seed's filter, exactly: velocity x dt, per-step Q, L1 association, update on
        arrival, R = diag(0.1^2, (5 deg)^2), Sigma0 = 0.01 I, three states. Every field is
        set here, so changing a default never changes the seed. (noise_density,
        noise_per_distance, gate and scale parameters are unused by it; set to the values
        the seed's baseline was first run with.)"""
        values = dict(motion_model='velocity', process_noise='per_step',
                      step_noise_std=(0.05, 0.05, math.radians(2.0)),
                      noise_density=(0.010, 0.006, 0.020),
                      noise_per_distance=(0.03, 0.10, 0.10),
                      estimate_odometry_scale=False,
                      initial_scale_std=(0.1, 0.1, 0.1),
                      scale_noise_density=(0.001, 0.001, 0.001), invariant_update=False,
                      measurement_noise='config', range_std=0.1, bearing_std=math.radians(5.0),
                      association='l1', gate_probability=0.99,
                      detection_probability=0.9, clutter_density=0.1 / (5.2 * math.radians(240.0)),
                      ambiguity_margin=2.0 * math.log(100.0),
                      corroboration_risk=1.0, corroboration_window=1.0,
                      corroboration_sightings=2,
                      initial_covariance_diagonal=(0.01, 0.01, 0.01),
                      scan_timing='arrival', buffer_duration=1.0,
                      interpolation_accel_std=(1.0, 1.0, 1.0),
                      reacquire_after_scans=0, reacquire_std=(0.1, 0.1, 0.05),
                      max_process_noise_scale=1.0, process_noise_quantile=0.9)
        values.update(overrides)
        return cls(**values)

    @classmethod
    def from_mapping(cls, values: Mapping) -> 'EkfConfig':
        """Build from a dict (YAML / ROS parameters); unknown keys are a ConfigError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f'unknown EKF parameter(s) {", ".join(unknown)}; '
                              f'known: {", ".join(sorted(known))}')
        return cls(**dict(values))

    @property
    def state_dimension(self) -> int:
        """3 (x, y, theta), or 6 with the odometry scales."""
        return 6 if self.estimate_odometry_scale else 3

    @property
    def initial_covariance(self) -> np.ndarray:
        """Sigma0 (state_dimension square): the pose diagonal, then the scales' prior."""
        diagonal = list(self.initial_covariance_diagonal)
        if self.estimate_odometry_scale:
            diagonal += [v * v for v in self.initial_scale_std]
        return np.diag(diagonal)

    @property
    def gate_threshold(self) -> float:
        """Squared-Mahalanobis gate (2 DoF) for gate_probability."""
        return chi2_threshold_2dof(self.gate_probability)

    @property
    def measurement_covariance(self) -> np.ndarray:
        """The configured R (2x2) [m^2, rad^2]."""
        return np.diag([self.range_std ** 2, self.bearing_std ** 2])

    @property
    def step_covariance(self) -> np.ndarray:
        """The seed's per-step Q (3x3)."""
        return np.diag(np.square(self.step_noise_std))

    def process_covariance(self, theta: float, delta, dt: float,
                           count_as_step: bool = True) -> np.ndarray:
        """Q (map frame) for one prediction with body increment delta over dt [s] from heading
        theta [rad]. 'per_step' adds the seed's Q once per odometry step (count_as_step)."""
        if self.process_noise == 'per_step':
            return self.step_covariance if count_as_step else np.zeros((3, 3))
        qx, qy, qt = self.noise_density
        kx, ky, kt = self.noise_per_distance
        body = (qx * qx * dt + kx * kx * abs(delta[0]),
                qy * qy * dt + ky * ky * abs(delta[1]),
                qt * qt * dt + kt * kt * abs(delta[2]))
        return body_to_map_noise(theta, body)

    def scale_process_variances(self, dt: float) -> tuple:
        """Variance added to each scale factor over dt [s] (its random walk)."""
        return tuple(q * q * dt for q in self.scale_noise_density)

