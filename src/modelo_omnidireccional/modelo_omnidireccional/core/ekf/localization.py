"""The localization behind one interface, whatever runs inside it: what the EKF node's logic
calls, so that logic has one code path.

``Localization`` holds either the global layer (global_localizer.GlobalLocalizer: the
hypotheses, the search, the status; the default) or one plain EkfLocalizer (preset seed, and
the offline estimators beside the node's: no search, LOCALIZED from the start). Both take
the same inputs and give the same outputs:

    on_odometry / on_landmarks -> Outcome (accepted, reason, the scans applied by the call)
    status, published, estimate (the EkfLocalizer the outputs describe, None while there is
    no hypothesis), hypotheses, window (the windowed NIS), waiting_scans
    reset (a given pose, at the newest odometry), reinitialize (a global search; the plain
    filter has none), set_map, restarted (the same localization with new filter parameters)

Counters (``counters()``): every input is counted once, here, from what the call returned:

    odometry_accepted / refused / late      one per odometry message
    scans_applied / late / dropped / refused    one per scan with detections (a scan waiting
                                            for odometry counts as applied when it arrives)
    accepted / rejected / ambiguous / invalid   the described estimate's updates of each
                                            scan, when the scan is first applied (a replay
                                            of a buffered scan does not count it again)
    reacquisitions                          covariance widenings of the described filter
    last_nis                                NIS of the last accepted update of the latest scan

so a hypothesis born with a replay of the buffered odometry, or a switch of the reported
hypothesis, neither counts an input twice nor loses one.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional

import numpy as np

from ..errors import ConfigError
from ..geometry import compose
from .association import ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED
from .config import EkfConfig
from .global_localizer import GlobalLocalizer, GlobalLocalizerConfig
from .status import LOCALIZED, PUBLISHED_STATUSES
from .timeline import EkfLocalizer

COUNTER_KEYS = ('odometry_accepted', 'odometry_refused', 'odometry_late', 'scans_applied',
                'scans_late', 'scans_dropped', 'scans_refused', 'accepted', 'rejected',
                'ambiguous', 'invalid', 'reacquisitions')
_UPDATE_COUNTERS = {ACCEPTED: 'accepted', REJECTED: 'rejected', AMBIGUOUS_POST: 'ambiguous',
                    INVALID: 'invalid'}


class Outcome(NamedTuple):
    """What one input did. updates: the described estimate's UpdateResults of the call's own
    scan (empty while it waits); scans: (stamp, updates) of every scan the call applied for
    the first time, in stamp order (the call's own, and waiting ones an odometry covered)."""
    accepted: bool
    reason: str = ''
    late: bool = False
    pending: bool = False
    updates: tuple = ()
    scans: tuple = ()


class Localization:
    """See the module doc. localizer_config None: the plain filter (pose required); else the
    global layer, started at pose (confirmed, 'known') or from the scans alone (pose None)."""

    def __init__(self, ekf_config: EkfConfig, posts,
                 localizer_config: Optional[GlobalLocalizerConfig] = None,
                 pose=None, covariance=None):
        self.ekf_config = ekf_config
        self.localizer_config = localizer_config
        self._global: Optional[GlobalLocalizer] = None
        self._plain: Optional[EkfLocalizer] = None
        if localizer_config is None:
            if pose is None:
                raise ConfigError('the plain filter needs an initial pose')
            self._plain = EkfLocalizer(ekf_config, pose, covariance, posts)
        else:
            initialization = 'global' if pose is None else 'known'
            self._global = GlobalLocalizer(
                dataclasses.replace(localizer_config, initialization=initialization),
                ekf_config, posts, initial_pose=pose, initial_covariance=covariance)
        self._counts = dict.fromkeys(COUNTER_KEYS, 0)
        self._last_nis: Optional[float] = None
        self._newest: Optional[tuple] = None    # (stamp, pose, twist) of the newest odometry

    # --- outputs ----------------------------------------------------------------------------

    @property
    def searches_globally(self) -> bool:
        """The global layer runs (hypotheses, search, status); False: the plain filter."""
        return self._global is not None

    @property
    def global_localizer(self) -> Optional[GlobalLocalizer]:
        return self._global

    @property
    def status(self) -> str:
        """INITIALIZING, LOCALIZED, DEGRADED, AMBIGUOUS or LOST; the plain filter has no
        search and is LOCALIZED."""
        return LOCALIZED if self._global is None else self._global.status

    @property
    def estimate(self):
        """The estimate the outputs describe (pose, covariance, stamp, scales, map_to_odom,
        filter): the plain EkfLocalizer, or the reported hypothesis' track (None while there
        is no hypothesis)."""
        if self._global is None:
            return self._plain
        h = self._global.reported
        return None if h is None else h.track

    @property
    def published(self) -> bool:
        """Whether the estimate is published (not while INITIALIZING, AMBIGUOUS or LOST)."""
        return self.status in PUBLISHED_STATUSES and self.estimate is not None

    @property
    def posts(self):
        return self._plain.filter.posts if self._global is None else self._global.posts

    @property
    def hypotheses(self) -> list:
        """Every hypothesis' pose (x, y, theta) in map; the plain filter's one."""
        if self._global is None:
            return [self._plain.filter.x[:3]]
        return [h.track.filter.x[:3] for h in self._global.hypotheses]

    @property
    def searches(self) -> int:
        return 0 if self._global is None else self._global.searches

    @property
    def search_log(self):
        """(G, 3) scan stamp, wall [s], CPU [s] of the latest searches (bounded)."""
        return np.zeros((0, 3)) if self._global is None else self._global.search_log.array()

    @property
    def waiting_scans(self) -> int:
        """Scans stamped after the newest odometry, waiting for it."""
        if self._global is None:
            return self._plain.pending_scans
        return self._global.waiting_scans

    def window(self) -> tuple:
        """(NIS sum, dof, bound, unassociated fraction) of the reported hypothesis over the
        last window_scans scans; (0, 0, inf, 0) for the plain filter."""
        if self._global is None:
            return 0.0, 0, math.inf, 0.0
        return self._global.window_statistics(self._global.reported)

    def counters(self) -> dict:
        """The counts of the module doc, and last_nis."""
        values = dict(self._counts)
        values['last_nis'] = self._last_nis
        return values

    # --- inputs -----------------------------------------------------------------------------

    def on_odometry(self, stamp, pose, twist) -> Outcome:
        """Odometry at header stamp [s]: pose in odom, twist in base_link."""
        described = self.estimate
        widened = described.reacquisitions if described is not None else 0
        if self._global is None:
            result = self._plain.on_odometry(stamp, pose, twist)
            scans = result.scans
        else:
            result = self._global.on_odometry(stamp, pose, twist)
            scans = tuple((r.stamp, r.updates) for r in self._global.applied_reports
                          if r.accepted)
        if not result.accepted:
            self._counts['odometry_refused'] += 1
            return Outcome(False, result.reason)
        self._counts['odometry_accepted'] += 1
        if result.late:
            self._counts['odometry_late'] += 1
        t = float(stamp)
        if self._newest is None or t > self._newest[0]:
            self._newest = (t, np.asarray(pose, dtype=float), np.asarray(twist, dtype=float))
        self._count_applied(scans, described, widened)
        return Outcome(True, late=result.late, scans=scans)

    def on_landmarks(self, stamp, detections) -> Outcome:
        """One scan's detections (M, 2) of (range [m], bearing [rad]) in base_link."""
        described = self.estimate
        widened = described.reacquisitions if described is not None else 0
        if self._global is None:
            dropped_before = self._plain.counters.scans_dropped
            result = self._plain.on_landmarks(stamp, detections)
            dropped = self._plain.counters.scans_dropped > dropped_before
            scans, updates = result.scans, result.updates
        else:
            result = self._global.on_landmarks(stamp, detections)
            dropped = result.dropped
            updates = result.updates
            scans = ((result.stamp, updates),) if result.accepted and not result.pending \
                else ()
        if not result.accepted:
            self._counts['scans_dropped' if dropped else 'scans_refused'] += 1
            return Outcome(False, result.reason)
        if len(detections):
            self._counts['scans_applied'] += 1
            if result.late:
                self._counts['scans_late'] += 1
        self._count_applied(scans, described, widened)
        return Outcome(True, late=result.late, pending=result.pending, updates=updates,
                       scans=scans)

    def _count_applied(self, scans, described, widened: int) -> None:
        for _, updates in scans:
            accepted_nis = None
            for update in updates:
                self._counts[_UPDATE_COUNTERS[update.status]] += 1
                if update.status == ACCEPTED:
                    accepted_nis = update.nis
            if accepted_nis is not None:
                self._last_nis = accepted_nis
        if described is not None and described is self.estimate:
            self._counts['reacquisitions'] += described.reacquisitions - widened

    # --- commands ---------------------------------------------------------------------------

    def set_map(self, posts) -> str:
        """Replace the map ((N, 2) in map [m], validated by the caller); '' or the reason it
        was refused (the old map kept)."""
        if self._global is None:
            return self._plain.set_map(posts).reason
        self._global.set_map(posts)
        return ''

    def reset(self, pose, covariance=None) -> None:
        """Start again from a given pose in map at the newest odometry (trusted, as AMCL takes
        /initialpose). Raises ConfigError on an invalid pose or covariance."""
        if self._global is not None:
            self._global.reset(pose, covariance)
            return
        self._plain.reset(pose, covariance)
        if self._newest is not None:
            self._plain.on_odometry(*self._newest)   # the anchor, not a new input

    def reinitialize(self) -> bool:
        """Forget the pose and find it from the next scans alone; False: the plain filter has
        no search."""
        if self._global is None:
            return False
        self._global.reinitialize()
        return True

    def restarted(self, ekf_config: EkfConfig) -> 'Localization':
        """A new Localization with other filter parameters, anchored at the newest odometry:
        the plain filter from its current estimate and covariance (the odometry scales and
        their correlations kept when both filters estimate them); the global layer from the
        published estimate when there is one (a known start), else a global search. The
        counts start again (the caller keeps the old ones). Raises ConfigError."""
        if self._newest is None:
            raise ConfigError('no odometry yet: nothing to restart from')
        pose = covariance = None
        if self._global is None:
            old = self._plain
            correction = old.map_to_odom()
            pose = compose(correction, self._newest[1]) if correction is not None else old.pose
            covariance = old.filter.P[:3, :3].copy()     # the state's, not the published one
            if old.config.estimate_odometry_scale and ekf_config.estimate_odometry_scale:
                pose = np.concatenate((pose, old.scales))
                covariance = old.filter.P.copy()
        elif self.published:
            pose, covariance = self.estimate.pose, self.estimate.filter.P[:3, :3].copy()
        new = Localization(ekf_config, self.posts, self.localizer_config, pose, covariance)
        engine = new._plain if new._global is None else new._global
        engine.on_odometry(*self._newest)            # the anchor, not a new input
        new._newest = self._newest
        return new

