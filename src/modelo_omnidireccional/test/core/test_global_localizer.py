"""Global localization end to end (core/ekf/hypotheses.py, core/ekf/global_localizer.py): the
hypothesis bank's comparison and pruning, the status, initialization without a pose,
ambiguity on a symmetric map, kidnapping, and the pipeline with the simulator."""
import dataclasses
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import EkfConfig, measurement_model
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import compose, wrap_angle
from modelo_omnidireccional.core.ekf.search import ScannerModel, ScoringConfig
from modelo_omnidireccional.core.ekf.global_localizer import (
    AMBIGUOUS, DEGRADED, INITIALIZING, LOCALIZED, LOST, GlobalLocalizer,
    GlobalLocalizerConfig)
from modelo_omnidireccional.core.ekf.hypotheses import BankConfig, Hypothesis, HypothesisBank
from modelo_omnidireccional.core.ekf.filter import LandmarkEkf
from modelo_omnidireccional.core.ekf.timeline import EkfLocalizer, Track
from modelo_omnidireccional.core.metrics import chi2_ppf
from modelo_omnidireccional.offline.pipeline import Pipeline, PipelineConfig
from modelo_omnidireccional.sim import DEFAULT_POSTS, SimConfig
from modelo_omnidireccional.sim.world import load_world, worlds_directory

POSTS = np.array(DEFAULT_POSTS, dtype=float)
SCANNER = ScannerModel()


def symmetric_posts():
    """The 16 posts of the shipped worlds/symmetric.yaml: exactly 4-fold symmetric."""
    return load_world(worlds_directory() / 'symmetric.yaml').world.post_array


class Robot:
    """A robot among posts with exact odometry (no slip) and scans of the posts the scanner
    model sees, with the EKF's noise R: the localizer's inputs without the simulator."""

    def __init__(self, posts, pose, seed, clutter=0):
        self.posts = np.asarray(posts, dtype=float)
        self.truth = np.array(pose, dtype=float)
        self.odom = np.zeros(3)
        self.t = 0.0
        self.rng = np.random.default_rng(seed)
        self.clutter = clutter

    def move(self, twist, dt=0.05):
        delta = np.asarray(twist, dtype=float) * dt
        self.truth = compose(self.truth, delta)
        self.odom = compose(self.odom, delta)
        self.t = round(self.t + dt, 9)

    def scan(self):
        seen = np.flatnonzero(SCANNER.visible(self.truth, self.posts))
        z = np.array([measurement_model(self.truth, self.posts[j]) for j in seen]).reshape(-1, 2)
        std = np.sqrt(np.diag(EkfConfig().measurement_covariance))
        z = z + self.rng.standard_normal(z.shape) * std
        for _ in range(self.clutter):
            z = np.vstack((z, [self.rng.uniform(0.5, 2.0), self.rng.uniform(-1.5, 1.5)]))
        return z

    def run(self, localizer, seconds, twist=(0.0, 0.0, 0.0), on_scan=None):
        """Odometry at 20 Hz, a scan every second odometry message; on_scan(report, robot)."""
        reports = []
        for step in range(int(round(seconds / 0.05))):
            self.move(twist)
            localizer.on_odometry(self.t, self.odom, np.asarray(twist, dtype=float))
            if step % 2 == 1:
                report = localizer.on_landmarks(self.t, self.scan())
                reports.append((self.t, report, self.truth.copy()))
                if on_scan is not None:
                    on_scan(report, self)
        return reports


def error(report, truth):
    return math.dist(report.pose[:2], truth[:2])


def make(posts=POSTS, **changes):
    return GlobalLocalizer(GlobalLocalizerConfig(**changes), EkfConfig(), posts)


# --- the bank ---------------------------------------------------------------------------------

def test_a_new_map_forgets_the_posts_a_run_matched_in_the_old_one():
    """The posts of a hypothesis' run are indices into the map: a map with fewer posts must
    not be read with them (the node's /posts can change at any time)."""
    camera = EkfConfig(range_std=0.15, bearing_std=0.013)
    bank = HypothesisBank(camera, POSTS, SCANNER, ScoringConfig())
    h = bank.add_known(POSTS.mean(axis=0).tolist() + [0.0])
    h.run_posts, h.run_distinct = frozenset({3, 12, 15}), 3
    bank.set_map(POSTS[:8])
    assert h.run_posts == frozenset() and h.run_distinct == 0
    assert bank.distinct_posts([1, 2, 7]) == 3


