"""The sensor's extent and detection rate, learned from what it reports
(core/ekf/search/visibility.SensorExtent, hypotheses.HypothesisBank's detection rate): a sensor
narrower, shorter or less reliable than configured must not refute its own true pose."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import EkfConfig, measurement_model
from modelo_omnidireccional.core.ekf.global_localizer import (
    LOST, PUBLISHED_STATUSES, GlobalLocalizer, GlobalLocalizerConfig)
from modelo_omnidireccional.core.ekf.search import ScannerModel, SensorExtent
from modelo_omnidireccional.core.ekf.hypotheses import BankConfig
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim import DEFAULT_POSTS

POSTS = np.array(DEFAULT_POSTS, dtype=float)


def detections_in(rng, n, mount, angles, ranges):
    """n detections uniform in the window (angles [rad], ranges [m]) of a sensor at mount
    (x, y, yaw) in base_link, as (range, bearing) in base_link."""
    b = rng.uniform(*angles, n) + mount[2]
    r = rng.uniform(*ranges, n)
    x, y = mount[0] + r * np.cos(b), mount[1] + r * np.sin(b)
    return np.column_stack((np.hypot(x, y), np.arctan2(y, x)))


def test_the_learned_window_lies_inside_the_true_one_and_grows_to_it():
    rng = np.random.default_rng(3)
    configured = ScannerModel(laser_x=0.2)           # 240 deg, 0.1-5.2 m
    extent = SensorExtent(configured, min_detections=20)
    mount = (0.2, 0.0, 0.0)
    # Fewer than min_detections: the configured model, not learned.
    extent.observe(detections_in(rng, 19, mount, (-0.6, 0.6), (0.5, 7.0)))
    assert not extent.learned and extent.scanner is configured
    changes = 0
    for _ in range(400):
        changes += extent.observe(detections_in(rng, 5, mount, (-0.6, 0.6), (0.5, 7.0)))
    assert extent.learned
    s = extent.scanner
    # Within the quantile and the 3 deg / 0.25 m steps of the true window; the range is the
    # configured 5.2 m at most (the sensor sees to 7 m: farther posts are not expected).
    assert abs(s.angle_min + 0.6) <= math.radians(4.0)
    assert abs(s.angle_max - 0.6) <= math.radians(4.0)
    assert s.visible_range_max == configured.visible_range_max
    assert 0.25 <= s.visible_range_min <= 0.75
    # Odd detections (1 %, next to the sensor at a wild bearing) do not widen it.
    for _ in range(100):
        extent.observe(np.vstack((detections_in(rng, 5, mount, (-0.6, 0.6), (0.5, 7.0)),
                                  detections_in(rng, 1, mount, (1.8, 2.0), (0.05, 0.1))
                                  if rng.random() < 0.05 else np.zeros((0, 2)))))
    assert extent.scanner.angle_max <= 0.6 + math.radians(4.0)
    # The model is rebuilt a bounded number of times (whole steps of the window).
    assert changes <= 60


def test_the_learned_window_never_exceeds_the_configured_one():
    rng = np.random.default_rng(4)
    configured = ScannerModel(laser_x=0.0)
    extent = SensorExtent(configured, min_detections=20)
    for _ in range(200):       # a 360 deg, 12 m sensor
        extent.observe(detections_in(rng, 8, (0.0, 0.0, 0.0), (-math.pi, math.pi), (0.2, 12.0)))
    s = extent.scanner
    assert configured.angle_min <= s.angle_min < s.angle_max <= configured.angle_max
    assert s.angle_max - s.angle_min >= configured.field_of_view - math.radians(8.0)
    assert s.visible_range_max == configured.visible_range_max


def test_without_detections_or_with_learning_off_nothing_changes():
    configured = ScannerModel()
    extent = SensorExtent(configured, min_detections=0)
    assert not extent.observe(np.array([[1.0, 0.1]] * 50)) and extent.scanner is configured
    extent = SensorExtent(configured, min_detections=5)
    for z in (np.zeros((0, 2)), np.array([[math.nan, 0.0], [-1.0, 0.0], [1.0, math.inf]])):
        assert not extent.observe(z)
    assert extent.count == 0 and extent.scanner is configured


class Camera:
    """A forward sensor (+-0.6 rad, 8 m, on base_link) that reports each post in view with
    probability p_d, with R's noise; the robot drives a circle with exact odometry."""

    def __init__(self, seed, p_d=0.7, angle=0.6, reach=8.0, clutter=0.0):
        self.model = ScannerModel(laser_x=0.0, angle_min=-angle, angle_max=angle,
                                  visible_range_max=reach, fov_margin=0.0)
        self.rng = np.random.default_rng(seed)
        self.p_d = p_d
        self.std = (0.15, 0.013)
        self.clutter = clutter       # false detections per scan (Poisson), uniform in view
        self.angle, self.reach = angle, reach

    def scan(self, pose):
        seen = [j for j in np.flatnonzero(self.model.visible(pose, POSTS))
                if self.rng.random() < self.p_d]
        z = np.array([measurement_model(pose, POSTS[j]) for j in seen]).reshape(-1, 2)
        z = z + self.rng.standard_normal(z.shape) * self.std
        false = detections_in(self.rng, self.rng.poisson(self.clutter), (0.0, 0.0, 0.0),
                              (-self.angle, self.angle), (0.1, self.reach))
        return np.vstack((z, false))


