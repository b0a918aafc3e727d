"""Time handling around the landmark EKF: what the EKF node forwards its messages to.

Odometry (pose in odom, twist in base_link) and scans (range/bearing detections in
base_link) are applied in the order of their header stamps [s], not of their arrival. The
localizer keeps the last ``buffer_duration`` seconds of events, each with the filter state
after it; an event older than the newest one is inserted at its stamp, the filter is rewound
to the state before it and the newer events are replayed. The posterior therefore does not
depend on arrival order (a late scan gives exactly the in-order result).

A scan is applied once the odometry covers its stamp, never on an extrapolation: a scan
stamped between odometry k and k+1 is applied at the odometry pose interpolated between
the two (the constant-twist arc through both poses, what the odometry itself integrates;
with the velocity model, twist k+1 over the part of the interval), and odometry k+1 then
contributes the rest of its increment. A scan stamped after the newest odometry waits in
the timeline (``pending_scans``) until an odometry at or after its stamp arrives; the
estimate meanwhile stays at the newest odometry. So the result is the in-order one
whatever the arrival order, as long as no odometry message is lost, and even then the scan
sees an interpolation over the gap rather than an extrapolation past it.

Why not extrapolate: when odometry reaches the filter later than the scans (a busy node:
the EKF node's odometry queue falling 0.1-0.5 s behind its landmark queue at 4x real time),
a scan applied at a constant-velocity extrapolation of the last odometry twist sees the
robot where it would be had it kept its velocity; through the follower's starts, stops and
turns that is centimetres off (0.5 * a * dt^2), with no term in P for it, and the scan
update then pulls a confident state at the wrong odometry pose. Those extrapolated
estimates were the error spikes of the square at 4x (4-6 cm, 10-20x the median).

Refused (with a reason, state untouched): non-finite stamps, poses, twists; odometry at a
stamp already seen or older than the buffer; scans before the first odometry or older than
the buffer or more than buffer_duration ahead of the newest odometry (counted
``scans_dropped``); scans before any map. Detections with NaN or
non-positive range are refused one by one (``invalid``).

With ``scan_timing='arrival'`` (the seed), a scan is applied to the latest state when it
arrives, whatever its stamp (counted late when its stamp is older than the state).
"""
from __future__ import annotations

import bisect
import math
from typing import NamedTuple, Optional

import numpy as np

from .association import ACCEPTED, AMBIGUOUS_POST, INVALID, REJECTED
from .config import EkfConfig
from .filter import LandmarkEkf
from ..errors import ConfigError
from ..geometry import arc_fraction, between, compose, inverse

_ODOMETRY, _SCAN = 0, 1   # order of events with equal stamps: odometry first


class StepResult(NamedTuple):
    """Outcome of one call. updates: one UpdateResult per detection of the call's own scan
    (empty while it is pending); pending: the scan waits for odometry at or after its stamp;
    scans: (stamp, updates) of every scan applied for the first time during this call, the
    call's own and pending ones an odometry message has just covered, in stamp order."""
    accepted: bool
    reason: str = ''
    late: bool = False
    updates: tuple = ()
    pending: bool = False
    scans: tuple = ()
    # The call's own scan, when applied with joint association: each valid detection's
    # density under the prior ({index: density}, LandmarkEkf.scan_densities), else None.
    densities: Optional[dict] = None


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
    odom_pose: np.ndarray   # odometry pose (odom) at `stamp`, interpolated after a scan
    twist: np.ndarray       # latest odometry twist (base_link)
    lost: int = 0           # consecutive scans with posts seen but none accepted
    odom_stamp: float = math.nan   # stamp of the odometry message before (or at) `stamp`
    q_acc: Optional[np.ndarray] = None   # process noise since the last informative scan


