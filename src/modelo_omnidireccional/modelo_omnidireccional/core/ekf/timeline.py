"""Time handling around the landmark EKF: what the EKF node forwards its messages to.

Odometry (pose in odom, twist in base_link) and scans (range/bearing detections in
base_link) are applied in the order of their header stamps [s], not of their arrival. The
localizer keeps the last ``buffer_duration`` seconds of events, each with the filter state
after it; an event older than the newest one is inserted at its stamp, the filter is rewound
to the state before it and the newer events are replayed. The posterior therefore does not
depend on arrival order (a late scan gives exactly the in-order result).

Between odometry messages the pose is extrapolated with the latest twist (constant
velocity): a scan stamped after odometry k is applied at its stamp, and odometry k+1 then
contributes the rest of its increment (pose increment from the extrapolated odometry pose,
or twist x remaining time for the velocity model).

Refused (with a reason, state untouched): non-finite stamps, poses, twists; odometry at a
stamp already seen or older than the buffer; scans before the first odometry or older than
the buffer (counted ``scans_dropped``); scans before any map. Detections with NaN or
non-positive range are refused one by one (``invalid``).

With ``scan_timing='arrival'`` (the seed), a scan is applied to the latest state when it
arrives, whatever its stamp (counted late when its stamp is older than the state).
"""
from __future__ import annotations

import bisect
import math
from typing import NamedTuple, Optional

import numpy as np

from .association import ACCEPTED, AMBIGUOUS, INVALID, REJECTED
from .config import EkfConfig
from .filter import LandmarkEkf
from ..errors import ConfigError
from ..geometry import between, compose, inverse

_ODOMETRY, _SCAN = 0, 1   # order of events with equal stamps: odometry first


class StepResult(NamedTuple):
    """Outcome of one call. updates: one UpdateResult per detection of a scan."""
    accepted: bool
    reason: str = ''
    late: bool = False
    updates: tuple = ()


class LocalizerCounters(NamedTuple):
    odometry_accepted: int
    odometry_refused: int      # non-finite, duplicate stamp, older than the buffer
    odometry_late: int         # accepted, but older than a newer event (replayed)
    scans_applied: int
    scans_late: int            # applied at their stamp after newer events (replayed)
    scans_dropped: int         # before the first odometry or older than the buffer
    scans_refused: int         # non-finite stamp, malformed, or no map yet
    accepted: int              # landmark updates applied
    rejected: int              # outside the gate
    ambiguous: int             # two compatible posts, or a post matched twice in a scan
    invalid: int               # NaN / non-positive range / bad covariance
    reacquisitions: int        # scans after which the pose covariance was widened (lost)
    last_nis: Optional[float]  # NIS of the last applied update of the latest scan


class _Checkpoint(NamedTuple):
    """Everything the timeline needs to resume after an event."""
    stamp: float
    x: np.ndarray
    P: np.ndarray
    odom_pose: np.ndarray   # odometry pose (odom) at `stamp`, extrapolated after a scan
    twist: np.ndarray       # latest odometry twist (base_link)
    lost: int = 0           # consecutive scans with posts seen but none accepted


class _Event:
    __slots__ = ('key', 'kind', 'pose', 'twist', 'detections', 'covariances',
                 'after', 'outcome')

    def __init__(self, key, kind, pose=None, twist=None, detections=None, covariances=None):
        self.key = key
        self.kind = kind
        self.pose, self.twist = pose, twist
        self.detections, self.covariances = detections, covariances
        self.after: Optional[_Checkpoint] = None
        self.outcome: dict = {}     # landmark status -> count, of the last application


def _finite_vector(value, length: int):
    """A float array of `length` finite entries, or None."""
    if isinstance(value, np.ndarray) and value.shape == (length,) and value.dtype == np.float64:
        # The usual message (a float vector already): check it without numpy's reductions.
        return value if all(map(math.isfinite, value.tolist())) else None
    try:
        array = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    if array.shape != (length,) or not np.isfinite(array).all():
        return None
    return array