def test_posts_closer_than_the_noise_count_once_towards_confirmation():
    """A cluster of three landmarks 0.15-0.25 m apart fixes the pose no better than one at a
    camera's 0.15 m range noise (distinct_post_sigmas 3: 0.45 m), so three posts of a cluster
    and one elsewhere are 2 distinct posts; at the course LiDAR's 5 mm all four are; with
    distinct_post_sigmas 0 every post counts."""
    posts = np.array(((0.0, 0.0), (0.15, 0.0), (0.1, 0.2), (3.0, 1.0)))
    camera = EkfConfig(range_std=0.15, bearing_std=0.013)
    assert HypothesisBank(camera, posts, SCANNER, ScoringConfig()).distinct_posts(
        [0, 1, 2, 3]) == 2
    assert HypothesisBank(camera, posts, SCANNER, ScoringConfig()).distinct_posts([2, 1]) == 1
    assert HypothesisBank(EkfConfig(), posts, SCANNER, ScoringConfig()).distinct_posts(
        [0, 1, 2, 3]) == 4
    every = BankConfig(distinct_post_sigmas=0.0)
    assert HypothesisBank(camera, posts, SCANNER, ScoringConfig(), every).distinct_posts(
        [0, 1, 2, 3]) == 4
    with pytest.raises(ConfigError, match='distinct_post_sigmas'):
        BankConfig(distinct_post_sigmas=-1.0)


def bank_with_scores(*scores):
    bank = HypothesisBank(EkfConfig(), POSTS, SCANNER, ScoringConfig(), BankConfig())
    for k, history in enumerate(scores):
        h = Hypothesis(k, Track(EkfConfig(), LandmarkEkf(EkfConfig(), (k, 0.0, 0.0), posts=POSTS)),
                       BankConfig(), vetted=True)
        h.scores.extend(history)
        bank.hypotheses.append(h)
    return bank


def test_score_differences_sum_over_the_scans_both_hypotheses_lived_through():
    bank = bank_with_scores([1.0, 2.0, 3.0], [10.0], [5.0, 5.0])
    D = bank.score_differences()
    expected = np.array([[0.0, 3.0 - 10.0, (2.0 + 3.0) - 10.0],
                         [10.0 - 3.0, 0.0, 10.0 - 5.0],
                         [10.0 - 5.0, 5.0 - 10.0, 0.0]])
    np.testing.assert_allclose(D, expected)


def test_prior_odds_enter_every_comparison():
    """score_differences adds each pair's prior log-odds to their scores' difference, so a
    hypothesis born with log(jump_probability) is pruned by equal scores once its prior is
    worth more than ambiguity_log_ratio, and kept while it is worth less."""
    bank = bank_with_scores([1.0, 2.0, 3.0], [10.0], [5.0, 5.0])
    bank.hypotheses[1].prior_log = -4.0
    D = bank.score_differences()
    expected = np.array([[0.0, 3.0 - 10.0 + 4.0, (2.0 + 3.0) - 10.0],
                         [10.0 - 3.0 - 4.0, 0.0, 10.0 - 5.0 - 4.0],
                         [10.0 - 5.0, 5.0 - 10.0 + 4.0, 0.0]])
    np.testing.assert_allclose(D, expected)
    margin = ScoringConfig().ambiguity_log_ratio
    for prior, pruned in ((-margin - 0.1, [1]), (-margin + 0.1, [])):
        bank = bank_with_scores([2.0, 2.0], [2.0, 2.0])
        bank.hypotheses[1].prior_log = prior
        assert [h.id for h in bank.prune()] == pruned