def track(seed, seconds=30.0, clutter=0.0, **config):
    """A known start at the true pose, the EKF told the camera's R only; the statuses and
    the localizer after `seconds` of a 0.3 m/s, 0.15 rad/s circle."""
    camera = Camera(seed, clutter=clutter)
    start = np.array([0.0, -1.5, 0.0])
    ekf = EkfConfig(range_std=camera.std[0], bearing_std=camera.std[1])
    localizer = GlobalLocalizer(GlobalLocalizerConfig(initialization='known', **config), ekf,
                                POSTS, initial_pose=start)
    truth, odom, t, statuses = start.copy(), np.zeros(3), 0.0, []
    twist = np.array([0.3, 0.0, 0.15])
    for step in range(int(seconds / 0.05)):
        truth, odom, t = compose(truth, twist * 0.05), compose(odom, twist * 0.05), t + 0.05
        localizer.on_odometry(round(t, 9), odom, twist)
        if step % 2:
            statuses.append(localizer.on_landmarks(round(t, 9), camera.scan(truth)).status)
    return statuses, localizer


@pytest.mark.parametrize('seed', range(10))
def test_a_camera_given_only_its_noise_keeps_its_true_start(seed):
    statuses, localizer = track(seed)
    published = np.mean([s in PUBLISHED_STATUSES for s in statuses])
    assert LOST not in statuses and published >= 0.95, (seed, published)
    # The evidence's detection probability follows the camera's 0.7, below the configured 0.9.
    p_d = localizer.bank.scoring.detection_probability
    assert 0.6 <= p_d <= 0.8, p_d


@pytest.mark.parametrize('seed', range(3))
def test_the_learned_window_alone_keeps_the_true_start(seed):
    statuses, _ = track(seed, bank=BankConfig(detection_prior_posts=0.0))
    assert LOST not in statuses


def test_with_the_configured_model_alone_the_same_camera_refutes_its_true_pose():
    """The same runs with the learnings off (the configured 240 deg LiDAR model, P_D 0.9, no
    map errors learned): the posts the camera cannot see, or misses, count against the true
    pose, and it is LOST (what the tests above guard against)."""
    lost = sum(LOST in track(seed, extent_detections=0,
                             bank=BankConfig(detection_prior_posts=0.0,
                                             map_errors_kept=0))[0]
               for seed in range(3))
    assert lost == 3


def test_the_learned_detection_rate_never_rises_above_the_configured_one():
    statuses, localizer = track(1, seconds=20.0)
    camera_free = localizer.bank._configured_scoring.detection_probability
    assert localizer.bank.scoring.detection_probability <= camera_free


@pytest.mark.parametrize('seed', range(10))
def test_the_learned_clutter_follows_the_camera_and_so_does_the_association(seed):
    """A camera with 0.3 false detections a scan (configured: 0.1 over the course LiDAR's
    window): the association's clutter, learned from the detections the tracked pose refuses,
    comes near 0.3 (a mean of about 550 tracked scans with the configured rate as prior worth
    50), and the filters' association weighs with the learned model: the clutter density scaled by
    the learned rate and by the learned window's smaller range x bearing, the camera's
    detection probability."""
    statuses, localizer = track(seed, seconds=60.0, clutter=0.3)
    bank = localizer.bank
    assert LOST not in statuses
    clutter = bank.clutter_rate
    assert 0.22 <= clutter <= 0.36, clutter
    # The evidence keeps the configured clutter (a wrong pose must not learn its way out).
    assert bank.scoring.false_detections_per_scan == \
        bank._configured_scoring.false_detections_per_scan
    configured = bank._configured_scoring
    volume = bank.scanner.visible_range_max * bank.scanner.field_of_view
    configured_volume = ScannerModel().visible_range_max * ScannerModel().field_of_view
    assert volume < 0.6 * configured_volume          # the camera's window was learned
    ekf = bank.ekf_config
    expected = (ekf.clutter_density * clutter / configured.false_detections_per_scan
                * configured_volume / volume)
    (h,) = bank.hypotheses
    assert h.track.filter.clutter_density == pytest.approx(expected, rel=1e-12)
    assert h.track.filter.detection_probability == pytest.approx(
        bank.scoring.detection_probability, rel=1e-12)
    assert 0.6 <= h.track.filter.detection_probability <= 0.8


def test_the_learned_clutter_never_falls_below_the_configured_one():
    """A camera without false detections: the clutter stays at the configured rate."""
    _, localizer = track(2, seconds=30.0, clutter=0.0)
    bank = localizer.bank
    assert bank.clutter_rate == bank._configured_scoring.false_detections_per_scan
    assert bank.clutter_scans > 100


def test_with_learning_off_the_association_keeps_the_configured_model():
    _, localizer = track(3, seconds=20.0, clutter=0.3, extent_detections=0,
                         bank=BankConfig(detection_prior_posts=0.0, clutter_prior_scans=0.0))
    (h,) = localizer.bank.hypotheses
    ekf = localizer.bank.ekf_config
    assert h.track.filter.clutter_density == ekf.clutter_density
    assert h.track.filter.detection_probability == ekf.detection_probability