class _Event:
    __slots__ = ('key', 'kind', 'pose', 'twist', 'detections', 'covariances',
                 'after', 'outcome', 'applied')

    def __init__(self, key, kind, pose=None, twist=None, detections=None, covariances=None):
        self.key = key
        self.kind = kind
        self.pose, self.twist = pose, twist
        self.detections, self.covariances = detections, covariances
        self.after: Optional[_Checkpoint] = None
        self.outcome: dict = {}     # landmark status -> count, of the last application
        self.applied = False        # applied at least once (a scan: no longer pending)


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
        self._last_densities: Optional[dict] = None
        self._seq = 0
        self._clear(self.filter.x, self.filter.P)

    # --- state ------------------------------------------------------------------------------

    def _clear(self, x, P) -> None:
        self._start = (np.array(x, dtype=float), np.array(P, dtype=float))
        self._base: Optional[_Checkpoint] = None    # None until the first odometry
        self._base_key = None
        self._events: list = []
        self._keys: list = []
        # events[:_applied] are applied (each has its checkpoint); events[_applied:] are the
        # pending scans, stamped after the newest odometry.
        self._applied = 0
        self._now: Optional[_Checkpoint] = None
        self._newest_odometry = -math.inf
        self._first_applied: list = []   # (stamp, updates) of scans applied for the first time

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
        """Stamp [s] of the current estimate (None before the first odometry): the newest
        odometry's, or a scan's at that same stamp; never ahead of the odometry."""
        return None if self._now is None else self._now.stamp

    @property
    def pending_scans(self) -> int:
        """Scans received but stamped after the newest odometry: applied once it covers them."""
        return len(self._events) - self._applied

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
            self._base = _Checkpoint(t, self._start[0], self._start[1], pose_array, twist_array,
                                     odom_stamp=t, q_acc=np.zeros_like(self._start[1]))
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
        self._newest_odometry = max(self._newest_odometry, t)
        late = self._insert(index, event)
        self._counts['odometry_accepted'] += 1
        if late:
            self._counts['odometry_late'] += 1
        return StepResult(True, late=late, scans=self._take_first_applied())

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
            # Odometry that far behind is not coming (or would not be kept for it).
            return self._drop_scan(f'scan stamp {t:.9f} s is more than buffer_duration ahead '
                                   f'of the newest odometry ({self._newest_odometry:.9f} s)')
        key = self._key(t, _SCAN)
        if key < self._base_key:
            return self._drop_scan(f'scan stamp {t:.9f} s is older than the buffer '
                                   f'(starts at {self._base_key[0]:.9f} s)')
        index = bisect.bisect(self._keys, key)
        event = _Event(key, _SCAN, detections=detections, covariances=covariances)
        self._last_updates = ()
        self._last_densities = None
        replayed = self._insert(index, event)
        if not arrival:
            late = replayed
        self._counts['scans_applied'] += 1
        if late:
            self._counts['scans_late'] += 1
        return StepResult(True, late=late, updates=self._last_updates,
                          densities=self._last_densities,
                          pending=not event.applied, scans=self._take_first_applied())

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
        """Insert the event at its place, rewind to the state before it and replay the newer
        events the odometry covers (scans stamped after the newest odometry stay pending);
        returns True when applied events newer than it had to be replayed (late)."""
        late = index < self._applied
        self._events.insert(index, event)
        self._keys.insert(index, event.key)
        if index < self._applied:
            self._applied += 1
        # Every event stamped at or before the newest odometry can be applied now.
        end = bisect.bisect_left(self._keys, (self._newest_odometry, _SCAN + 1))
        start = min(index, self._applied)
        if start < end:
            checkpoint = self._events[start - 1].after if start > 0 else self._base
            self.filter.set_state(checkpoint.x, checkpoint.P, checkpoint.q_acc)
            self._now = checkpoint
            for position in range(start, end):
                self._process(position)
            self._applied = end
        self._trim()
        return late

    def _next_odometry(self, position: int) -> _Event:
        """The first odometry event after events[position] (one exists for a covered scan
        stamped after the current state)."""
        for event in self._events[position + 1:]:
            if event.kind == _ODOMETRY:
                return event
        raise AssertionError('a scan was applied that no odometry covers')

    def _process(self, position: int) -> None:
        event = self._events[position]
        new = not event.applied
        now, ekf = self._now, self.filter
        dt = event.key[0] - now.stamp
        if event.kind == _ODOMETRY:
            if self.config.motion_model == 'pose_increment':
                delta = between(now.odom_pose, event.pose)
            else:
                delta = event.twist * dt
            ekf.predict(delta, dt, count_as_step=True)
            odom_pose, twist = event.pose, event.twist
            lost, odom_stamp = now.lost, event.key[0]
        else:
            odom_pose, twist, odom_stamp = now.odom_pose, now.twist, now.odom_stamp
            pose_noise = None
            if dt > 0.0:
                # Predict to the scan stamp along the motion the next odometry reports; that
                # odometry then contributes the rest of its increment, from this pose.
                following = self._next_odometry(position)
                if self.config.motion_model == 'pose_increment':
                    fraction = dt / (following.key[0] - now.stamp)
                    delta = arc_fraction(between(odom_pose, following.pose), fraction)
                else:
                    delta = following.twist * dt
                ekf.predict(delta, dt, count_as_step=False)
                odom_pose = compose(odom_pose, delta)
                pose_noise = self._interpolation_variances(odom_stamp, event.key[0],
                                                           following.key[0])
            x_prior, q_acc = ekf.x, ekf.q_acc    # replaced, not changed, by the update
            updates, P_prior = self._update_scan(event, pose_noise)
            if ekf.scan_informed:
                # The factor on Q learns from each scan once (not again when replayed), with
                # the prior the scan was applied with (widened by the interpolation's noise);
                # the accumulated noise is spent.
                if new:
                    ekf.learn_process_noise(x_prior, P_prior, q_acc, event.detections,
                                            updates)
                ekf.q_acc = np.zeros_like(ekf.q_acc)
            self._account(event, updates, new)
            lost = self._lost_after(now.lost, updates, new)
            if new:
                self._first_applied.append((event.key[0], tuple(updates)))
        self._now = _Checkpoint(event.key[0], ekf.x.copy(), ekf.P.copy(), odom_pose, twist,
                                lost, odom_stamp, ekf.q_acc.copy())
        event.after = self._now
        event.applied = True

    def _interpolation_variances(self, start: float, stamp: float, end: float):
        """Body-frame variances (x, y, theta) of the interpolated odometry pose at `stamp`
        inside the odometry interval [start, end] (None when it has no length): the robot's
        unknown acceleration a bends its path away from the constant-twist arc by
        a T^2 f (1 - f) / 2 at the fraction f of an interval of T seconds (exact for a
        constant acceleration; nothing at the ends, where the odometry is)."""
        span = end - start
        if not span > 0.0 or not math.isfinite(span):
            return None
        f = min(max((stamp - start) / span, 0.0), 1.0)
        scale = 0.5 * span * span * f * (1.0 - f)
        variances = tuple((a * scale) ** 2 for a in self.config.interpolation_accel_std)
        return variances if any(v > 0.0 for v in variances) else None

    def _update_scan(self, event: _Event, pose_noise) -> tuple:
        """The scan's updates, and the prior covariance they were applied with (what the
        factor on Q learns from). pose_noise: body-frame variances of an error e of the pose the
        scan is applied at (the interpolation inside an odometry gap), common to all its
        detections and not to be kept in the state: the odometry after the scan continues
        from the interpolated pose, so the true path ends where the odometry says whatever e
        was. The scan then measures u = pose + e: the updates run on u (the pose block of P
        widened by Cov(e), so gates and gains see it), and e is marginalised afterwards
        through its regression on (u, scales), exactly for the linearised model:
            G = Cov(e, z) Cov(z)^-1,  pose = u - G (z_post - z_prior),
            P = T P_z T^T + [Cov(e) - G Cov(z, e)] on the pose block,  T = [[I - G], [0 I]]."""
        ekf = self.filter
        if pose_noise is None:
            P_prior = ekf.P            # replaced, not changed, by the update
            return ekf.update_scan(event.detections, event.covariances), P_prior
        x_prior, P_prior = ekf.x.copy(), ekf.P.copy()
        c, s = math.cos(x_prior[2]), math.sin(x_prior[2])
        rotation = np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
        noise = rotation.dot(np.diag(pose_noise)).dot(rotation.T)      # map frame
        n = ekf.dim
        widened = P_prior.copy()
        widened[:3, :3] += noise
        ekf.set_state(x_prior, widened)
        updates = ekf.update_scan(event.detections, event.covariances)
        if not ekf.scan_informed:
            ekf.set_state(x_prior, P_prior)
            return updates, widened
        z_post, P_z = ekf.x.copy(), ekf.P.copy()
        cross = np.zeros((n, 3))                                        # Cov(z, e)
        cross[:3, :] = noise
        gain = np.linalg.solve(widened, cross).T                        # G (3 x n)
        change = z_post - x_prior
        change[2] = math.atan2(math.sin(change[2]), math.cos(change[2]))
        x = z_post.copy()
        x[:3] -= gain.dot(change)
        x[2] = math.atan2(math.sin(x[2]), math.cos(x[2]))
        T = np.eye(n)
        T[:3, :] -= gain
        P = T.dot(P_z).dot(T.T)
        P[:3, :3] += noise - gain.dot(cross)
        ekf.set_state(x, 0.5 * (P + P.T))
        return updates, widened

    def _take_first_applied(self) -> tuple:
        applied, self._first_applied = tuple(self._first_applied), []
        return applied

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
        for status in (ACCEPTED, REJECTED, AMBIGUOUS_POST, INVALID):
            self._counts[status] += outcome.get(status, 0) - event.outcome.get(status, 0)
        event.outcome = outcome
        if new:
            self._last_updates = tuple(updates)
            self._last_densities = self.filter.scan_densities
            applied = [u.nis for u in updates if u.status == ACCEPTED]
            if applied:
                self._last_nis = applied[-1]

    def _trim(self) -> None:
        """Forget applied events older than buffer_duration before the newest applied one
        (the newest applied event and the pending scans are always kept)."""
        if self._applied == 0:
            return
        cutoff = self._keys[self._applied - 1][0] - self.config.buffer_duration
        drop = 0
        while drop < self._applied - 1 and self._keys[drop][0] < cutoff:
            drop += 1
        if drop:
            self._base = self._events[drop - 1].after
            self._base_key = self._keys[drop - 1]
            del self._events[:drop]
            del self._keys[:drop]
            self._applied -= drop