def test_a_candidate_away_from_the_tracked_pose_is_born_with_the_jump_prior():
    """After a kidnapping the search's candidates lie outside the confirmed pose's prior: each
    is born with log(jump_probability) against it (0 with jump_probability 0), and the kidnap
    still switches (the old pose loses tens a scan)."""
    for jump in (GlobalLocalizerConfig().jump_probability, 0.0):
        localizer = GlobalLocalizer(GlobalLocalizerConfig(initialization='known',
                                                          jump_probability=jump),
                                    EkfConfig(), POSTS, initial_pose=(-1.0, 0.5, 0.3))
        robot = Robot(POSTS, (-1.0, 0.5, 0.3), 5)
        robot.run(localizer, 1.0)
        assert localizer.status == LOCALIZED
        old = localizer.bank.hypotheses[0]
        robot.truth = np.array([robot.truth[0] + 1.2, robot.truth[1] + 0.9, robot.truth[2]])
        born = []
        robot.run(localizer, 0.1, on_scan=lambda r, _: born.extend(
            h.prior_log for h in localizer.bank if h is not old))
        assert born and all(p == (math.log(jump) if jump else 0.0) for p in born), born
        reports = robot.run(localizer, 1.0)
        assert reports[-1][1].status == LOCALIZED and error(reports[-1][1], robot.truth) <= 0.05


def test_pruning_removes_the_dominated_and_never_separates_equal_hypotheses():
    margin = ScoringConfig().ambiguity_log_ratio
    bank = bank_with_scores([0.0, 0.0], [0.0, -margin - 0.1], [0.0, -margin + 0.1])
    removed = bank.prune()
    assert [h.id for h in removed] == [1]
    assert [h.id for h in bank] == [0, 2]
    equal = bank_with_scores([3.0] * 50, [3.0] * 50, [3.0] * 50, [3.0] * 50)
    assert equal.prune() == [] and len(equal) == 4


def test_hypotheses_on_one_pose_are_merged_keeping_the_better():
    bank = bank_with_scores([0.0], [1.0])
    bank.hypotheses[1].track = Track(EkfConfig(), LandmarkEkf(EkfConfig(), (0.02, 0.01, 0.0),
                                                              posts=POSTS))
    bank.prune()
    assert [h.id for h in bank] == [1]


# --- the localizer ----------------------------------------------------------------------------

@pytest.mark.parametrize('seed', range(4))
def test_global_initialization_publishes_only_after_confirmation_and_accurately(seed):
    rng = np.random.default_rng(100 + seed)
    pose = (rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi))
    localizer = make()
    robot = Robot(POSTS, pose, seed)
    reports = robot.run(localizer, 1.5)
    statuses = [r.status for _, r, _ in reports]
    confirm = localizer.config.confirm_scans
    assert statuses[:confirm - 1] == [INITIALIZING] * (confirm - 1)
    assert all(s == LOCALIZED for s in statuses[confirm - 1:])
    for _, report, truth in reports:
        assert report.published == (report.pose is not None)
        if report.published:
            assert error(report, truth) < 0.01
            assert abs(wrap_angle(report.pose[2] - truth[2])) < 0.005
    assert localizer.searches == 1 and reports[-1][1].hypotheses == 1


def test_a_symmetric_map_stays_ambiguous_and_publishes_nothing():
    posts = symmetric_posts()
    localizer = make(posts)
    robot = Robot(posts, (1.1, -0.6, 0.4), 3)
    reports = robot.run(localizer, 6.0, twist=(0.05, 0.0, 0.3))
    assert all(r.status == AMBIGUOUS and r.hypotheses == 4 and r.pose is None
               for _, r, _ in reports)


def test_two_posts_in_view_are_never_enough_to_publish():
    """The only candidate is right, but a pose tested with one degree of freedom is not
    published (min_posts_to_confirm)."""
    posts = np.array([[3.0, 0.0], [3.0, 1.5], [-3.0, 5.0]])   # the third behind the view
    localizer = make(posts)
    robot = Robot(posts, (0.0, 0.0, 0.0), 4)
    reports = robot.run(localizer, 3.0)
    assert all(r.status == INITIALIZING and not r.published for _, r, _ in reports)
    assert reports[-1][1].hypotheses == 1
    assert math.dist(localizer.pose[:2], (0.0, 0.0)) < 0.02


@pytest.mark.parametrize('push, turn, twist', [
    (1.5, 1.0, (0.0, 0.0, 0.0)), (3.0, 0.0, (0.05, 0.0, 0.3)), (0.0, 3.14, (0.0, 0.0, 0.0)),
    (0.3, 0.0, (0.05, 0.0, 0.3))])
