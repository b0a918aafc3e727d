"""A small bank of pose hypotheses, each its own landmark EKF, for global localization.

Each hypothesis is a track of the bank's one timeline (timeline.py: the inputs kept once, in
stamp order; each track a filter checkpointed after every input it applied, with the late
scans, odometry scales and re-acquisition of the project's filter), advanced with the same
odometry and updated with the same scans as the others. Where the global search finds several poses that fit a scan about
equally well (search/search.py), all of them are kept here, and motion and new scans
separate them: the wrong ones come to predict posts where there are none, or miss posts
that are there.

Score of hypothesis h on one scan: the log-likelihood ratio of the scan under h's
prediction against "every detection is clutter" (search.scan_log_likelihood,
the currency of the search):

    l_h = sum over detections its EKF accepted [log(P_D / lambda) + log N(y; 0, S)]
          + (posts h's pose should see that no detection explains) * log(1 - P_D),

with y and NIS from the EKF's own association (the sequential NIS of one scan add up to the
joint NIS) and S the joint innovation covariance at the prediction (the Occam factor: a
widened prior explains anything and pays for it). Rejected and ambiguous detections count
as clutter.

Comparison: h dominates g when sum(l_h - l_g) over the scans both have lived through exceeds
ambiguity_log_ratio; dominated hypotheses are pruned. A hypothesis born later is therefore
judged only on the scans it has seen (no hypothesis wins on age), and two hypotheses that
predict every scan equally well (an exactly symmetric map) are never separated. While a
hypothesis is alone its scores are not needed and not computed (the tracking cost stays the
EKF's); they start with the scan on which a rival appears.

Consistency of h with the scans: a one-sided cumulative sum (CUSUM, Page's test) of the
evidence against h. The evidence of one scan is the log-likelihood ratio of the scan under h
against "h is wrong" (the robot is elsewhere: what it detects is unrelated to what h
predicts, and what h predicts it should see it does not):

    e = P_D n_bar + sum over detections log((d_k + lambda) / (lambda + P_D n_bar / V))
        + (posts h should see that no detection explains) * log(1 - P_D),

d_k the detection's density under h (the sum over the posts in its gate of P_D N(y; 0, S),
from the joint association), lambda the clutter density, V the sensor's range x bearing
window and n_bar the posts in view from an average pose of the arena (visibility.AverageView):
under "wrong" the detections are a Poisson process of the map's posts seen from wherever
the robot is, P_D n_bar per scan, plus the clutter. An empty scan where h expects nothing
is then mild evidence for h (+P_D n_bar), so a long stretch without landmarks, with a
stray false detection now and then, does not ratchet the doubt up. A post counts as one h
should see only where it is in view with a margin of ``visibility_sigmas`` standard
deviations of where the sensor would report it (h's uncertainty and the sensor's noise),
so a pose made uncertain by a long stretch without landmarks, or a noisy sensor at the edge
of its window, does not count against itself posts it cannot be sure of. Then

    E <- max(0, E - e),   inconsistent while E >= inconsistency_log_ratio.

Every term scales with the sensor (P_D, the noise in S, the clutter) and with h's own
uncertainty (S): a kidnapped filter collects tens per scan and is refuted at once; a
filter that sees one landmark in three scans (P_D 0.7) drifts back to 0 between misses;
only a run of evidence worth more than the threshold refutes a pose.

The map's errors: the terms above treat each scan's discrepancies (a post h expects and does
not see, a detection no post explains) as new evidence, which a map error is not: a post
moved or gone, or a landmark the map lacks, shows the same discrepancy on every scan, at one
place, and refutes the true pose whenever it is the only landmark in view. A tracked
(confirmed or lapsed) hypothesis therefore remembers the discrepancies of the consistent
scans that support it (two distinct posts matched at least, more matches than
discrepancies: the pose, not the map, held right), once ``map_error_sightings`` such scans
showed them (a false detection or a post missed by chance rarely comes back at the same
place), at most ``map_errors_kept`` places; seen again, the same one (that post missed, a
refusal within ``map_error_sigmas`` of a remembered place) leaves out its term. A wrong pose
shows discrepancies wherever it looks, rarely on a scan that supports it, and is refuted as
before; a post matched again is no longer remembered as gone, and a pose lost for good
forgets it all.
"""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from typing import NamedTuple, Optional

import numpy as np

from ..errors import ConfigError
from ..geometry import compose, inverse
from .association import ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED
from .config import EkfConfig
from .status import Standing
from .search import (AverageView, Candidate, ScannerModel, ScoringConfig, Visibility,
                     joint_innovation_log_det, same_pose, scan_log_likelihood)
from .filter import LandmarkEkf
from .timeline import StepResult, Timeline, Track, _finite_stamp, _finite_vector


MODELS_KEPT = 16     # sensor models whose visibility the bank keeps (the newest)