def _finite_stamp(stamp) -> Optional[float]:
    try:
        value = float(stamp)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


class EkfLocalizer:
    """Landmark EKF fed by stamped odometry and scans; see the module doc.

    initial_pose: (x [m], y [m], theta [rad]) of base_link in map at the first odometry
    message (the node composes map->odom with odom->base_link); required, no origin default.
    """

    def __init__(self, config: EkfConfig, initial_pose, initial_covariance=None, posts=None):
        self.config = config
        self.filter = LandmarkEkf(config, initial_pose, initial_covariance, posts)
        self._counts = dict(odometry_accepted=0, odometry_refused=0, odometry_late=0,
                            scans_applied=0, scans_late=0, scans_dropped=0, scans_refused=0,
                            accepted=0, rejected=0, ambiguous=0, invalid=0,
                            reacquisitions=0)
        self._last_nis: Optional[float] = None
        self._last_updates: tuple = ()
        self._seq = 0
        self._clear(self.filter.x, self.filter.P)

    # --- state ------------------------------------------------------------------------------

    def _clear(self, x, P) -> None:
        self._start = (np.array(x, dtype=float), np.array(P, dtype=float))
        self._base: Optional[_Checkpoint] = None    # None until the first odometry
        self._base_key = None
        self._events: list = []
        self._keys: list = []
        self._now: Optional[_Checkpoint] = None
        self._newest_odometry = -math.inf

    def reset(self, pose, covariance=None) -> None:
        """Start again from pose (map) at the next odometry message; forgets the buffer,
        keeps the map and the counters. Raises ConfigError on an invalid pose/covariance."""
        self.filter.reset(pose, covariance)
        self._clear(self.filter.x, self.filter.P)

    def set_map(self, posts) -> StepResult:
        """Replace the posts ((N, 2) in map [m]). Applies to every later update, including
        replays of buffered scans. An invalid map is refused and the old one kept."""
        try:
            self.filter.set_posts(posts)
        except ConfigError as error:
            return StepResult(False, str(error))
        return StepResult(True)

    @property
    def has_map(self) -> bool:
        return self.filter.posts is not None

    @property
    def initialized(self) -> bool:
        """True once the first odometry message anchored the initial pose in time."""
        return self._now is not None

    @property
    def stamp(self) -> Optional[float]:
        """Stamp [s] of the current estimate (None before the first odometry)."""
        return None if self._now is None else self._now.stamp

    @property
    def pose(self) -> np.ndarray:
        """Current estimate (x, y, theta) of base_link in map."""
        return self.filter.x[:3].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Current 3x3 covariance [m^2, m rad, rad^2] (map frame) of the pose (the scales'
        rows, when estimated, are left out)."""
        return self.filter.P[:3, :3].copy()

    @property
    def scales(self) -> np.ndarray:
        """Estimated odometry scales (s_x, s_y, s_theta) [-]; ones when not estimated."""
        return self.filter.scales

    @property
    def scale_covariance(self) -> np.ndarray:
        """3x3 covariance of the scales; zeros when not estimated."""
        return self.filter.scale_covariance

    def map_to_odom(self) -> Optional[np.ndarray]:
        """The map->odom correction (x, y, theta) implied by the estimate: pose (+) odom^-1."""
        if self._now is None:
            return None
        return compose(self.filter.x[:3], inverse(self._now.odom_pose))

    @property
    def counters(self) -> LocalizerCounters:
        return LocalizerCounters(last_nis=self._last_nis, **self._counts)

    # --- inputs -------------------------------------------------------------------------------

    def on_odometry(self, stamp, pose, twist) -> StepResult:
        """Odometry at header stamp [s]: pose (x, y, theta) of base_link in odom and twist
        (vx, vy, wz) in base_link. Predicts the filter to the stamp."""
        t = _finite_stamp(stamp)
        pose_array = _finite_vector(pose, 3)
        twist_array = _finite_vector(twist, 3)
        if t is None or pose_array is None or twist_array is None:
            return self._refuse_odometry('odometry stamp, pose and twist must be finite '
                                         '(3 numbers each)')
        if self._now is None:
            # The first odometry anchors the initial pose in time; nothing to predict yet.
            self._seq += 1
            self._base_key = (t, _ODOMETRY, self._seq)
            self._base = _Checkpoint(t, self._start[0], self._start[1], pose_array, twist_array)
            self._now = self._base
            self._newest_odometry = t
            self._counts['odometry_accepted'] += 1
            return StepResult(True)
        key = self._key(t, _ODOMETRY)
        if key < self._base_key or (t == self._base_key[0] and self._base_key[1] == _ODOMETRY):
            return self._refuse_odometry(f'odometry stamp {t:.9f} s is not newer than the '
                                         f'buffer (starts at {self._base_key[0]:.9f} s)')
        index = bisect.bisect(self._keys, key)
        if index > 0 and self._keys[index - 1][:2] == (t, _ODOMETRY):
            return self._refuse_odometry(f'odometry stamp {t:.9f} s already received')
        event = _Event(key, _ODOMETRY, pose=pose_array, twist=twist_array)
        late = self._insert(index, event)
        self._newest_odometry = max(self._newest_odometry, t)
        self._counts['odometry_accepted'] += 1
        if late:
            self._counts['odometry_late'] += 1
        return StepResult(True, late=late)

    def on_landmarks(self, stamp, detections, covariances=None) -> StepResult:
        """A scan's detections at header stamp [s]: (M, 2) of (range [m], bearing [rad]) in
        base_link, and optionally (M, 2, 2) covariances (used with measurement_noise
        'detector'). Applied at the stamp; sequential updates in the given order."""
        t = _finite_stamp(stamp)
        if t is None:
            return self._refuse_scan(f'scan stamp must be finite, got {stamp!r}')
        try:
            detections = np.asarray(detections, dtype=float).reshape(-1, 2)
        except (TypeError, ValueError):
            return self._refuse_scan('detections must be an (M, 2) array of (range, bearing)')
        if covariances is not None:
            try:
                covariances = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)
            except (TypeError, ValueError):
                return self._refuse_scan('covariances must be an (M, 2, 2) array')
            if len(covariances) != len(detections):
                return self._refuse_scan(f'{len(covariances)} covariances for '
                                         f'{len(detections)} detections')
        if not self.has_map:
            return self._refuse_scan('no map of posts yet')
        if self._now is None:
            return self._drop_scan('no odometry yet: the initial pose has no stamp')
        if len(detections) == 0:
            return StepResult(True)   # nothing to learn; not worth a rewind
        arrival = self.config.scan_timing == 'arrival'
        if arrival:
            # The seed: applied to the latest state, whatever its stamp.
            latest = self._now.stamp
            late, t = t < latest, latest
        if t > self._newest_odometry + self.config.buffer_duration:
            # Constant-velocity extrapolation that far is not a prediction any more.
            return self._drop_scan(f'scan stamp {t:.9f} s is more than buffer_duration ahead '
                                   f'of the newest odometry ({self._newest_odometry:.9f} s)')
        key = self._key(t, _SCAN)
        if key < self._base_key:
            return self._drop_scan(f'scan stamp {t:.9f} s is older than the buffer '
                                   f'(starts at {self._base_key[0]:.9f} s)')
        index = bisect.bisect(self._keys, key)
        event = _Event(key, _SCAN, detections=detections, covariances=covariances)
        replayed = self._insert(index, event)
        if not arrival:
            late = replayed
        self._counts['scans_applied'] += 1
        if late:
            self._counts['scans_late'] += 1
        return StepResult(True, late=late, updates=self._last_updates)

    # --- timeline -----------------------------------------------------------------------------

    def _key(self, stamp: float, kind: int):
        self._seq += 1
        return (stamp, kind, self._seq)

    def _refuse_odometry(self, reason: str) -> StepResult:
        self._counts['odometry_refused'] += 1
        return StepResult(False, reason)

    def _refuse_scan(self, reason: str) -> StepResult:
        self._counts['scans_refused'] += 1
        return StepResult(False, reason)

    def _drop_scan(self, reason: str) -> StepResult:
        self._counts['scans_dropped'] += 1
        return StepResult(False, reason)

    def _insert(self, index: int, event: _Event) -> bool:
        """Insert the event at its place, rewind to the state before it and replay the
        newer events; returns True when newer events had to be replayed (late)."""
        late = index < len(self._events)
        self._events.insert(index, event)
        self._keys.insert(index, event.key)
        start = self._events[index - 1].after if index > 0 else self._base
        self.filter.set_state(start.x, start.P)
        self._now = start
        for replayed in self._events[index:]:
            self._process(replayed, new=replayed is event)
        self._trim()
        return late

    def _process(self, event: _Event, new: bool) -> None:
        now, ekf = self._now, self.filter
        dt = event.key[0] - now.stamp
        if event.kind == _ODOMETRY:
            if self.config.motion_model == 'pose_increment':
                delta = between(now.odom_pose, event.pose)
            else:
                delta = event.twist * dt
            ekf.predict(delta, dt, count_as_step=True)
            odom_pose, twist = event.pose, event.twist
            lost = now.lost
        else:
            odom_pose, twist = now.odom_pose, now.twist
            if dt > 0.0:
                # Constant-velocity extrapolation to the scan stamp; the next odometry
                # contributes the rest of its increment, from this extrapolated pose.
                delta = twist * dt
                ekf.predict(delta, dt, count_as_step=False)
                odom_pose = compose(odom_pose, delta)
            updates = ekf.update_scan(event.detections, event.covariances)
            self._account(event, updates, new)
            lost = self._lost_after(now.lost, updates, new)
        self._now = _Checkpoint(event.key[0], ekf.x.copy(), ekf.P.copy(), odom_pose, twist,
                                lost)
        event.after = self._now

    def _lost_after(self, lost: int, updates: list, new: bool) -> int:
        """The lost-scan count after a scan's updates; widens the pose covariance once the
        filter counts as lost (EkfConfig.reacquire_after_scans). Part of the checkpoint, so a
        rewind replays it exactly."""
        needed = self.config.reacquire_after_scans
        if needed == 0:
            return 0
        accepted = sum(u.status == ACCEPTED for u in updates)
        rejected = sum(u.status == REJECTED for u in updates)
        # Lost when most posts disagree, not only when all do: after a push, one post whose
        # geometry hides the error can keep matching every scan while the others are gated
        # out, and the estimate then stays off for tens of seconds.
        if rejected < 2 or rejected <= accepted:
            return 0 if accepted else lost
        lost += 1
        if lost >= needed:
            self.filter.inflate_pose(np.square(self.config.reacquire_std))
            if new:
                self._counts['reacquisitions'] += 1
        return lost

    def _account(self, event: _Event, updates: list, new: bool) -> None:
        """Counters follow the latest application of each buffered scan (a replay may change
        an outcome); the caller gets the results of its own scan."""
        outcome: dict = {}
        for update in updates:
            outcome[update.status] = outcome.get(update.status, 0) + 1
        for status in (ACCEPTED, REJECTED, AMBIGUOUS, INVALID):
            self._counts[status] += outcome.get(status, 0) - event.outcome.get(status, 0)
        event.outcome = outcome
        if new:
            self._last_updates = tuple(updates)
            applied = [u.nis for u in updates if u.status == ACCEPTED]
            if applied:
                self._last_nis = applied[-1]

    def _trim(self) -> None:
        """Forget events older than buffer_duration before the newest one."""
        cutoff = self._keys[-1][0] - self.config.buffer_duration
        drop = 0
        while drop < len(self._events) - 1 and self._keys[drop][0] < cutoff:
            drop += 1
        if drop:
            self._base = self._events[drop - 1].after
            self._base_key = self._keys[drop - 1]
            del self._events[:drop]
            del self._keys[:drop]