def test_a_kidnapping_is_detected_at_once_and_relocalized(push, turn, twist):
    localizer = make()
    robot = Robot(POSTS, (-1.0, 0.5, 0.3), 5)
    robot.run(localizer, 1.0, twist)
    assert localizer.status == LOCALIZED
    robot.truth = np.array([robot.truth[0] + push * 0.8, robot.truth[1] + push * 0.6,
                            wrap_angle(robot.truth[2] + turn)])
    reports = robot.run(localizer, 2.0, twist)
    # The first scan after the kick already refutes the tracked pose.
    first = reports[0][1]
    assert first.status != LOCALIZED or error(first, reports[0][2]) <= 0.05
    relocalized = [t for t, r, truth in reports if r.published and error(r, truth) <= 0.05]
    assert relocalized and relocalized[0] - reports[0][0] <= 0.5
    assert all(error(r, truth) <= 0.05 for _, r, truth in reports if r.published)
    assert reports[-1][1].status == LOCALIZED


def wide_prior_trial(seed, wide_prior_probability, seconds=3.0):
    """A known start whose covariance is wide (0.4 m, 0.4 m, 0.6 rad: as after a long stretch
    without landmarks) with the truth drawn from it, so the prior is consistent; the robot
    turns through the posts. Returns (published rows off by more than max(0.3 m, 3 sigma),
    the last published error [m] or None, searches)."""
    rng = np.random.default_rng(seed)
    mean = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5),
                     rng.uniform(-math.pi, math.pi)])
    sd = np.array([0.4, 0.4, 0.6])
    truth = mean + rng.standard_normal(3) * sd
    localizer = GlobalLocalizer(
        GlobalLocalizerConfig(initialization='known',
                              wide_prior_probability=wide_prior_probability),
        EkfConfig(), POSTS, initial_pose=mean, initial_covariance=np.diag(sd ** 2))
    off, last, sigmas = 0, None, []

    def published_sigma(report, _robot):   # the covariance published with this scan's pose
        sigmas.append(math.sqrt(np.linalg.eigvalsh(localizer.covariance[:2, :2])[-1])
                      if report.published else None)
    for (_, report, true_pose), sigma in zip(
            Robot(POSTS, truth, seed).run(localizer, seconds, twist=(0.2, 0.0, 0.3),
                                          on_scan=published_sigma), sigmas):
        if report.published:
            last = error(report, true_pose)
            off += last > max(0.3, 3.0 * sigma)
    return off, last, localizer.searches


def test_a_wide_prior_gets_the_rivals_it_allows_and_ends_on_the_truth():
    """20 seeded wide priors: with the search on wide priors every run ends within 5 cm of
    the truth and publishes nothing off. Without it (wide_prior_probability 0) the tracker
    alone matches the first scans to the wrong posts: most runs end more than 5 cm off and
    some publish poses off by more than 3 sigma (what the search is for)."""
    on = [wide_prior_trial(seed, 0.999) for seed in range(20)]
    assert sum(off for off, _, _ in on) == 0
    assert all(last is not None and last <= 0.05 for _, last, _ in on), on
    assert all(searches >= 1 for _, _, searches in on)
    off_runs = [wide_prior_trial(seed, 0.0) for seed in range(20)]
    assert all(searches == 0 for _, _, searches in off_runs)
    assert sum(last is None or last > 0.05 for _, last, _ in off_runs) >= 10
    assert sum(off > 0 for off, _, _ in off_runs) >= 1


def test_a_tight_prior_runs_no_search():
    """A tracked pose within the DEGRADED limits asks for no search (the tracking cost)."""
    start = (-2.0, 2.0, math.pi / 2)
    localizer = GlobalLocalizer(GlobalLocalizerConfig(initialization='known'), EkfConfig(),
                                POSTS, initial_pose=start,
                                initial_covariance=np.diag([0.02 ** 2, 0.02 ** 2, 0.02 ** 2]))
    Robot(POSTS, start, 8).run(localizer, 5.0, twist=(0.2, 0.1, 0.2))
    assert localizer.searches == 0 and localizer.status == LOCALIZED


def test_clutter_does_not_unsettle_a_localized_robot():
    localizer = make()
    robot = Robot(POSTS, (0.5, -0.5, 2.0), 6, clutter=1)
    reports = robot.run(localizer, 4.0, twist=(0.05, 0.0, 0.3))
    assert all(r.status == LOCALIZED for _, r, _ in reports[3:])
    assert all(error(r, truth) < 0.02 for _, r, truth in reports if r.published)