@dataclass(frozen=True)
class BankConfig:
    """Parameters of HypothesisBank (units in the comments)."""

    capacity: int = 32                  # hypotheses kept at most (the best by score) [-]
    history_scans: int = 200            # scores kept per hypothesis for comparisons [scans]
    # Evidence against a hypothesis (the CUSUM of the module doc) that makes the scans
    # inconsistent with it: ln(1e6) [-].
    inconsistency_log_ratio: float = math.log(1e6)
    # A post counts as one the sensor should see only where it is in view by this many
    # standard deviations of its predicted range and bearing [-].
    visibility_sigmas: float = 2.0
    # Two scans test a pose from different viewpoints when the pose moved by this much
    # between them (multi-view confirmation, global_localizer.py) [m, rad].
    view_distance: float = 0.2
    view_angle: float = 0.2
    # Hypotheses (or a search candidate and a hypothesis) closer than this are one [m, rad].
    merge_distance: float = 0.1
    merge_angle: float = 0.05
    # Added to a new hypothesis' least-squares pose covariance: room for what the search's
    # noise model misses (variances [m^2, m^2, rad^2]).
    birth_covariance_floor: tuple = (1e-6, 1e-6, 1e-6)
    # The detection probability the evidence uses is learned from the posts a lone,
    # confirmed, consistent hypothesis expects and sees: a Beta mean with the configured
    # value as prior worth this many posts; never above the configured value (a sensor
    # that misses more than configured does not refute its true pose with its misses; one
    # that misses less keeps the configured margin for occluders) [-]. 0: the configured
    # value only.
    detection_prior_posts: float = 50.0
    # The clutter (false detections per scan: false landmarks, outliers, objects not in the
    # map) the filters' joint association weighs with: the detections a lone, confirmed,
    # consistent hypothesis refuses, a mean with the configured rate as prior worth this
    # many scans; never below the configured rate. More clutter only makes a lone detection
    # that fits a post in a wide gate less trusted. The evidence keeps the configured rate:
    # learned from a wrong pose (its refused detections are the posts it mismatches) it
    # would make that pose harder to refute. The learned detection probability and sensor
    # window also set the association's model [-]. 0: the configured rate only.
    clutter_prior_scans: float = 50.0
    # Posts closer together than this many range sigmas (the EKF's range_std) count as one
    # towards confirmation (min_posts_to_confirm): at the sensor's noise a cluster of
    # landmarks fixes the pose no better than one landmark, and a pose shifted along the
    # cluster explains its detections (swapped) as well as the true one. 0: every post
    # counts [-].
    distinct_post_sigmas: float = 3.0
    # What a tracked (confirmed or lapsed) pose learns of the map's errors, a post moved or
    # gone, a landmark the map lacks: a post it expected and did not see, and a detection it
    # refused, on a consistent scan whose other detections it matched to two distinct posts
    # or more, more matches than discrepancies, are remembered, and the same discrepancy seen
    # again (that post missed, a refusal within map_error_sigmas of a place remembered) is no
    # new evidence against it. A wrong pose shows discrepancies wherever it looks; a map
    # error at one place, which without this refutes the true pose each time it is the only
    # landmark in view. Places remembered at most [-]; 0: off (every discrepancy counts on
    # every scan).
    map_errors_kept: int = 32
    # Supported scans that must show a discrepancy before it is remembered: a map error comes
    # back, a false detection or a post missed by chance rarely does at the same place [-].
    map_error_sightings: int = 2
    # The place of a refused detection: within this many std of its position in map (the
    # pose's position std and the sensor's range and bearing noise) [-].
    map_error_sigmas: float = 3.0

    def __post_init__(self):
        for name, lowest in (('capacity', 1), ('history_scans', 1), ('map_errors_kept', 0),
                             ('map_error_sightings', 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                    or value < lowest:
                raise ConfigError(f'{name} must be a whole number >= {lowest}, got {value!r}')
            object.__setattr__(self, name, int(value))
        for name in ('merge_distance', 'merge_angle', 'inconsistency_log_ratio',
                     'view_distance', 'view_angle'):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f'{name} must be finite and > 0, got {value!r}')
            object.__setattr__(self, name, float(value))
        for name in ('visibility_sigmas', 'detection_prior_posts', 'clutter_prior_scans',
                     'distinct_post_sigmas', 'map_error_sigmas'):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, (int, float))
                                               and math.isfinite(value) and value >= 0):
                raise ConfigError(f'{name} must be finite and >= 0, got {value!r}')
            object.__setattr__(self, name, float(value))
        floor = tuple(float(v) for v in self.birth_covariance_floor)
        if len(floor) != 3 or not all(math.isfinite(v) and v >= 0 for v in floor):
            raise ConfigError('birth_covariance_floor must be 3 finite variances >= 0')
        object.__setattr__(self, 'birth_covariance_floor', floor)


class ScanOutcome(NamedTuple):
    """What one scan did to one hypothesis."""
    detections: int
    accepted: int
    rejected: int
    ambiguous: int
    missed: int                 # visible posts (from the updated pose) no detection explains
    nis: float                  # sum of the accepted updates' NIS [-]
    consistent: bool
    updates: tuple              # the EKF's UpdateResult per detection
    distinct: int = 0           # accepted posts, those closer than distinct_post_sigmas one


class _Pending(NamedTuple):
    """What the score of a scan needs, kept until a rival makes the score matter."""
    x: np.ndarray               # prior state at the scan (the filter's array)
    P: np.ndarray               # its covariance
    posts: list                 # indices of the posts of the accepted detections
    R: Optional[np.ndarray]     # (K, 2, 2) their measurement covariances; None: the EKF's R
    outcome: ScanOutcome
    # With joint association: the detections' densities under the prior ({index: density}),
    # from which the score is the scan's marginal likelihood (``scan_score``).
    densities: Optional[dict] = None


