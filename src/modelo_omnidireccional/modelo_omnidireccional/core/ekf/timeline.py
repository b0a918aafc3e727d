"""Time handling around the landmark EKF: one timeline of the inputs, and the tracks it feeds.

Odometry (pose in odom, twist in base_link) and scans (range/bearing detections in
base_link) are applied in the order of their header stamps [s], not of their arrival.

``Timeline`` keeps each input once, in stamp order, for the last ``buffer_duration``
seconds, and feeds every ``Track`` given to it: a track is one filter (LandmarkEkf) with
its state checkpointed after each input it applied (x, P and the little the next input
needs), not a copy of the inputs. An input older than the newest one is inserted at its
stamp; each track rewinds to its checkpoint before it and replays the newer inputs, so the
posterior does not depend on arrival order (a late scan gives exactly the in-order result).
The global layer's hypotheses (hypotheses.py) are tracks of one timeline; ``EkfLocalizer``,
the plain filter, is a timeline with one track.

A scan is applied once the odometry covers its stamp, never on an extrapolation: a scan
stamped between odometry k and k+1 is applied at the odometry pose interpolated between
the two (the constant-twist arc through both poses, what the odometry itself integrates;
with the velocity model, twist k+1 over the part of the interval), and odometry k+1 then
contributes the rest of its increment. A scan stamped after the newest odometry is held by
the timeline (``pending``) until an odometry at or after its stamp arrives, then released
into the inputs, one scan at a time in stamp order (each a late insertion: the tracks
rewind over the odometry that covered it), so whoever owns the tracks can act on each
scan's outcome before the next. The estimate meanwhile stays at the newest odometry. The
result is the in-order one whatever the arrival order, as long as no odometry message is
lost, and even then the scan sees an interpolation over the gap rather than an
extrapolation past it.

Why not extrapolate: when odometry reaches the filter later than the scans (a busy node:
the EKF node's odometry queue falling 0.1-0.5 s behind its landmark queue at 4x real time),
a scan applied at a constant-velocity extrapolation of the last odometry twist sees the
robot where it would be had it kept its velocity; through the follower's starts, stops and
turns that is centimetres off (0.5 * a * dt^2), with no term in P for it, and the scan
update then pulls a confident state at the wrong odometry pose. Those extrapolated
estimates were the error spikes of the square at 4x (4-6 cm, 10-20x the median).

A track starts unanchored (a start pose and covariance, no stamp): the first odometry it is
given anchors it there in time. A track born later (a hypothesis from a search, at a scan's
stamp) is anchored at the odometry before that stamp and applies the later odometry, not the
scans the timeline held when it was born (it was made from the newest of them); inputs
older than its anchor are not its own.

Refused (with a reason, state untouched): non-finite stamps, poses, twists; odometry at a
stamp already seen or older than the buffer; scans before the first odometry or older than
the buffer or more than buffer_duration ahead of the newest odometry (counted
``scans_dropped``); scans before any map. Detections with NaN or non-positive range are
refused one by one (``invalid``).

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
from .filter import UNCONFIRMED, LandmarkEkf
from ..errors import ConfigError
from ..geometry import arc_fraction, between, compose, inverse

_ODOMETRY, _SCAN = 0, 1   # order of inputs with equal stamps: odometry first
_OUTCOMES = (ACCEPTED, REJECTED, AMBIGUOUS_POST, INVALID)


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
    """Everything a track needs to resume after an input."""
    stamp: float
    x: np.ndarray
    P: np.ndarray
    odom_pose: np.ndarray   # odometry pose (odom) at `stamp`, interpolated after a scan
    twist: np.ndarray       # latest odometry twist (base_link)
    lost: int = 0           # consecutive scans with posts seen but none accepted
    odom_stamp: float = math.nan   # stamp of the odometry message before (or at) `stamp`
    q_acc: Optional[np.ndarray] = None   # process noise since the last informative scan


class Input:
    """One input, kept once by the timeline. key: (stamp, kind, arrival number)."""
    __slots__ = ('key', 'kind', 'pose', 'twist', 'detections', 'covariances')

    def __init__(self, key, kind, pose=None, twist=None, detections=None, covariances=None):
        self.key, self.kind = key, kind
        self.pose, self.twist = pose, twist
        self.detections, self.covariances = detections, covariances

    @property
    def stamp(self) -> float:
        return self.key[0]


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


class Track:
    """One filter fed by a Timeline: its state after each input it applied, the outcome of
    each scan, its counts. The read side (pose, covariance, stamp, ...) is what the EKF
    node publishes of the estimate it describes."""

    def __init__(self, config: EkfConfig, filter_: LandmarkEkf):
        self.config = config
        self.filter = filter_
        self._start = (filter_.x.copy(), filter_.P.copy())
        self._base: Optional[_Checkpoint] = None     # the state at its anchor
        self._base_key = None
        self._skip = frozenset()     # arrival numbers of scans it was born after
        self._after: dict = {}       # arrival number -> _Checkpoint after that input
        self._outcome: dict = {}     # arrival number -> {status: count} of a scan
        # arrival number -> detections of a scan left waiting for a second sighting
        self._unconfirmed: dict = {}
        self._replay_from: Optional[int] = None
        self._now: Optional[_Checkpoint] = None
        self.counts = dict.fromkeys(_OUTCOMES + ('reacquisitions',), 0)
        self.last_nis: Optional[float] = None
        self.took = False            # the last input given applied to it
        self.last_updates: tuple = ()
        self.last_densities: Optional[dict] = None
        # (stamp, updates) of scans applied for the first time, when someone collects them
        # (take_first_applied); a track nobody asks keeps none.
        self.collect = False
        self.first_applied: list = []

    # --- read side -----------------------------------------------------------------------------

    @property
    def initialized(self) -> bool:
        """True once an odometry input anchored it in time."""
        return self._now is not None

    @property
    def stamp(self) -> Optional[float]:
        """Stamp [s] of the current estimate (None before its anchor)."""
        return None if self._now is None else self._now.stamp

    @property
    def pose(self) -> np.ndarray:
        """Current estimate (x, y, theta) of base_link in map."""
        return self.filter.x[:3].copy()

    @property
    def covariance(self) -> np.ndarray:
        """Current 3x3 covariance [m^2, m rad, rad^2] (map frame) of the pose, as published
        (LandmarkEkf.published_covariance; the scales' rows, when estimated, are left out)."""
        return self.filter.published_covariance()

    @property
    def scales(self) -> np.ndarray:
        """Estimated odometry scales (s_x, s_y, s_theta) [-]; ones when not estimated."""
        return self.filter.scales

    @property
    def scale_covariance(self) -> np.ndarray:
        """3x3 covariance of the scales; zeros when not estimated."""
        return self.filter.scale_covariance

    @property
    def reacquisitions(self) -> int:
        return self.counts['reacquisitions']

    def map_to_odom(self) -> Optional[np.ndarray]:
        """The map->odom correction (x, y, theta) implied by the estimate: pose (+) odom^-1."""
        if self._now is None:
            return None
        return compose(self.filter.x[:3], inverse(self._now.odom_pose))

    # --- anchoring ------------------------------------------------------------------------------

    def restart(self) -> None:
        """Unanchored again at the filter's current state (after filter.reset): the next
        odometry anchors it; nothing it applied before is its own any more."""
        self._start = (self.filter.x.copy(), self.filter.P.copy())
        self._base = self._base_key = self._now = None
        self._after, self._outcome, self._unconfirmed = {}, {}, {}

    def anchor(self, event: Input, skip=frozenset()) -> None:
        """Anchored at an odometry input with the start state; the scans of arrival numbers
        `skip` (those the timeline applied before it was born) are not its own."""
        x, P = self._start
        self._base_key, self._skip = event.key, frozenset(skip)
        self._base = _Checkpoint(event.stamp, x, P, event.pose, event.twist,
                                 odom_stamp=event.stamp, q_acc=np.zeros_like(P))
        self._now = self._base
        self.filter.set_state(x, P, self._base.q_acc)

    def owns(self, event: Input) -> bool:
        """The input is one this track applies (after its anchor; not a scan it was born
        after)."""
        return self._base_key is not None and event.key > self._base_key \
            and not (event.kind == _SCAN and event.key[2] in self._skip)

    # --- applying -------------------------------------------------------------------------------

    def replay(self, events: list, start: int, end: int, new: int) -> None:
        """Rewind to the state before events[start] and apply events[start:end] that are its
        own; `new`: the arrival number of the input being inserted (its first application)."""
        checkpoint = self._base
        for j in range(start - 1, -1, -1):
            after = self._after.get(events[j].key[2])
            if after is not None:
                checkpoint = after
                break
            if events[j].key <= self._base_key:
                break
        self.filter.set_state(checkpoint.x, checkpoint.P, checkpoint.q_acc)
        self._now = checkpoint
        self._replay_from = None
        for position in range(start, end):
            event = events[position]
            if self.owns(event):
                self._process(events, position, event.key[2] == new)
        if self._replay_from is not None:
            # A new scan gave earlier detections their second sighting: apply them in place
            # (the replay is not a first application of anything). Kept only if the path it
            # gives explains the scans it replays at least as well: a false detection within
            # the noise of a post, applied under a wide prior, pulls the path off and the
            # posts seen after it are refused.
            again, self._replay_from = self._replay_from, None
            before = self._accepted_between(events, again, end)
            saved = self._snapshot()
            self.replay(events, again, end, -1)
            if self._accepted_between(events, again, end) < before:
                self._restore(saved)

    def _accepted_between(self, events: list, start: int, end: int) -> int:
        """Detections accepted over the scans events[start:end] this track applied."""
        total = 0
        for event in events[start:end]:
            if event.kind == _SCAN:
                total += self._outcome.get(event.key[2], {}).get(ACCEPTED, 0)
        return total

    def _snapshot(self) -> tuple:
        return (self._now, dict(self._after), dict(self._outcome), dict(self._unconfirmed),
                dict(self.counts), self.last_updates, self.last_densities, self.last_nis)

    def _restore(self, saved: tuple) -> None:
        (self._now, self._after, self._outcome, self._unconfirmed, self.counts,
         self.last_updates, self.last_densities, self.last_nis) = saved
        now = self._now
        self.filter.set_state(now.x, now.P, now.q_acc)

    def _following_odometry(self, events: list, position: int) -> Input:
        for event in events[position + 1:]:
            if event.kind == _ODOMETRY:
                return event
        raise AssertionError('a scan was applied that no odometry covers')

    def _process(self, events: list, position: int, new: bool) -> None:
        event = events[position]
        seq = event.key[2]
        now, ekf = self._now, self.filter
        dt = event.stamp - now.stamp
        if event.kind == _ODOMETRY:
            if self.config.motion_model == 'pose_increment':
                delta = between(now.odom_pose, event.pose)
            else:
                delta = event.twist * dt
            ekf.predict(delta, dt, count_as_step=True)
            odom_pose, twist = event.pose, event.twist
            lost, odom_stamp = now.lost, event.stamp
        else:
            odom_pose, twist, odom_stamp = now.odom_pose, now.twist, now.odom_stamp
            pose_noise = None
            if dt > 0.0:
                # Predict to the scan stamp along the motion the next odometry reports; that
                # odometry then contributes the rest of its increment, from this pose.
                following = self._following_odometry(events, position)
                if self.config.motion_model == 'pose_increment':
                    fraction = dt / (following.stamp - now.stamp)
                    delta = arc_fraction(between(odom_pose, following.pose), fraction)
                else:
                    delta = following.twist * dt
                ekf.predict(delta, dt, count_as_step=False)
                odom_pose = compose(odom_pose, delta)
                pose_noise = self._interpolation_variances(odom_stamp, event.stamp,
                                                           following.stamp)
            x_prior, q_acc = ekf.x, ekf.q_acc    # replaced, not changed, by the update
            seen = self._seen_around(events, position, odom_pose)
            updates, P_prior = self._update_scan(event, pose_noise, seen)
            if ekf.scan_informed:
                # The factor on Q learns from each scan once (not again when replayed), with
                # the prior the scan was applied with (widened by the interpolation's noise);
                # the accumulated noise is spent.
                if new:
                    ekf.learn_process_noise(x_prior, P_prior, q_acc, event.detections,
                                            updates)
                ekf.q_acc = np.zeros_like(ekf.q_acc)
            self._account(seq, updates, new)
            waiting = tuple(i for i, u in enumerate(updates) if u.status == AMBIGUOUS_POST
                            and u.reason.startswith(UNCONFIRMED))
            if waiting:
                self._unconfirmed[seq] = waiting
            else:
                self._unconfirmed.pop(seq, None)
            lost = self._lost_after(now.lost, updates, new)
            if new and self.collect:
                self.first_applied.append((event.stamp, tuple(updates)))
        self._now = _Checkpoint(event.stamp, ekf.x.copy(), ekf.P.copy(), odom_pose, twist,
                                lost, odom_stamp, ekf.q_acc.copy())
        self._after[seq] = self._now
        if new:
            self.took = True
            if event.kind == _SCAN:
                earliest = self._confirmed_before(events, position)
                if earliest is not None and (self._replay_from is None
                                             or earliest < self._replay_from):
                    self._replay_from = earliest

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

    # --- second sightings --------------------------------------------------------------------

    def _sightings(self, event: Input, odom_pose):
        """The scan's valid detections as points in odom: (indices, points (K, 2), their
        covariances (K, 2, 2) through the polar to Cartesian Jacobian, ranges (K,))."""
        z = np.asarray(event.detections, dtype=float).reshape(-1, 2)
        r, b = z[:, 0], z[:, 1]
        ok = np.isfinite(r) & np.isfinite(b) & (r > 0.0)
        index = np.flatnonzero(ok)
        r, b = r[ok], b[ok]
        angle = odom_pose[2] + b
        c, s = np.cos(angle), np.sin(angle)
        points = np.stack((odom_pose[0] + r * c, odom_pose[1] + r * s), axis=1)
        J = np.empty((len(r), 2, 2))                 # d(point) / d(range, bearing), odom
        J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1] = c, -r * s, s, r * c
        if event.covariances is None:
            R = np.broadcast_to(self.config.measurement_covariance, (len(r), 2, 2))
        else:
            R = np.asarray(event.covariances, dtype=float).reshape(-1, 2, 2)[ok]
        return index, points, np.einsum('kij,kjl,kml->kim', J, R, J), r

    def _around(self, events: list, position: int) -> list:
        """The other scans of this track within corroboration_window of events[position],
        before and after it, that it applied: (position, event, odom pose at its stamp)."""
        stamp, window = events[position].stamp, self.config.corroboration_window
        out = []
        for step in (-1, 1):
            j = position + step
            while 0 <= j < len(events) and abs(events[j].stamp - stamp) <= window:
                other = events[j]
                after = self._after.get(other.key[2])
                if other.kind == _SCAN and after is not None and self.owns(other):
                    out.append((j, other, after.odom_pose))
                j += step
        return out

    def _others(self, events: list, position: int) -> list:
        """_around's scans with their time from events[position] and their _sightings:
        (position, dt, odom pose, sightings), what _matching_scans compares with."""
        stamp = events[position].stamp
        return [(j, other.stamp - stamp, pose, self._sightings(other, pose))
                for j, other, pose in self._around(events, position)]

    def _matching_scans(self, point, C, r: float, pose, others) -> list:
        """Positions of the scans among others (_around's, with their _sightings) with a
        detection on the same point of odom: within the gate of both detections' noise and
        the odometry's own error in between (the process noise densities times the learned
        factor over the time and motion between them; the heading's error swings the point by
        r dtheta)."""
        config = self.config
        (qx, qy, qt), (kx, ky, kt) = config.noise_density, config.noise_per_distance
        factor = self.filter.noise.value
        found = []
        for position, stamp, other_pose, (_, p_other, C_other, _) in others:
            if not len(p_other):
                continue
            dt = abs(stamp)
            moved = math.hypot(pose[0] - other_pose[0], pose[1] - other_pose[1])
            turned = abs(math.remainder(pose[2] - other_pose[2], 2.0 * math.pi))
            drift = factor * (max(qx, qy) ** 2 * dt + max(kx, ky) ** 2 * moved
                              + (qt * qt * dt + kt * kt * turned) * r * r)
            S = C_other + C + drift * np.eye(2)
            d = p_other - point
            det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
            d2 = (S[:, 1, 1] * d[:, 0] ** 2 - 2.0 * S[:, 0, 1] * d[:, 0] * d[:, 1]
                  + S[:, 0, 0] * d[:, 1] ** 2) / det
            if np.any(d2 <= config.gate_threshold):
                found.append(position)
        return found

    def _seen_around(self, events: list, position: int, odom_pose):
        """For the scan events[position], applied at odom_pose: a function of a detection's
        index that says whether corroboration_sightings other scans of this track within
        corroboration_window of it, before or after, saw the same object (_matching_scans).
        The comparison is in odom, independent of the map pose: a wide prior, which puts a
        post in the gate of any detection, does not make two unrelated detections agree.
        Computed only when asked (a detection the filter finds risky), once per scan."""
        event = events[position]
        cache: dict = {}
        state: dict = {}

        def corroborated(i: int) -> bool:
            if i in cache:
                return cache[i]
            if not state:
                state['mine'] = self._sightings(event, odom_pose)
                state['others'] = self._others(events, position)
            index, points, C, r = state['mine']
            rows = np.flatnonzero(index == i)
            found = bool(rows.size) and len(self._matching_scans(
                points[rows[0]], C[rows[0]], float(r[rows[0]]), odom_pose,
                state['others'])) >= self.config.corroboration_sightings
            cache[i] = found
            return found

        return corroborated

    def _confirmed_before(self, events: list, position: int) -> Optional[int]:
        """After the first application of the scan events[position]: the position of the
        earliest scan before it, within corroboration_window, with a detection that waited
        for a second sighting and has its sightings now (this scan's among them), or None.
        The track then replays from there, so those detections inform the pose too instead of
        being lost (a landmark in view for a few scans would give little else)."""
        if not self._unconfirmed:
            return None
        stamp, window = events[position].stamp, self.config.corroboration_window
        needed = self.config.corroboration_sightings
        earliest = None
        k = position - 1
        while k >= 0 and stamp - events[k].stamp <= window:
            earlier = events[k]
            waiting = self._unconfirmed.get(earlier.key[2])
            after = self._after.get(earlier.key[2])
            if waiting and after is not None and self._waits_no_more(events, k, after.odom_pose,
                                                                     waiting, position, needed):
                earliest = k
            k -= 1
        return earliest

    def _waits_no_more(self, events, k, odom_pose, waiting, position, needed) -> bool:
        """A detection of scan events[k] among `waiting` has its sightings now, the scan at
        `position` among them."""
        index, points, C, r = self._sightings(events[k], odom_pose)
        others = self._others(events, k)
        for row, i in enumerate(index.tolist()):
            if i in waiting:
                matched = self._matching_scans(points[row], C[row], float(r[row]), odom_pose,
                                               others)
                if position in matched and len(matched) >= needed:
                    return True
        return False

    def _update_scan(self, event: Input, pose_noise, seen=None) -> tuple:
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
            return ekf.update_scan(event.detections, event.covariances, seen), P_prior
        x_prior, P_prior = ekf.x.copy(), ekf.P.copy()
        c, s = math.cos(x_prior[2]), math.sin(x_prior[2])
        rotation = np.array(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
        noise = rotation.dot(np.diag(pose_noise)).dot(rotation.T)      # map frame
        n = ekf.dim
        widened = P_prior.copy()
        widened[:3, :3] += noise
        ekf.set_state(x_prior, widened)
        updates = ekf.update_scan(event.detections, event.covariances, seen)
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
                self.counts['reacquisitions'] += 1
        return lost

    def _account(self, seq: int, updates: list, new: bool) -> None:
        """Counts follow the latest application of each buffered scan (a replay may change
        an outcome); the caller gets the results of its own scan."""
        outcome: dict = {}
        for update in updates:
            outcome[update.status] = outcome.get(update.status, 0) + 1
        before = self._outcome.get(seq, {})
        for status in _OUTCOMES:
            self.counts[status] += outcome.get(status, 0) - before.get(status, 0)
        self._outcome[seq] = outcome
        if new:
            self.last_updates = tuple(updates)
            self.last_densities = self.filter.scan_densities
            applied = [u.nis for u in updates if u.status == ACCEPTED]
            if applied:
                self.last_nis = applied[-1]

    def take_first_applied(self) -> tuple:
        applied, self.first_applied = tuple(self.first_applied), []
        return applied

    def forget(self, dropped: list) -> None:
        """The timeline dropped these inputs (oldest first): the base moves to the state
        after the last of them this track applied."""
        for event in dropped:
            seq = event.key[2]
            after = self._after.pop(seq, None)
            self._outcome.pop(seq, None)
            self._unconfirmed.pop(seq, None)
            if after is not None:
                self._base, self._base_key = after, event.key


class Timeline:
    """The inputs, once, in stamp order, and the tracks they are applied to (given with
    each call, so the owner decides which tracks live). See the module doc."""

    def __init__(self, config: EkfConfig):
        self.config = config
        self.events: list = []       # applied (covered) inputs, in key order
        self.keys: list = []
        self.pending: list = []      # scans stamped after the newest odometry, in key order
        self.newest_odometry = -math.inf
        self.base_key = None         # the oldest key kept (None before any odometry)
        self._seq = 0

    def _key(self, stamp: float, kind: int) -> tuple:
        self._seq += 1
        return (stamp, kind, self._seq)

    @property
    def started(self) -> bool:
        return self.base_key is not None

    @property
    def latest_stamp(self) -> Optional[float]:
        """Stamp of the newest applied input (None before any)."""
        return self.keys[-1][0] if self.keys else None

    def newest_odometry_event(self) -> Optional[Input]:
        for event in reversed(self.events):
            if event.kind == _ODOMETRY:
                return event
        return None

    def odometry_at_or_before(self, stamp: float) -> Optional[tuple]:
        """(index, input) of the last odometry stamped at or before `stamp` (1 ns of slack),
        or None."""
        index = bisect.bisect(self.keys, (stamp + 1e-9, _SCAN + 1))
        for j in range(index - 1, -1, -1):
            if self.events[j].kind == _ODOMETRY:
                return j, self.events[j]
        return None

    def scans_after(self, index: int) -> frozenset:
        """Arrival numbers of the applied scans after events[index]: what a track anchored
        there and born now does not apply."""
        return frozenset(e.key[2] for e in self.events[index + 1:] if e.kind == _SCAN)

    def start_track(self, track: Track, index: int) -> None:
        """Anchor a new track at the odometry events[index] and bring it up to the newest
        input (the odometry after the anchor; not the scans already applied)."""
        track.anchor(self.events[index], self.scans_after(index))
        if index + 1 < len(self.events):
            track.replay(self.events, index + 1, len(self.events), -1)

    # --- inputs -----------------------------------------------------------------------------

    def add_odometry(self, t: float, pose, twist, tracks) -> tuple:
        """Insert checked odometry; (accepted, reason, late). Unanchored tracks anchor at it."""
        if self.base_key is None:
            self.base_key = self._key(t, _ODOMETRY)
            event = Input(self.base_key, _ODOMETRY, pose=pose, twist=twist)
            self.events.append(event)
            self.keys.append(event.key)
            self.newest_odometry = t
            for track in tracks:
                if not track.initialized:
                    self.start_track(track, 0)
            return True, '', False
        key = self._key(t, _ODOMETRY)
        if key < self.base_key or (t == self.base_key[0] and self.base_key[1] == _ODOMETRY):
            return False, (f'odometry stamp {t:.9f} s is not newer than the buffer (starts at '
                           f'{self.base_key[0]:.9f} s)'), False
        index = bisect.bisect(self.keys, key)
        if index > 0 and self.keys[index - 1][:2] == (t, _ODOMETRY):
            return False, f'odometry stamp {t:.9f} s already received', False
        event = Input(key, _ODOMETRY, pose=pose, twist=twist)
        self.newest_odometry = max(self.newest_odometry, t)
        waiting = [track for track in tracks if not track.initialized]
        late = self._insert(index, event, tracks)
        for track in waiting:          # the first odometry they are given anchors them
            self.start_track(track, self.keys.index(key))
        return True, '', late

    def add_scan(self, t: float, detections, covariances, tracks) -> tuple:
        """Insert a checked scan at stamp t (the caller placed 'arrival' scans at the latest
        stamp); (accepted, reason, late, pending). Stamped after the newest odometry: held."""
        if t > self.newest_odometry + self.config.buffer_duration:
            # Odometry that far behind is not coming (or would not be kept for it).
            return False, (f'scan stamp {t:.9f} s is more than buffer_duration ahead of the '
                           f'newest odometry ({self.newest_odometry:.9f} s)'), False, False
        key = self._key(t, _SCAN)
        if key < self.base_key:
            return False, (f'scan stamp {t:.9f} s is older than the buffer (starts at '
                           f'{self.base_key[0]:.9f} s)'), False, False
        event = Input(key, _SCAN, detections=detections, covariances=covariances)
        if t > self.newest_odometry:
            bisect.insort(self.pending, event, key=lambda e: e.key)
            return True, '', False, True
        late = self._insert(bisect.bisect(self.keys, key), event, tracks)
        return True, '', late, False

    def ready(self) -> bool:
        """A held scan the odometry now covers."""
        return bool(self.pending) and self.pending[0].stamp <= self.newest_odometry

    def release(self, tracks) -> Input:
        """Insert the oldest held scan the odometry covers (a late insertion)."""
        event = self.pending.pop(0)
        self._insert(bisect.bisect(self.keys, event.key), event, tracks)
        return event

    def _insert(self, index: int, event: Input, tracks) -> bool:
        """Insert the input at its place and let every track rewind to before it and replay
        the newer inputs; True when newer inputs had to be replayed (late)."""
        late = index < len(self.events)
        self.events.insert(index, event)
        self.keys.insert(index, event.key)
        end, seq = len(self.events), event.key[2]
        for track in tracks:
            track.took = False
            if track.initialized and track.owns(event):
                track.replay(self.events, index, end, seq)
        self._trim(tracks)
        return late

    def _trim(self, tracks) -> None:
        """Forget inputs older than buffer_duration before the newest one (the newest and the
        held scans are always kept)."""
        cutoff = self.keys[-1][0] - self.config.buffer_duration
        drop = 0
        while drop < len(self.keys) - 1 and self.keys[drop][0] < cutoff:
            drop += 1
        if drop:
            dropped = self.events[:drop]
            self.base_key = self.keys[drop - 1]
            del self.events[:drop]
            del self.keys[:drop]
            for track in tracks:
                track.forget(dropped)


class EkfLocalizer:
    """The plain filter: a timeline with one track, fed by stamped odometry and scans; see
    the module doc.

    initial_pose: (x [m], y [m], theta [rad]) of base_link in map at the first odometry
    message (the node composes map->odom with odom->base_link); required, no origin default.
    """

    def __init__(self, config: EkfConfig, initial_pose, initial_covariance=None, posts=None):
        self.config = config
        self.filter = LandmarkEkf(config, initial_pose, initial_covariance, posts)
        self.track = Track(config, self.filter)
        self.track.collect = True
        self.timeline = Timeline(config)
        self._counts = dict(odometry_accepted=0, odometry_refused=0, odometry_late=0,
                            scans_applied=0, scans_late=0, scans_dropped=0, scans_refused=0)

    # --- state ------------------------------------------------------------------------------

    def reset(self, pose, covariance=None) -> None:
        """Start again from pose (map) at the next odometry message; forgets the buffer,
        keeps the map and the counters. Raises ConfigError on an invalid pose/covariance."""
        self.filter.reset(pose, covariance)
        self.track.restart()
        self.timeline = Timeline(self.config)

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
        return self.track.initialized

    @property
    def stamp(self) -> Optional[float]:
        """Stamp [s] of the current estimate (None before the first odometry): the newest
        odometry's, or a scan's at that same stamp; never ahead of the odometry."""
        return self.track.stamp

    @property
    def pending_scans(self) -> int:
        """Scans received but stamped after the newest odometry: applied once it covers them."""
        return len(self.timeline.pending)

    pose = property(lambda self: self.track.pose, doc=Track.pose.__doc__)
    covariance = property(lambda self: self.track.covariance, doc=Track.covariance.__doc__)
    scales = property(lambda self: self.track.scales, doc=Track.scales.__doc__)
    scale_covariance = property(lambda self: self.track.scale_covariance,
                                doc=Track.scale_covariance.__doc__)
    reacquisitions = property(lambda self: self.track.reacquisitions)

    def map_to_odom(self) -> Optional[np.ndarray]:
        """The map->odom correction (x, y, theta) implied by the estimate: pose (+) odom^-1."""
        return self.track.map_to_odom()

    @property
    def counters(self) -> LocalizerCounters:
        counts = self.track.counts
        return LocalizerCounters(**self._counts, **{status: counts[status]
                                                    for status in _OUTCOMES},
                                 reacquisitions=counts['reacquisitions'],
                                 last_nis=self.track.last_nis)

    def on_odometry(self, stamp, pose, twist) -> StepResult:
        """Odometry at header stamp [s]: pose (x, y, theta) of base_link in odom and twist
        (vx, vy, wz) in base_link. Predicts the filter to the stamp."""
        t = _finite_stamp(stamp)
        pose_array = _finite_vector(pose, 3)
        twist_array = _finite_vector(twist, 3)
        if t is None or pose_array is None or twist_array is None:
            return self._refuse('odometry_refused', 'odometry stamp, pose and twist must be '
                                                    'finite (3 numbers each)')
        tracks = (self.track,)
        accepted, reason, late = self.timeline.add_odometry(t, pose_array, twist_array, tracks)
        if not accepted:
            return self._refuse('odometry_refused', reason)
        self._counts['odometry_accepted'] += 1
        if late:
            self._counts['odometry_late'] += 1
        while self.timeline.ready():
            self.timeline.release(tracks)
        return StepResult(True, late=late, scans=self.track.take_first_applied())

    def on_landmarks(self, stamp, detections, covariances=None) -> StepResult:
        """A scan's detections at header stamp [s]: (M, 2) of (range [m], bearing [rad]) in
        base_link, and optionally (M, 2, 2) covariances (used with measurement_noise
        'detector'). Applied at the stamp; sequential updates in the given order."""
        t = _finite_stamp(stamp)
        if t is None:
            return self._refuse('scans_refused', f'scan stamp must be finite, got {stamp!r}')
        try:
            detections = np.asarray(detections, dtype=float).reshape(-1, 2)
        except (TypeError, ValueError):
            return self._refuse('scans_refused',
                                'detections must be an (M, 2) array of (range, bearing)')
        if covariances is not None:
            try:
                covariances = np.asarray(covariances, dtype=float).reshape(-1, 2, 2)
            except (TypeError, ValueError):
                return self._refuse('scans_refused', 'covariances must be an (M, 2, 2) array')
            if len(covariances) != len(detections):
                return self._refuse('scans_refused', f'{len(covariances)} covariances for '
                                                     f'{len(detections)} detections')
        if not self.has_map:
            return self._refuse('scans_refused', 'no map of posts yet')
        if not self.track.initialized:
            return self._refuse('scans_dropped', 'no odometry yet: the initial pose has no '
                                                 'stamp')
        if len(detections) == 0:
            return StepResult(True)   # nothing to learn; not worth a rewind
        arrival = self.config.scan_timing == 'arrival'
        if arrival:
            # The seed: applied to the latest state, whatever its stamp.
            latest = self.track.stamp
            late, t = t < latest, latest
        self.track.last_updates, self.track.last_densities = (), None
        accepted, reason, replayed, pending = self.timeline.add_scan(
            t, detections, covariances, (self.track,))
        if not accepted:
            return self._refuse('scans_dropped', reason)
        if not arrival:
            late = replayed
        self._counts['scans_applied'] += 1
        if late:
            self._counts['scans_late'] += 1
        return StepResult(True, late=late, updates=self.track.last_updates,
                          densities=self.track.last_densities, pending=pending,
                          scans=self.track.take_first_applied())

    def _refuse(self, counter: str, reason: str) -> StepResult:
        self._counts[counter] += 1
        return StepResult(False, reason)