def test_windowed_nis_and_unassociated_fraction():
    localizer = make(window_scans=5)
    robot = Robot(POSTS, (0.2, 0.1, -1.0), 7, clutter=1)
    reports = robot.run(localizer, 2.0)
    h = localizer.reported
    outcomes = list(h.window)
    assert len(outcomes) == 5
    report = reports[-1][1]
    accepted = sum(o.accepted for o in outcomes)
    assert report.window_dof == 2 * accepted
    assert report.window_nis == pytest.approx(sum(o.nis for o in outcomes))
    # Exact below 30 dof, Wilson-Hilferty above (within 2e-3 of the exact quantile).
    assert report.window_nis_bound == pytest.approx(chi2_ppf(0.99, 2 * accepted), rel=2e-3)
    detections = sum(o.detections for o in outcomes)
    assert report.unassociated_fraction == pytest.approx(1.0 - accepted / detections)
    assert report.unassociated_fraction == pytest.approx(5 / detections)   # the clutter


def test_known_initialization_tracks_exactly_like_the_ekf_localizer():
    """One confirmed hypothesis: the same filter on the same inputs. One search, on the first
    scan, whose prior (Sigma0: 0.1 m, 0.1 rad) is wider than the DEGRADED limits of the
    course LiDAR (5 cm, 0.05 rad): it finds no rival, and nothing changes."""
    start = (-2.0, 2.0, math.pi / 2)
    mine = GlobalLocalizer(GlobalLocalizerConfig(initialization='known'), EkfConfig(), POSTS,
                           initial_pose=start)
    reference = EkfLocalizer(EkfConfig(), start, posts=POSTS)
    a, b = Robot(POSTS, start, 8), Robot(POSTS, start, 8)
    reports = a.run(mine, 5.0, twist=(0.2, 0.1, 0.2))
    b.run(reference, 5.0, twist=(0.2, 0.1, 0.2))
    np.testing.assert_allclose(mine.pose, reference.pose, atol=1e-12)
    np.testing.assert_allclose(mine.covariance, reference.covariance, atol=1e-15)
    assert mine.searches == 1 and all(r.status == LOCALIZED for _, r, _ in reports)


def test_known_initialization_needs_a_pose_and_configs_are_validated():
    with pytest.raises(ConfigError, match='initial pose'):
        GlobalLocalizer(GlobalLocalizerConfig(initialization='known'), EkfConfig(), POSTS)
    for changes, field in ((dict(initialization='guess'), 'initialization'),
                           (dict(confirm_scans=0), 'confirm_scans'),
                           (dict(min_posts_to_confirm=1), 'min_posts_to_confirm'),
                           (dict(window_nis_probability=1.0), 'window_nis_probability'),
                           (dict(confirm_views=-1), 'confirm_views'),
                           (dict(degraded_position_sigmas=0.0), 'degraded_position_sigmas'),
                           (dict(lost_position_std=-1.0), 'lost_position_std')):
        with pytest.raises(ConfigError, match=field):
            GlobalLocalizerConfig(**changes)
    for changes, field in ((dict(inconsistency_log_ratio=0.0), 'inconsistency_log_ratio'),
                           (dict(visibility_sigmas=-1.0), 'visibility_sigmas'),
                           (dict(view_distance=math.nan), 'view_distance'),
                           (dict(map_errors_kept=-1), 'map_errors_kept'),
                           (dict(map_error_sightings=0), 'map_error_sightings'),
                           (dict(map_error_sigmas=math.nan), 'map_error_sigmas')):
        with pytest.raises(ConfigError, match=field):
            BankConfig(**changes)


def test_scans_without_the_expected_posts_refute_the_pose():
    """A localized robot whose scans stop showing the posts it expects (blinded, or carried
    off to where it sees nothing it expects) stops publishing within a second."""
    localizer = make()
    robot = Robot(POSTS, (0.0, 0.0, 0.0), 9)
    robot.run(localizer, 1.0)
    assert localizer.status == LOCALIZED
    statuses = []
    for step in range(20):
        robot.move((0.0, 0.0, 0.0))
        localizer.on_odometry(robot.t, robot.odom, np.zeros(3))
        if step % 2 == 1:
            statuses.append(localizer.on_landmarks(robot.t, np.zeros((0, 2))).status)
    assert statuses[0] in (LOCALIZED, DEGRADED)
    assert LOST in statuses[:10] and statuses[-1] == LOST