class Hypothesis:
    """One pose hypothesis: its filter, its scores and its standing."""

    def __init__(self, ident: int, track: Track, config: BankConfig,
                 vetted: bool, confirmed: bool = False, window_scans: int = 10):
        self.id = ident
        self.track = track
        self.scores: deque = deque(maxlen=config.history_scans)
        self.window: deque = deque()      # the last window_scans ScanOutcomes
        self._window_scans = window_scans
        # Running sums over the window: NIS, accepted, detections.
        self.window_nis, self.window_accepted, self.window_detections = 0.0, 0, 0
        # vetted: born from a global search, or a search ran on a scan it explained, so any
        # rival the scans allow is in the bank too. confirmed: published when alone.
        self.vetted = vetted
        self.confirmed = confirmed
        self.consistent_run = 0      # consecutive consistent scans since vetted
        self.inconsistent_run = 0    # consecutive inconsistent scans
        self.doubt = 0.0             # the CUSUM of evidence against it (module doc)
        self.views = 0               # viewpoints with posts matched since vetted
        self.view_pose = None        # pose of the last of them
        self.most_posts = 0          # most distinct posts accepted in one scan since vetted
        # Posts accepted over the current consistent run while alone, from the scans it
        # explained whole (the bank's rule), and how many of them are distinct.
        self.run_posts: frozenset = frozenset()
        self.run_distinct = 0
        self.lapsed = False          # lost its confirmation alone, by inconsistent scans (status.py)
        # The map's errors it learned while tracked (BankConfig.map_errors_kept): per post, the
        # supported scans that missed it since it was last matched; places [x, y, scans] in
        # map [m] of refused detections (landmarks the map lacks).
        self.absent_posts: dict = {}
        self.unmapped: deque = deque(maxlen=max(config.map_errors_kept, 1))
        self._sightings = config.map_error_sightings
        self.last: Optional[ScanOutcome] = None   # outcome of the latest scan (None: none)
        self.pending: Optional[_Pending] = None
        self.born_now = False        # created from the current scan's search
        # Its prior log-odds against the others, in every comparison (score_differences):
        # log(jump_probability) for a candidate that appeared away from a confirmed, tracked
        # pose (global_localizer.py), 0 otherwise.
        self.prior_log = 0.0

    @property
    def pose(self) -> np.ndarray:
        return self.track.filter.x[:3].copy()

    @property
    def covariance(self) -> np.ndarray:
        """The filter's state covariance (P's pose block); what is published is
        track.covariance (the invariant error's second moment)."""
        return self.track.filter.P[:3, :3].copy()

    def add_to_window(self, outcome: ScanOutcome) -> None:
        self.window.append(outcome)
        self.window_nis += outcome.nis
        self.window_accepted += outcome.accepted
        self.window_detections += outcome.detections
        if len(self.window) > self._window_scans:
            old = self.window.popleft()
            self.window_nis -= old.nis
            self.window_accepted -= old.accepted
            self.window_detections -= old.detections
            if not self.window:
                self.window_nis = 0.0

    def standing(self) -> Standing:
        """What the status decisions read of it (status.py)."""
        P = self.track.filter.P
        return Standing(self.vetted, self.confirmed, self.consistent_run,
                        self.inconsistent_run, self.most_posts, self.views, position_std(P),
                        math.sqrt(max(P.item(2, 2), 0.0)), self.run_distinct, self.lapsed)

    def confirm(self) -> None:
        self.confirmed = True
        self.lapsed = False

    def unconfirm(self, lapsed: bool = False) -> None:
        """Lost: it must be vetted and confirmed again before it is published, or, lapsed,
        re-confirmed (status.py). Lost for good, what it learned of the map is forgotten."""
        self.confirmed = self.vetted = False
        self.lapsed = lapsed
        self.consistent_run = 0
        if not lapsed:
            self.forget_map_errors()

    def end_lapse(self) -> None:
        self.lapsed = False
        self.forget_map_errors()

    def forget_map_errors(self) -> None:
        self.absent_posts = {}
        self.unmapped.clear()

    def _place(self, x: float, y: float, radius: float) -> Optional[list]:
        for place in self.unmapped:
            if math.hypot(x - place[0], y - place[1]) <= radius:
                return place
        return None

    def knows_absent(self, post: int) -> bool:
        """The post was learned not to be where the map has it."""
        return self.absent_posts.get(post, 0) >= self._sightings

    def knows_unmapped(self, x: float, y: float, radius: float) -> bool:
        """A landmark the map lacks was learned within radius [m] of (x, y)."""
        place = self._place(x, y, radius)
        return place is not None and place[2] >= self._sightings

    def learn_map_errors(self, supported: bool, missed, refused, matched) -> None:
        """After a scan, tracked: the posts it matched are there; on a supported scan
        (consistent, its other detections matched), a sighting more of each post it missed
        not being there and of a landmark the map lacks at each place it refused a detection
        ((x, y, radius) each)."""
        absent = self.absent_posts
        for j in matched:
            absent.pop(j, None)
        if supported:
            for j in missed:
                absent[j] = absent.get(j, 0) + 1
            for x, y, radius in refused:
                place = self._place(x, y, radius)
                if place is None:
                    self.unmapped.append([x, y, 1])
                else:
                    place[2] += 1

    def born_from(self, candidate: Candidate, distinct: int) -> None:
        """Just made from a search candidate: its first score is the candidate's, and the scan
        it was found on counts as its first consistent one."""
        self.scores.append(candidate.log_likelihood)
        self.consistent_run = 1
        self.most_posts = distinct      # of the candidate's paired posts
        self.run_posts, self.run_distinct = frozenset(), 0
        self.born_now = True

    def moved_to(self, track: Track, candidate: Candidate) -> None:
        """Restarted at a candidate within merge distance (the same hypothesis, nudged): its
        standing and history are kept, the doubt is cleared, the scan's score is the
        candidate's (the prediction it replaces failed)."""
        self.track = track
        self.inconsistent_run = 0
        self.doubt = 0.0
        self.last = None
        self.pending = None
        self.scores.append(candidate.log_likelihood)

    def start_scan(self) -> None:
        """A new scan: the previous one's pending score and birth mark no longer apply."""
        self.pending = None
        self.born_now = False

    def missed_scan(self) -> None:
        """The scan did not reach its filter (refused, or before its anchor)."""
        self.start_scan()
        self.last = None

    def take_scan(self, outcome: ScanOutcome, evidence: float, limit: float,
                  pending: Optional['_Pending'], new_view: bool,
                  run_posts: tuple = (frozenset(), 0)) -> bool:
        """The scan's outcome: the evidence against it (the CUSUM of the module doc, limit its
        threshold), its window and its standing; pending: what its score needs (None: the
        scan tells nothing either way); run_posts: (the posts of its run, this scan's included,
        how many distinct), kept when it stays consistent. Returns whether it stays
        consistent."""
        self.doubt = max(0.0, self.doubt - evidence)
        consistent = self.doubt < limit
        if outcome.consistent != consistent:
            outcome = outcome._replace(consistent=consistent)
        self.last = outcome
        if pending is None:
            return consistent
        self.pending = pending if pending.outcome is outcome else pending._replace(outcome=outcome)
        self.add_to_window(outcome)
        if consistent:
            self.inconsistent_run = 0
            if self.vetted or self.lapsed:
                self.consistent_run += 1
                self.run_posts, self.run_distinct = run_posts
                self.most_posts = max(self.most_posts, outcome.distinct)
                if outcome.accepted and new_view:
                    self.views += 1
                    self.view_pose = self.track.filter.x[:3].copy()
        else:
            self.inconsistent_run += 1
            self.consistent_run = 0
            self.run_posts, self.run_distinct = frozenset(), 0
        return consistent

    def map_replaced(self) -> None:
        """The map changed: the posts of its run and its map errors were of the old one."""
        self.run_posts, self.run_distinct = frozenset(), 0
        self.forget_map_errors()

    def vet(self) -> None:
        """A search ran on a scan it explained. A lapsed one keeps its run."""
        if not self.vetted:
            self.vetted = True
            if self.lapsed:
                return
            self.consistent_run = 0
            self.most_posts = 0
            self.run_posts, self.run_distinct = frozenset(), 0
            self.views = 0
            self.view_pose = None

    def __repr__(self) -> str:
        x, y, th = self.pose.tolist()
        return (f'Hypothesis({self.id}, ({x:.3f}, {y:.3f}, {th:.3f}), vetted={self.vetted}, '
                f'confirmed={self.confirmed})')


