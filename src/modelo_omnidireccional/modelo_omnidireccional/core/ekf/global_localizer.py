"""Localization with global initialization and relocalization, and its status.

``GlobalLocalizer`` takes the EKF node's inputs (stamped odometry, stamped scans of
detections) like ``EkfLocalizer``, but needs no initial pose: it finds the pose from the
scans alone (search.GlobalSearch), keeps every pose that fits about equally
well as a hypothesis (hypotheses.HypothesisBank) until motion and new scans separate them,
and says how far its output can be trusted: the status (status.py, where each decision is
written once).

When the search runs (one scan each time; its cost is the search's):
- no hypothesis yet (or none left);
- no hypothesis is consistent with the scan (a kidnapping: the tracked filter rejects most
  detections or misses most posts it expects); the candidates that explain the scan become
  new hypotheses (a candidate within merge distance of an existing hypothesis restarts that
  one instead, which recovers small pushes at once), and the old ones are pruned as soon
  as the new ones predict the scans decisively better;
- a hypothesis that is not vetted (it came back after being lost, e.g. through the EKF's
  covariance-widening re-acquisition) explains the scan: the search adds its rivals, so it
  cannot be confirmed alone on a view that fits several poses.
While one confirmed hypothesis tracks, no search runs: the cost per scan is the EKF's plus
the bookkeeping of the status.

Diagnostics of the published (else the best) hypothesis over the last window_scans scans:
the windowed NIS (sum of the accepted updates' NIS, against chi2.ppf(window_nis_probability,
2 x accepted updates)) and the fraction of detections left unassociated.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import numpy as np

from ..errors import ConfigError
from ..metrics import chi2_ppf, chi2_ppf_wilson_hilferty
from .config import EkfConfig
from .search import (GlobalSearch, ScannerModel, ScoringConfig, SearchConfig,
                            SearchResult, SensorExtent)
from . import status as decide
from .hypotheses import BankConfig, Hypothesis, HypothesisBank, position_std
from .status import (AMBIGUOUS, DEGRADED, INITIALIZING, LOCALIZED, LOST,  # noqa: F401
                     PUBLISHED_STATUSES, STATUSES, StatusLimits)
from .timeline import StepResult

INITIALIZATIONS = ('global', 'known')
SEARCH_LOG_LENGTH = 10000   # searches remembered for the bench and the experiments
# chi2 quantiles of the windowed NIS by (probability, dof), shared by every localizer: a new
# one (a restart, each trial of an experiment) would otherwise pay ~30 quantiles again.
_NIS_BOUNDS: dict = {}


class SearchLog:
    """(scan stamp, wall [s], CPU [s]) of the latest `length` searches, in an array allocated
    once: a node that searches on every scan (LOST for hours) holds what it held at its start."""

    def __init__(self, length: int):
        self._rows = np.zeros((int(length), 3))
        self._count = 0

    def append(self, row) -> None:
        self._rows[self._count % len(self._rows)] = row
        self._count += 1

    def __len__(self) -> int:
        return min(self._count, len(self._rows))

    def array(self) -> np.ndarray:
        """The rows kept, oldest first (a copy)."""
        n, k = len(self._rows), self._count
        if k <= n:
            return self._rows[:k].copy()
        start = k % n
        return np.concatenate((self._rows[start:], self._rows[:start]))


@dataclass(frozen=True)
class GlobalLocalizerConfig:
    """Parameters of GlobalLocalizer; the search's, the scanner's, the scoring's and the
    bank's in their own classes (units in the comments)."""

    search: SearchConfig = field(default_factory=SearchConfig)
    scanner: ScannerModel = field(default_factory=ScannerModel)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    bank: BankConfig = field(default_factory=BankConfig)
    # 'global': start with no hypothesis (pose from the scans); 'known': start with one at
    # the initial pose given to the localizer, confirmed (the EkfLocalizer's behaviour).
    initialization: str = 'global'
    confirm_scans: int = 3              # consecutive consistent scans before publishing [-]
    min_posts_to_confirm: int = 3       # posts matched in one scan, at least once [-],
    # or posts matched from this many viewpoints (hypotheses.BankConfig.view_distance /
    # view_angle apart) while the robot moves, one or two landmarks at a time [-]; 0: off
    # (the default). Off because it is not yet safe: with the course LiDAR and a post moved
    # 0.3 m, 3 (or 10) viewpoints confirmed a wrong relocalized pose in 3 of 10 wanders,
    # where three posts in one scan never did; a sensor that never sees three landmarks at
    # once needs it to confirm a pose from the scans alone.
    confirm_views: int = 0
    # Or this many distinct posts matched over a consistent run while the hypothesis is
    # alone, from the scans it explains whole (one or two a scan while the robot moves: a
    # forward sensor that rarely sees three at once). More than min_posts_to_confirm: among
    # six irregular posts a wrong pose matched three, one or two at a time, over 7 s of a
    # camera's slow turn (2 of 30 global starts confirmed 2.5-5.7 m off). 0: off [-].
    run_posts_to_confirm: int = 4
    # A confirmed pose refuted for a moment while alone (lost_after_scans inconsistent scans:
    # a slip burst, a moved post) is confirmed again after confirm_scans consistent scans that
    # matched this many distinct posts, one or two a scan, without a search or three in one
    # scan (status.py: the lapse). 0: off, confirmed again only as a new pose [-].
    reconfirm_posts: int = 2
    lost_after_scans: int = 3           # consecutive inconsistent scans: confirmation lost [-]
    window_scans: int = 10              # N of the windowed NIS and unassociated fraction
    window_nis_probability: float = 0.99    # upper bound of the windowed NIS [-]
    # Fewer accepted detections over the last window_scans scans: DEGRADED [-] (over the
    # window, not per scan: a sensor that sees one landmark in a few scans does not flap
    # between LOCALIZED and DEGRADED at its scan rate)
    degraded_min_posts: int = 2
    # DEGRADED beyond this many times the sensor's noise: the largest position std against
    # the EKF's range_std, the yaw std against its bearing_std (the course LiDAR's 5 mm and
    # 2 mrad: 5 cm and 0.05 rad) [-].
    degraded_position_sigmas: float = 10.0
    degraded_yaw_sigmas: float = 25.0
    # LOST when the largest position std exceeds this [m]; 0: never on the covariance alone
    # (a long stretch without landmarks makes the estimate uncertain, DEGRADED, not LOST:
    # only the scans' evidence against the pose makes it LOST).
    lost_position_std: float = 0.0
    # Detections seen before the sensor's extent learned from them (SensorExtent) is trusted
    # for negative information; until then no post counts as missed against a tracked pose
    # and the search uses the configured scanner model. 0: the configured model from the
    # start, never learned [-].
    extent_detections: int = 20
    # A tracked pose whose prior at a scan is wider than the DEGRADED limits (after a stretch
    # without landmarks) can match the scan's detections to the wrong landmarks, each fit
    # well inside its wide gate, and the update then collapses the covariance on the wrong
    # pose. On such a scan (two or more detections) the search runs too, and its candidates
    # that the prior allows (inside its wide_prior_probability region, chi^2 with 3 DoF)
    # join the bank as rivals: the scans that follow decide, AMBIGUOUS meanwhile. A candidate
    # on the tracked pose is the same hypothesis. Only a confirmed pose's prior keeps the
    # candidates to its region; while none is confirmed every candidate joins. 0: off [-].
    wide_prior_probability: float = 0.999
    # The prior probability that the robot jumped away from a confirmed, tracked pose between
    # two scans (carried, or its odometry failed): a search candidate outside every such
    # pose's prior region (chi^2 with 3 DoF at 0.999) starts with this as its prior odds
    # against them, in the bank's comparisons. A one-scan refutation of a tracked pose (a
    # slip burst pushing both of a sparse map's detections out of their gates) then no longer
    # leaves it AMBIGUOUS against the mirror pose that explains a pair of landmarks as well
    # (the same pair, swapped), which the odometry gives no reason to believe; a kidnap
    # still switches within a scan or two, its old pose losing tens a scan. 0: off [-].
    jump_probability: float = 1e-6

    def __post_init__(self):
        for name, kind in (('search', SearchConfig), ('scanner', ScannerModel),
                           ('scoring', ScoringConfig), ('bank', BankConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError(f'{name} must be a {kind.__name__}, '
                                  f'got {type(getattr(self, name)).__name__}')
        if self.initialization not in INITIALIZATIONS:
            raise ConfigError(f'initialization must be one of {INITIALIZATIONS}, '
                              f'got {self.initialization!r}')
        for name, lowest in (('confirm_scans', 1), ('min_posts_to_confirm', 2),
                             ('confirm_views', 0), ('run_posts_to_confirm', 0),
                             ('reconfirm_posts', 0),
                             ('lost_after_scans', 1), ('window_scans', 1),
                             ('degraded_min_posts', 0), ('extent_detections', 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) \
                    or value < lowest:
                raise ConfigError(f'{name} must be a whole number >= {lowest}, got {value!r}')
            object.__setattr__(self, name, int(value))
        if not 0.0 <= self.wide_prior_probability < 1.0:
            raise ConfigError('wide_prior_probability must be in [0, 1), '
                              f'got {self.wide_prior_probability!r}')
        if isinstance(self.jump_probability, bool) or not (
                isinstance(self.jump_probability, (int, float))
                and 0.0 <= self.jump_probability < 1.0):
            raise ConfigError(f'jump_probability must be in [0, 1), '
                              f'got {self.jump_probability!r}')
        if not 0.0 < self.window_nis_probability < 1.0:
            raise ConfigError('window_nis_probability must be in (0, 1), '
                              f'got {self.window_nis_probability!r}')
        for name in ('degraded_position_sigmas', 'degraded_yaw_sigmas', 'lost_position_std'):
            value = getattr(self, name)
            zero_ok = name == 'lost_position_std'
            if not (isinstance(value, (int, float)) and math.isfinite(value)
                    and (value > 0 or (zero_ok and value == 0))):
                raise ConfigError(f'{name} must be finite and > 0{" (or 0)" if zero_ok else ""}'
                                  f', got {value!r}')
            object.__setattr__(self, name, float(value))


# A candidate inside this region (chi^2, 3 DoF) of a confirmed pose's prior is no jump.
JUMP_REGION_PROBABILITY = 0.999


class LocalizationReport(NamedTuple):
    """The outcome of one scan (also what the status topic would carry)."""
    accepted: bool              # the scan was taken (False: refused or dropped, see reason)
    reason: str
    status: str
    published: bool             # status is LOCALIZED or DEGRADED
    pose: Optional[np.ndarray]  # published pose (x, y, theta) in map, else None (its
    # covariance: the localizer's `covariance`, computed when asked: the published one is
    # the invariant error's second moment, about 50 us, which a scan's report does not need)
    hypotheses: int
    window_nis: float           # sum of NIS over the window [-]
    window_dof: int             # 2 x accepted updates in the window
    window_nis_bound: float     # chi2.ppf(window_nis_probability, window_dof); inf if dof 0
    unassociated_fraction: float  # detections not associated over the window [-]
    searched: bool              # the global search ran on this scan
    search_seconds: float       # its wall time [s] (0 if it did not run)
    search_cpu_seconds: float   # its CPU time (the process's) [s]: the cost without preemption
    candidates: int             # poses it returned
    updates: tuple = ()         # the EKF's UpdateResults of the reported hypothesis
    late: bool = False
    pending: bool = False       # stamped after the newest odometry: applied when it comes
    stamp: float = math.nan     # the scan's stamp [s]
    dropped: bool = False       # refused for its stamp (no odometry to apply it at)


class GlobalLocalizer:
    """See the module doc. posts: (N, 2) map [m]; initial_pose (x, y, theta) in map at the
    first odometry, used only with initialization 'known'."""

    def __init__(self, config: GlobalLocalizerConfig, ekf_config: EkfConfig, posts,
                 initial_pose=None, initial_covariance=None):
        if not isinstance(config, GlobalLocalizerConfig):
            raise ConfigError(f'config must be a GlobalLocalizerConfig, '
                              f'got {type(config).__name__}')
        self.config = config
        self.ekf_config = ekf_config
        self._limits = self._status_limits()     # both configs are frozen
        self._wide_gate = (chi2_ppf(config.wide_prior_probability, 3)
                           if config.wide_prior_probability > 0.0 else 0.0)
        self._jump_gate = chi2_ppf(JUMP_REGION_PROBABILITY, 3)
        self._jump_log = (math.log(config.jump_probability) if config.jump_probability > 0.0
                          else 0.0)
        self.posts = None
        self.search: Optional[GlobalSearch] = None     # built with the map
        self.bank = HypothesisBank(ekf_config, None, config.scanner, config.scoring,
                                   config.bank, config.window_scans)
        self.extent = SensorExtent(config.scanner, config.extent_detections)
        if config.extent_detections > 0:
            self.bank.set_scanner(config.scanner, count_missed=False)
        if posts is not None:
            self.set_map(posts)
        self.applied_reports: tuple = ()     # reports of the waiting scans the last call applied
        self.ever_localized = False
        if config.initialization == 'known':
            if initial_pose is None:
                raise ConfigError("initialization 'known' needs an initial pose")
            self.bank.add_known(initial_pose, initial_covariance)
            self.ever_localized = True
        self.status = INITIALIZING if not self.ever_localized else LOCALIZED
        self.searches = 0
        # (scan stamp, wall [s], CPU [s]) of the latest SEARCH_LOG_LENGTH searches: bounded,
        # so a node that stays LOST (a search every scan) does not grow for ever.
        self.search_log = SearchLog(SEARCH_LOG_LENGTH)
        self.last_search: Optional[SearchResult] = None
        self.last_report: Optional[LocalizationReport] = None

    def set_map(self, posts) -> None:
        """Replace the map of posts ((N, 2) in map [m], validated by the caller)."""
        self.posts = np.asarray(posts, dtype=float)
        cfg = self.config
        self.search = GlobalSearch(self.posts, cfg.search, self.extent.scanner, cfg.scoring)
        self.bank.set_map(self.posts)

    def reset(self, pose, covariance=None) -> None:
        """Start again from a given pose (x, y, theta) in map, trusted (confirmed) as a known
        start is: what RViz's "2D Pose Estimate" on /initialpose asks of AMCL. The pose is
        taken at the newest odometry (at the next one before any). The scans still check it:
        a wrong pose is refuted and searched for as after a kidnapping. Raises ConfigError on
        an invalid pose or covariance."""
        self.bank.clear()
        h = self.bank.add_known(pose, covariance)
        self.bank.anchor_at_newest(h)
        self.ever_localized = True
        self.status = LOCALIZED

    def reinitialize(self) -> None:
        """Forget every hypothesis and find the pose from the next scans alone (a forced
        global search, AMCL's reinitialize_global_localization)."""
        self.bank.clear()
        self.ever_localized = False
        self.status = INITIALIZING

    @property
    def has_map(self) -> bool:
        return self.posts is not None

    @property
    def waiting_scans(self) -> int:
        """Scans stamped after the newest odometry, waiting for it (in the bank's timeline:
        the filters never apply a scan to an extrapolated pose; see timeline.py)."""
        return len(self.bank.timeline.pending)

    # --- outputs -----------------------------------------------------------------------------

    @property
    def published(self) -> bool:
        return self.status in PUBLISHED_STATUSES

    @property
    def reported(self) -> Optional[Hypothesis]:
        """The hypothesis the outputs describe: the published one, else the best."""
        return self.bank.best()

    @property
    def pose(self) -> Optional[np.ndarray]:
        """The reported hypothesis' pose (published or not; see ``published``)."""
        h = self.reported
        return None if h is None else h.pose

    @property
    def covariance(self) -> Optional[np.ndarray]:
        """The reported hypothesis' pose covariance as published (Track.covariance)."""
        h = self.reported
        return None if h is None else h.track.covariance

    @property
    def scales(self) -> np.ndarray:
        h = self.reported
        return np.ones(3) if h is None else h.track.scales

    @property
    def hypotheses(self) -> list:
        return list(self.bank)

    # --- inputs -------------------------------------------------------------------------------

    def on_odometry(self, stamp, pose, twist) -> StepResult:
        """Odometry at header stamp [s]: pose in odom, twist in base_link (EkfLocalizer's).
        Between scans the status follows the published covariance (no posts, no scans: it
        grows): DEGRADED, then LOST."""
        result = self.bank.on_odometry(stamp, pose, twist)
        reports = []
        while self.bank.timeline.ready():     # scans that waited for this odometry
            event = self.bank.release()
            reports.append(self._after_scan(event.stamp, event.detections, event.covariances))
        self.applied_reports = tuple(reports)
        if len(self.bank) == 1:
            h = self.bank.hypotheses[0]
            status = decide.between_scans(self.status, 1, position_std(h.track.filter.P),
                                          self.limits)
            if status == LOST and self.status != LOST:
                h.unconfirm()
            self.status = status
        return result

    def on_landmarks(self, stamp, detections, covariances=None) -> LocalizationReport:
        """One scan's detections (M, 2) of (range [m], bearing [rad]) in base_link at header
        stamp [s], optionally with (M, 2, 2) covariances."""
        try:
            z = np.asarray(detections, dtype=float).reshape(-1, 2)
            t = float(stamp)
        except (TypeError, ValueError):
            return self._report(False, 'detections must be (M, 2) and the stamp a number')
        if not math.isfinite(t):
            return self._report(False, f'scan stamp must be finite, got {stamp!r}')
        newest = self.bank.newest_odometry_stamp
        self.applied_reports = ()
        if newest is None:
            return self._report(False, 'no odometry yet', dropped=True)
        if self.posts is None:
            return self._report(False, 'no map of posts yet')
        if covariances is not None:
            try:
                covariances = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)
            except (TypeError, ValueError):
                return self._report(False, 'covariances must be an (M, 2, 2) array')
            if len(covariances) != len(z):
                return self._report(False, f'{len(covariances)} covariances for {len(z)} '
                                           'detections')
        if self.extent.observe(z):
            # The sensor's learned window changed: the negative information follows it.
            self.bank.set_scanner(self.extent.scanner)
            self.search.set_scanner(self.extent.scanner)
        result = self.bank.on_scan(t, z, covariances)
        if not result.accepted:
            return self._report(False, result.reason, dropped=True)
        if result.pending:
            return self._report(True, '', pending=True)
        return self._after_scan(t, z, covariances)

    def _after_scan(self, t: float, z, covariances) -> LocalizationReport:
        """The search, the bank's comparison and the status, after the bank applied a scan."""
        bank = self.bank
        late = t < bank.newest_odometry_stamp - 1e-9
        scored = [h for h in bank if h.last is not None]
        need_search = len(z) >= 2 and (
            len(bank) == 0
            or (scored and not any(h.last.consistent for h in scored))
            or any(h.last.consistent and not h.vetted for h in scored))
        # Only the wide prior of a tracked pose asks: the candidates must lie inside it.
        wide = [] if need_search or len(z) < 2 else self._wide_priors(scored)
        searched, seconds, cpu, found = False, 0.0, 0.0, 0
        if need_search or wide:
            searched = True
            started, started_cpu = time.perf_counter(), time.process_time()
            # The search's detection noise is the sensor's: the EKF's R, unless the
            # detections come with their own covariances.
            R = covariances if covariances is not None else np.broadcast_to(
                self.ekf_config.measurement_covariance, (len(z), 2, 2))
            result = self.search.search(z, R)
            seconds = time.perf_counter() - started
            cpu = time.process_time() - started_cpu
            self.searches += 1
            self.search_log.append((t, seconds, cpu))
            self.last_search = result
            if wide and any(h.confirmed for h in bank):
                # A tracked pose's wide prior: only the candidates it allows. Before any pose
                # is confirmed no hypothesis has earned that: every candidate joins (the truth
                # may be none of the hypotheses yet, their heading a mirror of its).
                result = result._replace(candidates=tuple(
                    c for c in result.candidates
                    if any(self._inside(c.pose, prior) for prior in wide)))
            found = len(result.candidates)
            self._absorb(result, t)
            for h in scored:
                if h.last is not None and h.last.consistent:
                    h.vet()
        bank.finish_scan()
        bank.prune()
        self._update_status()
        return self._report(True, '', searched, seconds, found, late=late, cpu=cpu, stamp=t)

    # --- internals ----------------------------------------------------------------------------

    def _wide_priors(self, scored) -> list:
        """The priors (x, P) at this scan of the consistent, vetted hypotheses whose prior was
        wider than the DEGRADED limits (see wide_prior_probability)."""
        if self.config.wide_prior_probability <= 0.0:
            return []
        limits = self.limits
        out = []
        for h in scored:
            pending = h.pending
            if pending is None or not (h.last.consistent and h.vetted):
                continue
            P = pending.P
            if (position_std(P) > limits.degraded_position_std
                    or math.sqrt(max(P.item(2, 2), 0.0)) > limits.degraded_yaw_std):
                out.append((pending.x[:3], P[:3, :3]))
        return out

    def _inside(self, pose, prior, gate: float | None = None) -> bool:
        """pose (x, y, theta) inside the prior's region: wide_prior_probability's, or the
        chi^2 (3 DoF) `gate` given."""
        x, P = prior
        d = np.asarray(pose, dtype=float)[:3] - x
        d[2] = math.remainder(d[2], 2.0 * math.pi)
        try:
            d2 = float(d @ np.linalg.solve(P, d))
        except np.linalg.LinAlgError:
            return False
        return d2 <= (self._wide_gate if gate is None else gate)

    def _absorb(self, result: SearchResult, stamp: float) -> None:
        """New hypotheses from the search's candidates; a candidate on an existing hypothesis
        restarts it if the scan contradicted it, and is dropped if the scan agreed."""
        bank = self.bank
        # The confirmed poses tracked into this scan: a candidate outside all of their priors
        # is a jump, weighed by jump_probability (GlobalLocalizerConfig).
        tracked = [(h.pending.x[:3], h.pending.P[:3, :3]) for h in bank
                   if h.confirmed and h.pending is not None] if self._jump_log else []
        for candidate in result.candidates:
            same = bank.find_same(candidate.pose)
            if same is None:
                born = bank.spawn(candidate, stamp)
                if born is not None and tracked and not any(
                        self._inside(born.pose, prior, self._jump_gate) for prior in tracked):
                    born.prior_log = self._jump_log
            elif not same.born_now and (same.last is None or not same.last.consistent):
                bank.relocate(same, candidate, stamp)

    def _update_status(self) -> None:
        limits, bank = self.limits, self.bank
        alone = bank.hypotheses[0] if len(bank) == 1 else None
        standing = None
        for h in bank:
            standing = h.standing()
            if decide.unconfirms(standing, limits):
                h.unconfirm(decide.lapses(standing, h is alone, limits))
                standing = h.standing()
            elif decide.lapse_ends(standing, h is alone, limits):
                h.end_lapse()
                standing = h.standing()
        # standing: the lone hypothesis' (the last and only one of the loop), when alone.
        if alone is not None and decide.confirms(standing, True, limits):
            alone.confirm()
            standing = alone.standing()
        confirmed = alone is not None and alone.confirmed
        is_degraded = False
        if confirmed:
            self.ever_localized = True
            bank.remember_scales(alone)
            nis, _, bound, _ = self.window_statistics(alone)
            last = alone.last
            is_degraded = decide.degraded(standing, last is not None, alone.window_accepted,
                                          last is None or last.consistent, nis > bound, limits)
        self.status = decide.after_scan(len(bank), confirmed, self.ever_localized, is_degraded)

    @property
    def limits(self) -> StatusLimits:
        """The status decisions' thresholds (of the configs given at construction)."""
        return self._limits

    def _status_limits(self) -> StatusLimits:
        cfg = self.config
        return StatusLimits(cfg.confirm_scans, cfg.min_posts_to_confirm, cfg.confirm_views,
                            cfg.lost_after_scans, cfg.lost_position_std, cfg.degraded_min_posts,
                            self.degraded_position_std, self.degraded_yaw_std,
                            cfg.run_posts_to_confirm, cfg.reconfirm_posts)

    @property
    def degraded_position_std(self) -> float:
        """[m] position std beyond which a published pose is DEGRADED: degraded_position_sigmas
        times the sensor's range noise."""
        return self.config.degraded_position_sigmas * self.ekf_config.range_std

    @property
    def degraded_yaw_std(self) -> float:
        """[rad] likewise for the heading, against the bearing noise."""
        return self.config.degraded_yaw_sigmas * self.ekf_config.bearing_std

    def window_statistics(self, h: Optional[Hypothesis]):
        """(NIS sum, dof, bound, unassociated fraction) over h's last window_scans scans."""
        if h is None:
            return 0.0, 0, math.inf, 0.0
        nis, accepted, detections = h.window_nis, h.window_accepted, h.window_detections
        dof = 2 * accepted
        bound = self._nis_bound(dof)
        unassociated = 1.0 - accepted / detections if detections else 0.0
        return nis, dof, bound, unassociated

    def _nis_bound(self, dof: int) -> float:
        """chi2.ppf(window_nis_probability, dof), once per dof: exact below 30 dof (~1 ms),
        Wilson-Hilferty above (~1e-3 relative there, and 2 us)."""
        if dof <= 0:
            return math.inf
        p = self.config.window_nis_probability
        bound = _NIS_BOUNDS.get((p, dof))
        if bound is None:
            bound = chi2_ppf(p, dof) if dof < 30 else chi2_ppf_wilson_hilferty(p, dof)
            _NIS_BOUNDS[(p, dof)] = bound
        return bound

    def _report(self, accepted: bool, reason: str, searched: bool = False, seconds: float = 0.0,
                found: int = 0, late: bool = False, cpu: float = 0.0, pending: bool = False,
                stamp: float = math.nan, dropped: bool = False) -> LocalizationReport:
        h = self.reported
        nis, dof, bound, unassociated = self.window_statistics(h)
        published = self.published and h is not None
        pose = h.track.pose if published else None
        report = LocalizationReport(
            accepted=accepted, reason=reason, status=self.status, published=published,
            pose=pose,
            hypotheses=len(self.bank), window_nis=nis, window_dof=dof, window_nis_bound=bound,
            unassociated_fraction=unassociated, searched=searched, search_seconds=seconds,
            search_cpu_seconds=cpu,
            candidates=found,
            updates=() if h is None or h.last is None or pending else h.last.updates,
            late=late, pending=pending, stamp=stamp, dropped=dropped)
        if accepted and not pending:
            self.last_report = report
        return report