@pytest.mark.parametrize('reconfirm_posts', [2, 0])
def test_a_pose_refuted_for_a_moment_is_confirmed_again_by_two_posts(reconfirm_posts):
    """With two posts in view (never enough to confirm a new pose), a confirmed pose refuted
    by three scans (a detection where no post is, the posts expected not seen: a burst of
    slip) is the same track: confirmed again by the next consistent scans (the lapse); off,
    it stays LOST. Every pose published is the truth's."""
    posts = np.array([[3.0, 0.0], [3.0, 1.5], [-3.0, 5.0]])   # the third behind the view
    start = (0.0, 0.0, 0.0)
    localizer = GlobalLocalizer(
        GlobalLocalizerConfig(initialization='known', reconfirm_posts=reconfirm_posts),
        EkfConfig(), posts, initial_pose=start)
    robot = Robot(posts, start, 4)
    assert robot.run(localizer, 2.0)[-1][1].status == LOCALIZED
    status, scans = LOCALIZED, 0
    while status != LOST and scans < 20:          # one detection where no post is, a scan
        for _ in range(2):
            robot.move((0.0, 0.0, 0.0))
            localizer.on_odometry(robot.t, robot.odom, np.zeros(3))
        status = localizer.on_landmarks(robot.t, np.array([[1.0, -1.2]])).status
        scans += 1
    assert status == LOST and localizer.searches == 1     # no search on one detection
    reports = robot.run(localizer, 2.0)
    published = [(r, truth) for _, r, truth in reports if r.published]
    if reconfirm_posts:
        assert [r.status for _, r, _ in reports[:3]] == [LOST, LOST, LOCALIZED]
        assert reports[-1][1].status == LOCALIZED
        assert published and all(error(r, truth) < 0.02 for r, truth in published)
    else:
        assert not published and reports[-1][1].status == LOST


@pytest.mark.parametrize('map_errors_kept', [32, 0])
def test_a_post_moved_in_the_world_does_not_refute_the_pose_when_it_is_all_in_view(
        map_errors_kept):
    """A post of the map stands 0.3 m from where the world has it. Seen beside three posts
    that are where the map says, the tracked pose learns both discrepancies (the mapped post
    missed, the detection refused); turned so that the moved post is all it sees, the same
    discrepancies are no new evidence: it stays published, on the truth. Off, those scans
    refute it."""
    posts = np.array([[3.0, 0.0], [3.0, 1.5], [3.0, -1.5], [4.0, -0.5]])
    world = posts.copy()
    world[1] += (0.3, 0.0)
    start = (0.0, 0.0, 0.0)
    localizer = GlobalLocalizer(
        GlobalLocalizerConfig(initialization='known',
                              bank=BankConfig(map_errors_kept=map_errors_kept)),
        EkfConfig(), posts, initial_pose=start)
    robot = Robot(world, start, 6)
    reports = robot.run(localizer, 5.0)      # the sensor window is learned on the way
    assert all(r.published for _, r, _ in reports[2:])
    # Turn left until the post where the map has it leaves the view (past 115 deg on the
    # right), the moved one still in it; then stand.
    reports = robot.run(localizer, 2.05 / 0.5, twist=(0.0, 0.0, 0.5))
    assert SCANNER.visible(robot.truth, world).tolist() == [False, True, False, False]
    reports += robot.run(localizer, 4.0)
    alone = [(r, truth) for _, r, truth in reports[-40:]]
    if map_errors_kept:
        assert all(r.published for r, _ in alone)
        assert all(error(r, truth) < 0.02 for r, truth in alone)
    else:
        assert alone[-1][0].status == LOST and not alone[-1][0].published


# --- with the simulator -----------------------------------------------------------------------

def run_sim(pose, seed, kick=None, seconds=6.0):
    sim = dataclasses.replace(SimConfig(), initial_pose=pose)
    pipeline = Pipeline(PipelineConfig(
        sim=sim, seed=seed, control='schedule', duration=seconds,
        twist_schedule=((0.0, 0.0, 0.0, 0.0), (0.5, 0.05, 0.0, 0.3)),
        ekf_initialization='global'))
    if kick is not None:
        pipeline.run_until(kick[0])
        pipeline.sim.kick(*kick[1:])
    trace = pipeline.run()
    e = trace.ekf
    err = np.hypot(*(e.pose[:, :2] - trace.truth[:, :2]).T)
    return trace, e, err