class HypothesisBank:
    """The hypotheses, the timeline of the inputs they are fed, and their comparison."""

    def __init__(self, ekf_config: EkfConfig, posts, scanner: ScannerModel,
                 scoring: ScoringConfig, config: BankConfig = BankConfig(),
                 window_scans: int = 10):
        if not isinstance(ekf_config, EkfConfig):
            raise ConfigError(f'ekf_config must be an EkfConfig, got {type(ekf_config).__name__}')
        if not isinstance(config, BankConfig):
            raise ConfigError(f'config must be a BankConfig, got {type(config).__name__}')
        self.ekf_config, self.config = ekf_config, config
        self.window_scans = int(window_scans)   # scans of each hypothesis' NIS window
        self.scanner, self.scoring = scanner, scoring
        self.posts = None
        self._near = None            # per post, the posts within the distinct limit
        self._visibility = None
        self._mean_visible = 0.0
        # (Visibility, mean_visible) by scanner model, for the current map: the learned window
        # moves back and forth between a few models (a quantile on a step's edge).
        self._models: dict = {}
        self._average: Optional[AverageView] = None    # the arena's grid of poses, per map
        self.count_missed = True
        # Posts expected in view and seen by the tracked pose (the learned detection rate);
        # the detections it refused over its scans (the learned clutter).
        self.expected_posts = self.seen_posts = 0
        self.clutter_detections = self.clutter_scans = 0
        self._configured_scoring = scoring
        self._configured_scanner = scanner
        self.clutter_rate = scoring.false_detections_per_scan   # learned, per scan
        self._configured_volume = scanner.visible_range_max * scanner.field_of_view
        self._rates = (ekf_config.detection_probability, ekf_config.clutter_density)
        self.hypotheses: list = []
        self._next_id = 0
        if posts is not None:
            self.set_map(posts)
        # The inputs, once, for every hypothesis (and to start a new one at a scan's stamp).
        self.timeline = Timeline(ekf_config)
        self._R_config = ekf_config.measurement_covariance
        self._noise_std = (ekf_config.range_std, ekf_config.bearing_std)
        # The odometry scales a new hypothesis starts with: those of the last confirmed one
        # (a property of the robot, not of its pose), else the filter's prior.
        dim = ekf_config.state_dimension
        self._scale_state = np.ones(dim - 3)
        self._scale_covariance = ekf_config.initial_covariance[3:, 3:].copy()
        self._scale_source: Optional[Hypothesis] = None
        self._noise = None        # the learned factor on Q of the last source that left

    def __len__(self) -> int:
        return len(self.hypotheses)

    def set_map(self, posts) -> None:
        """Replace the posts ((N, 2) in map [m], validated by the caller) of the bank and of
        every hypothesis' filter."""
        self.posts = np.asarray(posts, dtype=float)
        self._models = {}
        self._near = None
        self._build_visibility()
        for h in self.hypotheses:
            h.track.filter.set_posts(self.posts)
            h.map_replaced()

    def set_scanner(self, scanner: ScannerModel, count_missed: bool = True) -> None:
        """Another sensor model (SensorExtent's learned window); count_missed False: no post
        is held against a hypothesis as missed (the sensor's extent is not known yet)."""
        self.scanner, self.count_missed = scanner, count_missed
        self._build_visibility()
        self._update_sensor_rates()

    def _build_visibility(self) -> None:
        if self.posts is None:
            return
        model = self._models.get(self.scanner)
        if model is None:
            visibility = Visibility(self.scanner, self.posts)
            if self._average is None or not self._average.fits(self.scanner, self.posts):
                # Windows are the configured one cut down: its reach bounds theirs.
                self._average = AverageView(visibility, self.posts,
                                            self._configured_scanner.visible_range_max)
            model = self._models[self.scanner] = (visibility, self._average.mean(visibility))
            while len(self._models) > MODELS_KEPT:
                del self._models[next(iter(self._models))]
        self._visibility, self._mean_visible = model

    def __iter__(self):
        return iter(self.hypotheses)

    # --- creation ---------------------------------------------------------------------------

    def add_known(self, pose, covariance=None) -> Hypothesis:
        """A hypothesis at a given pose (x, y, theta) in map at the first odometry: the
        known start pose of a non-global initialization. Vetted and confirmed."""
        filter_ = LandmarkEkf(self.ekf_config, pose, covariance, posts=self.posts)
        filter_.set_sensor_rates(*self._rates)
        track = Track(self.ekf_config, filter_)
        hypothesis = Hypothesis(self._take_id(), track, self.config, vetted=True,
                                confirmed=True, window_scans=self.window_scans)
        self.hypotheses.append(hypothesis)
        return hypothesis

    def clear(self) -> None:
        """Forget every hypothesis and the scans waiting for odometry (the inputs applied
        and the learnt scales stay)."""
        self._forget(list(self.hypotheses))
        self.hypotheses = []
        self.timeline.pending = []

    def anchor_at_newest(self, hypothesis: Hypothesis) -> None:
        """Anchor a hypothesis whose filter has seen no odometry at the newest buffered
        odometry message (its pose is then the pose at that stamp)."""
        found = self.timeline.odometry_at_or_before(math.inf)
        if found is not None and not hypothesis.track.initialized:
            self.timeline.start_track(hypothesis.track, found[0])

    def spawn(self, candidate: Candidate, stamp: float) -> Optional[Hypothesis]:
        """A new (vetted, unconfirmed) hypothesis at a search candidate's pose at the scan
        stamp [s]; its first score is the candidate's. None when no odometry covers the stamp."""
        track = self._track_at(candidate, stamp)
        if track is None:
            return None
        hypothesis = Hypothesis(self._take_id(), track, self.config, vetted=True,
                                window_scans=self.window_scans)
        hypothesis.born_from(candidate, self.distinct_posts(
            [int(j) for j in candidate.pairing if j >= 0]))
        self.hypotheses.append(hypothesis)
        return hypothesis

    def relocate(self, hypothesis: Hypothesis, candidate: Candidate, stamp: float) -> bool:
        """Restart an existing hypothesis at a candidate within merge distance of it (the
        same hypothesis, nudged: a small push); its standing and history are kept, the
        scan's score becomes the candidate's."""
        track = self._track_at(candidate, stamp, hypothesis)
        if track is None:
            return False
        hypothesis.moved_to(track, candidate)
        return True

    def _take_id(self) -> int:
        self._next_id += 1
        return self._next_id

    def _track_at(self, candidate: Candidate, stamp: float,
                  source: Optional[Hypothesis] = None) -> Optional[Track]:
        """A track whose pose at stamp is the candidate's: anchored at the last odometry at
        or before the stamp (the pose carried back over the gap with the odometry twist, as
        the filter extrapolates) and advanced over the later odometry."""
        found = self.timeline.odometry_at_or_before(stamp)
        if found is None:
            return None
        index, anchor = found
        if source is None:
            source = self._scale_source
        if source is not None and source.track.filter.dim > 3:
            scales = source.track.filter.x[3:].copy()
            scale_cov = source.track.filter.P[3:, 3:].copy()
        else:
            scales, scale_cov = self._scale_state, self._scale_covariance
        gap = stamp - anchor.stamp
        pose = np.asarray(candidate.pose, dtype=float)
        if gap > 0.0:
            step = np.asarray(anchor.twist, dtype=float) * gap
            if scales.size:
                step = step * scales
            pose = compose(pose, inverse(step))
        dim = self.ekf_config.state_dimension
        x = np.concatenate((pose, scales)) if dim > 3 else pose
        P = np.zeros((dim, dim))
        P[:3, :3] = candidate.covariance + np.diag(self.config.birth_covariance_floor)
        if dim > 3:
            P[3:, 3:] = scale_cov
        P = 0.5 * (P + P.T)
        try:
            filter_ = LandmarkEkf(self.ekf_config, x, P, posts=self.posts)
        except ConfigError:
            return None
        # The learned factor on Q is the robot's, like its scales.
        noise = source.track.filter.noise if source is not None else self._noise
        if noise is not None:
            filter_.noise.copy_from(noise)
        filter_.set_sensor_rates(*self._rates)
        track = Track(self.ekf_config, filter_)
        self.timeline.start_track(track, index)
        return track

    def remember_scales(self, hypothesis: Hypothesis) -> None:
        """New hypotheses take this (confirmed) hypothesis' odometry scales: read when one
        is born, copied when it leaves the bank."""
        self._scale_source = hypothesis

    def _forget(self, removed: list) -> None:
        source = self._scale_source
        if source is not None and source in removed:
            filt = source.track.filter
            if filt.dim > 3:
                self._scale_state = filt.x[3:].copy()
                self._scale_covariance = filt.P[3:, 3:].copy()
            self._noise = filt.noise
            self._scale_source = None

    # --- inputs -----------------------------------------------------------------------------

    @property
    def tracks(self) -> list:
        return [h.track for h in self.hypotheses]

    def on_odometry(self, stamp, pose, twist) -> StepResult:
        """Odometry at header stamp [s] (pose in odom, twist in base_link) into the timeline,
        applied to every hypothesis."""
        t = _finite_stamp(stamp)
        pose_array, twist_array = _finite_vector(pose, 3), _finite_vector(twist, 3)
        if t is None or pose_array is None or twist_array is None:
            return StepResult(False, 'odometry stamp, pose and twist must be finite '
                                     '(3 numbers each)')
        accepted, reason, late = self.timeline.add_odometry(t, pose_array, twist_array,
                                                            self.tracks)
        return StepResult(accepted, reason, late=late)

    @property
    def newest_odometry_stamp(self) -> Optional[float]:
        timeline = self.timeline
        return timeline.newest_odometry if timeline.started else None

    def on_scan(self, stamp, detections, covariances=None) -> StepResult:
        """A scan (detections (M, 2), covariances (M, 2, 2) or None, checked by the caller)
        into the timeline; applied to every hypothesis (and each one's ``last`` outcome set)
        unless it waits for odometry (``pending``: ``release`` applies it)."""
        timeline = self.timeline
        if not timeline.started:
            return self._refused('no odometry yet: the scan has no pose to be applied at')
        t = float(stamp)
        late = False
        if self.ekf_config.scan_timing == 'arrival':
            latest = timeline.latest_stamp      # the seed: applied to the latest state
            late, t = t < latest, latest
        priors = self._priors()
        if len(detections) == 0:
            # Nothing to apply (not worth a rewind), but a scan all the same: posts in view
            # that nobody detected are evidence.
            self._after_scan(detections, covariances, priors, empty=True)
            return StepResult(True, late=late)
        accepted, reason, replayed, pending = timeline.add_scan(t, detections, covariances,
                                                                self.tracks)
        if not accepted:
            return self._refused(reason)
        if not pending:
            self._after_scan(detections, covariances, priors)
        return StepResult(True, late=late or replayed, pending=pending)

    def release(self):
        """Apply the oldest scan that was waiting for odometry and the odometry now covers;
        returns it (its stamp, detections, covariances)."""
        priors = self._priors()
        event = self.timeline.release(self.tracks)
        self._after_scan(event.detections, event.covariances, priors)
        return event

    def _priors(self) -> dict:
        """Each hypothesis' state before a scan: the filter replaces x and P by new arrays
        when it predicts or updates, so these references stay the prior."""
        for h in self.hypotheses:
            h.track.last_updates, h.track.last_densities = (), None
        return {h: (h.track.filter.x, h.track.filter.P) for h in self.hypotheses}

    def _refused(self, reason: str) -> StepResult:
        for h in self.hypotheses:
            h.missed_scan()
        return StepResult(False, reason)

    def _after_scan(self, detections, covariances, priors: dict, empty: bool = False) -> None:
        """Each hypothesis' outcome of the scan just applied (``last``), its evidence, window
        and standing, and what a tracked one learns of the map's errors."""
        config = self.config
        use_detector_R = (covariances is not None
                          and self.ekf_config.measurement_noise == 'detector')
        for h in self.hypotheses:
            track = h.track
            filt = track.filter
            if not track.initialized or not (empty or track.took):
                h.missed_scan()
                continue
            h.start_scan()
            updates = track.last_updates
            densities = track.last_densities
            if updates and all(u.status == INVALID for u in updates):
                # Nothing usable in the scan (every detection NaN or out of range): no
                # evidence for or against the pose, so it neither refutes nor confirms it.
                h.take_scan(ScanOutcome(len(updates), 0, 0, 0, 0, 0.0, True, updates), 0.0,
                            config.inconsistency_log_ratio, None, False)
                continue
            accepted, ambiguous, rejected, nis = [], [], 0, 0.0
            for u in updates:
                status = u.status
                if status == ACCEPTED:
                    accepted.append(u.post)
                    nis += u.nis
                elif status == REJECTED:
                    rejected += 1
                elif status == AMBIGUOUS_POST and u.post >= 0:
                    ambiguous.append(u.post)
            missed_posts, seen_in_view = [], 0
            if self._visibility is not None and self.count_missed:
                missed_posts, seen_in_view = self._visibility.unseen(
                    filt.x, accepted + ambiguous, filt.P, config.visibility_sigmas,
                    self._noise_std)
            missed = len(missed_posts)
            # A tracked pose: the discrepancies it learned are no new evidence against it.
            tracked = config.map_errors_kept > 0 and (h.confirmed or h.lapsed)
            excused, excused_missed, refused_places = (), 0, {}
            if tracked and (missed or rejected):
                refused_places = self._refused_places(filt.x, filt.P, detections, updates)
                excused = tuple(i for i, (x, y, radius) in refused_places.items()
                                if h.knows_unmapped(x, y, radius))
                excused_missed = sum(1 for j in missed_posts if h.knows_absent(j))
            # Posts over the run count only while it is alone in the bank (a survivor must see
            # them itself after its rivals went, not inherit what it saw among them), and only
            # from scans it explains whole (no detection refused: a wrong pose that matches a
            # pair of landmarks and refuses the rest must not add them up).
            run_posts = frozenset()
            if (h.vetted or h.lapsed) and len(self.hypotheses) == 1:
                run_posts = h.run_posts
                if rejected == 0 and not run_posts.issuperset(accepted):
                    run_posts = run_posts | frozenset(accepted)
            run_distinct = (h.run_distinct if run_posts == h.run_posts
                            else self.distinct_posts(run_posts))
            outcome = ScanOutcome(len(updates), len(accepted), rejected, len(ambiguous), missed,
                                  float(nis), True, updates, self.distinct_posts(accepted))
            if use_detector_R:
                rows = [i for i, u in enumerate(updates) if u.status == ACCEPTED]
                R = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)[rows]
            else:
                R = None      # the configured R for every detection (built if scored)
            prior_x, prior_P = priors[h]
            consistent = h.take_scan(outcome,
                                     self._evidence(densities, updates, missed - excused_missed,
                                                    excused),
                                     config.inconsistency_log_ratio,
                                     _Pending(prior_x, prior_P, accepted, R, outcome, densities),
                                     self._new_view(h, filt.x), (run_posts, run_distinct))
            if tracked:
                # Support: a consistent scan whose matches outnumber its discrepancies, from
                # two distinct posts at least (one post fixes the pose no better than the
                # discrepancy contradicts it).
                supported = (consistent and outcome.distinct >= 2
                             and len(accepted) > rejected + missed)
                h.learn_map_errors(supported, missed_posts, refused_places.values(), accepted)
            if consistent and h.confirmed and len(self.hypotheses) == 1 and self.count_missed:
                self._learn_sensor(seen_in_view, missed, rejected)

    def _refused_places(self, x, P, detections, updates) -> dict:
        """{detection: (x, y, radius)} of the refused detections: where each lies in map from
        pose x, and map_error_sigmas std of that place (P's position block, the sensor's
        range and bearing noise)."""
        rows = [i for i, u in enumerate(updates) if u.status == REJECTED]
        if not rows:
            return {}
        px, py, th = x[:3].tolist()
        position_var = max(P.item(0, 0) + P.item(1, 1), 0.0)
        range_std, bearing_std = self._noise_std
        sigmas = self.config.map_error_sigmas
        z = np.asarray(detections, dtype=float).reshape(-1, 2)
        out = {}
        for i in rows:
            r, b = z[i].tolist()
            spread = math.sqrt(position_var + range_std ** 2 + (r * bearing_std) ** 2)
            out[i] = (px + r * math.cos(th + b), py + r * math.sin(th + b), sigmas * spread)
        return out

    def _learn_sensor(self, seen: int, missed: int, refused: int) -> None:
        """Count a tracked scan's expected posts and the detections it refused; the scoring's
        detection probability and ``clutter_rate`` (the association's only) follow the
        learned rates (BankConfig's detection_prior_posts, clutter_prior_scans) in steps of
        0.01 and 0.001, and the filters' association with them (``_update_sensor_rates``)."""
        config, scoring = self.config, self.scoring
        rate, clutter = scoring.detection_probability, self.clutter_rate
        prior = config.detection_prior_posts
        if prior > 0.0 and seen + missed > 0:
            self.seen_posts += seen
            self.expected_posts += seen + missed
            configured = self._configured_scoring.detection_probability
            rate = (self.seen_posts + prior * configured) / (self.expected_posts + prior)
            rate = min(configured, max(0.01, round(rate, 2)))
        prior = config.clutter_prior_scans
        if prior > 0.0:
            self.clutter_detections += refused
            self.clutter_scans += 1
            configured = self._configured_scoring.false_detections_per_scan
            clutter = (self.clutter_detections + prior * configured) / (self.clutter_scans
                                                                        + prior)
            clutter = max(configured, round(clutter, 3))
        if rate != scoring.detection_probability:
            self.scoring = dataclasses.replace(scoring, detection_probability=rate)
        if (rate, clutter) != (scoring.detection_probability, self.clutter_rate):
            self.clutter_rate = clutter
            self._update_sensor_rates()

    def _update_sensor_rates(self) -> None:
        """The filters' association model from the learned detection probability, clutter
        and sensor window: each moves the configured EKF values by the learned ratio (the
        clutter density by the ratio of clutter per scan and the inverse ratio of the
        window's range x bearing), so nothing changes until something is learned."""
        ekf, scoring, configured = self.ekf_config, self.scoring, self._configured_scoring
        volume = self.scanner.visible_range_max * self.scanner.field_of_view
        p_d = min(ekf.detection_probability,
                  ekf.detection_probability * scoring.detection_probability
                  / configured.detection_probability)
        lam = ekf.clutter_density * (self.clutter_rate / configured.false_detections_per_scan)
        if volume > 0.0 and self._configured_volume > 0.0:
            lam *= self._configured_volume / volume
        rates = (p_d, lam)
        if rates != self._rates:
            self._rates = rates
            for h in self.hypotheses:
                h.track.filter.set_sensor_rates(p_d, lam)

    def _evidence(self, densities, updates, missed: int, excused=()) -> float:
        """The scan's log-likelihood ratio under the hypothesis against "it is wrong" (the
        module doc). densities: {detection: density under the prior} from the joint
        association; without them (another association) an accepted detection counts with
        the density of a perfect fit at the configured R, a rejected one as clutter."""
        scanner, scoring = self.scanner, self.scoring
        volume = scanner.visible_range_max * scanner.field_of_view
        lam = scoring.clutter_density(scanner)
        p_d = scoring.detection_probability
        valid = [i for i, u in enumerate(updates) if u.status != INVALID and i not in excused]
        if densities is None:
            R = self._R_config
            perfect = p_d / (2.0 * math.pi * math.sqrt(R[0, 0] * R[1, 1]))
            densities = {i: (perfect * math.exp(-0.5 * updates[i].nis)
                             if updates[i].status == ACCEPTED else 0.0) for i in valid}
        # "Wrong": detections of the map's posts from wherever the robot really is, as many
        # as from an average pose of the arena, spread over the window, plus the clutter.
        expected = p_d * self._mean_visible
        wrong = lam + expected / volume
        total = expected + sum(math.log((densities.get(i, 0.0) + lam) / wrong) for i in valid)
        return total + missed * math.log1p(-p_d)

    def distinct_posts(self, posts) -> int:
        """How many of the posts (map indices) count towards confirmation: greedily, in
        index order, a post farther than distinct_post_sigmas range sigmas from every post
        already counted."""
        if len(posts) < 2:
            return len(posts)
        near = self._near_posts()
        if near is None:
            return len(set(posts))
        kept: set = set()
        for j in sorted(set(posts)):
            if kept.isdisjoint(near[j]):
                kept.add(j)
        return len(kept)

    def _near_posts(self) -> Optional[list]:
        """Per post of the map, the other posts within distinct_post_sigmas range sigmas of
        it (computed once per map); None when every post counts."""
        limit = self.config.distinct_post_sigmas * self.ekf_config.range_std
        if limit <= 0.0 or self.posts is None:
            return None
        if self._near is None:
            points = self.posts.tolist()
            self._near = [{k for k, (qx, qy) in enumerate(points)
                           if k != j and not math.hypot(px - qx, py - qy) > limit}
                          for j, (px, py) in enumerate(points)]
        return self._near

    def _new_view(self, h: Hypothesis, x) -> bool:
        """The hypothesis' pose moved far enough since its last counted view for this scan
        to test it from another viewpoint."""
        if h.view_pose is None:
            return True
        cfg = self.config
        (x0, y0, th0), (x1, y1, th1) = h.view_pose[:3].tolist(), x[:3].tolist()
        dx, dy = x1 - x0, y1 - y0
        dth = abs(math.remainder(th1 - th0, 2.0 * math.pi))
        return math.hypot(dx, dy) >= cfg.view_distance or dth >= cfg.view_angle

    # --- scores and pruning -----------------------------------------------------------------

    def score(self, pending: _Pending) -> float:
        """The scan's log-likelihood under the hypothesis against "every detection is
        clutter". With joint association, its marginal over the associations: each valid
        detection log((d_k + lambda) / lambda), d_k its density under the prior (every post
        in its gate, weighed as the association weighs them), and log(1 - P_D) per post it
        should see that nobody detected; a detection that two close posts could explain
        counts as what it is, a detection of one of them, not as clutter. Otherwise the
        accepted detections' joint Gaussian (scan_log_likelihood)."""
        o = pending.outcome
        if pending.densities is not None:
            scoring = self.scoring
            lam = scoring.clutter_density(self.scanner)
            total = sum(math.log1p(d / lam) for d in pending.densities.values())
            return total + o.missed * math.log1p(-scoring.detection_probability)
        R = pending.R
        if R is None:
            R = np.broadcast_to(self._R_config, (len(pending.posts), 2, 2))
        log_det = joint_innovation_log_det(pending.x[:3], pending.P[:3, :3],
                                           self.posts[pending.posts], R)
        return scan_log_likelihood(o.accepted, o.nis, log_det, o.missed, self.scoring,
                                   self.scanner)

    def finish_scan(self) -> None:
        """Turn the scan's pending outcomes into scores, if there is anything to compare."""
        if len(self.hypotheses) < 2:
            for h in self.hypotheses:
                h.scores.clear()      # alone: nothing to compare with, nothing to keep
                h.pending = None
            return
        for h in self.hypotheses:
            if h.pending is not None:
                h.scores.append(self.score(h.pending))
                h.pending = None

    def score_differences(self) -> np.ndarray:
        """D[i, j] = sum over the scans both lived through of (l_i - l_j), plus their prior
        log-odds (prior_log_i - prior_log_j)."""
        k = len(self.hypotheses)
        lengths = np.array([len(h.scores) for h in self.hypotheses])
        width = int(lengths.max()) if k else 0
        # tail[i, n]: sum of hypothesis i's last n scores.
        tail = np.zeros((k, width + 1))
        for i, h in enumerate(self.hypotheses):
            if h.scores:
                tail[i, 1:len(h.scores) + 1] = np.cumsum(np.array(h.scores)[::-1])
                tail[i, len(h.scores) + 1:] = tail[i, len(h.scores)]
        common = np.minimum(lengths[:, None], lengths[None, :])
        rows, columns = np.arange(k)[:, None], np.arange(k)[None, :]
        D = tail[rows, common] - tail[columns, common]
        prior = np.array([h.prior_log for h in self.hypotheses])
        return D + (prior[:, None] - prior[None, :])

    def prune(self) -> list:
        """Remove dominated hypotheses, then merge duplicates, then keep the best capacity.
        Returns the removed ones."""
        removed = []
        if len(self.hypotheses) >= 2:
            D = self.score_differences()
            dominated = (D > self.scoring.ambiguity_log_ratio).any(axis=0)
            removed += [h for h, gone in zip(self.hypotheses, dominated) if gone]
            self.hypotheses = [h for h, gone in zip(self.hypotheses, dominated) if not gone]
        if len(self.hypotheses) >= 2:
            removed += self._merge()
        if len(self.hypotheses) > self.config.capacity:
            D = self.score_differences()
            worst_margin = D.min(axis=1)      # how each fares against its strongest rival
            order = np.argsort(-worst_margin, kind='stable')
            keep = set(order[:self.config.capacity].tolist())
            removed += [h for i, h in enumerate(self.hypotheses) if i not in keep]
            self.hypotheses = [h for i, h in enumerate(self.hypotheses) if i in keep]
        if removed:
            self._forget(removed)
        return removed

    def _merge(self) -> list:
        """Hypotheses that converged onto one pose: the better (then the older) stays."""
        D = self.score_differences()
        cfg = self.config
        gone = set()
        k = len(self.hypotheses)
        poses = [h.pose for h in self.hypotheses]
        for i in range(k):
            for j in range(i + 1, k):
                if i in gone or j in gone:
                    continue
                if same_pose(poses[i], poses[j], cfg.merge_distance, cfg.merge_angle):
                    gone.add(j if D[i, j] >= 0.0 else i)
        removed = [h for i, h in enumerate(self.hypotheses) if i in gone]
        self.hypotheses = [h for i, h in enumerate(self.hypotheses) if i not in gone]
        return removed

    def best(self) -> Optional[Hypothesis]:
        """The hypothesis that fares best against its strongest rival (None if none)."""
        if not self.hypotheses:
            return None
        if len(self.hypotheses) == 1:
            return self.hypotheses[0]
        D = self.score_differences()
        return self.hypotheses[int(np.argmax(D.min(axis=1)))]

    def find_same(self, pose) -> Optional[Hypothesis]:
        """The hypothesis within merge distance of pose, if any."""
        cfg = self.config
        for h in self.hypotheses:
            if same_pose(h.pose, pose, cfg.merge_distance, cfg.merge_angle):
                return h
        return None


def position_std(P) -> float:
    """Largest standard deviation [m] of the position block of a pose covariance."""
    a, b, d = P.item(0, 0), P.item(0, 1), P.item(1, 1)     # Python floats: no numpy scalars
    half_trace = 0.5 * (a + d)
    return math.sqrt(max(half_trace + math.sqrt(max(0.25 * (a - d) ** 2 + b * b, 0.0)), 0.0))