def false_confidences(trace, e, err, after=0.0):
    rows = np.flatnonzero(e.published & (trace.t > after))
    bad = 0
    for row in rows:
        d = e.pose[row, :2] - trace.truth[row, :2]
        if err[row] > 0.2 and d @ np.linalg.solve(e.covariance[row, :2, :2], d) > 9.0:
            bad += 1
    return bad


@pytest.mark.parametrize('pose, seed', [((2.2, 2.3, 0.1), 1), ((-2.6, -0.4, -2.5), 2),
                                        ((0.3, 0.2, 1.9), 3)])
def test_pipeline_localizes_globally_with_the_simulator(pose, seed):
    trace, e, err = run_sim(pose, seed)
    published = np.flatnonzero(e.published)
    assert published.size and trace.t[published[0]] <= 1.0
    assert err[published].max() <= 0.05
    assert false_confidences(trace, e, err) == 0
    assert e.status[-1] == LOCALIZED and e.search_t.size == 1


def test_pipeline_recovers_from_a_two_metre_kidnapping():
    trace, e, err = run_sim((-1.0, -1.0, 0.5), 4, kick=(3.0, 1.6, 1.2, 2.0), seconds=6.0)
    after = trace.t > 3.0
    published = np.flatnonzero(after & e.published & (err <= 0.05))
    assert published.size and trace.t[published[0]] - 3.0 <= 1.0
    # Only the odometry rows between the kick and the first scan after it (0.1 s) may
    # carry the old pose; 1 s is allowed.
    assert false_confidences(trace, e, err, after=3.1 + 1e-9) == 0
    assert np.all(err[after & e.published & (trace.t > 4.0)] <= 0.05)


def test_pipeline_refuses_a_wrong_initialization():
    with pytest.raises(ConfigError, match='ekf_initialization'):
        PipelineConfig(ekf_initialization='guess')


def test_late_scans_localize_as_well():
    """Scans delivered 0.1 s after their stamp (after two newer odometry messages): a new
    hypothesis starts at the scan's stamp and catches up with the buffered odometry."""
    localizer = make()
    robot = Robot(POSTS, (1.0, -0.8, 2.5), 10)
    pending, errors = [], []
    twist = np.array([0.1, 0.05, 0.3])
    for step in range(60):
        robot.move(twist)
        localizer.on_odometry(robot.t, robot.odom, twist)
        if step % 2 == 1:
            pending.append((robot.t, robot.scan()))
        if len(pending) > 1:
            stamp, z = pending.pop(0)
            report = localizer.on_landmarks(stamp, z)
            assert report.late
            if report.published:
                errors.append(error(report, robot.truth))
    assert localizer.status == LOCALIZED and len(errors) > 20
    assert max(errors) < 0.02


def test_without_scans_the_status_follows_the_growing_covariance():
    """LiDAR silent while driving: the published covariance grows with the distance driven
    (here by 10 % of it: the odometry scales are not learnt yet); DEGRADED, still published,
    once its position std exceeds degraded_position_sigmas x range_std, and never LOST on the
    covariance alone: only evidence refutes a pose. With lost_position_std set, LOST beyond it."""
    def drive(config):
        localizer = GlobalLocalizer(config, EkfConfig(), POSTS)
        robot = Robot(POSTS, (0.0, 0.0, 0.0), 11)
        robot.run(localizer, 1.0)
        assert localizer.status == LOCALIZED
        twist = np.array([0.3, 0.0, 0.0])
        seen = []
        for _ in range(400):
            robot.move(twist)
            localizer.on_odometry(robot.t, robot.odom, twist)
            seen.append(localizer.status)
        runs = [s for k, s in enumerate(seen) if k == 0 or seen[k - 1] != s]
        std = math.sqrt(max(np.linalg.eigvalsh(localizer.covariance[:2, :2])))
        return localizer, runs, std

    localizer, runs, std = drive(GlobalLocalizerConfig())
    assert runs == [LOCALIZED, DEGRADED]
    assert localizer.published and std > 0.5      # metres of honest uncertainty, published
    assert std > localizer.degraded_position_std
    localizer, runs, std = drive(GlobalLocalizerConfig(lost_position_std=0.5))
    assert runs == [LOCALIZED, DEGRADED, LOST]
    assert not localizer.published and std > 0.5
