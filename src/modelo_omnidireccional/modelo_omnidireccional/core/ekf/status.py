"""The localization status: pure functions of what the hypothesis bank says, each decision
written once (GlobalLocalizer calls them; the tests check them from tables).

    INITIALIZING  no pose yet (no scan fixed one, or a single hypothesis not yet confirmed)
    LOCALIZED     one hypothesis, confirmed, consistent with the scans
    DEGRADED      localized, but few posts in view, a large covariance, an inconsistent scan
                  or a windowed NIS above its bound: published, flagged
    AMBIGUOUS     several hypotheses fit about equally well: none is published
    LOST          was localized, and no hypothesis is confirmed now (a kidnapping): the
                  search runs on every scan until one is

A pose is published only while LOCALIZED or DEGRADED.

Confirmation (``confirms``): a hypothesis alone in the bank, vetted, consistent for
confirm_scans scans, having matched min_posts_to_confirm distinct posts (posts closer together
than the sensor's noise count as one) in one scan, or run_posts_to_confirm (> 0) distinct
posts over its consistent run while alone, from the scans it explained whole; or, with
confirm_views > 0, posts from that many viewpoints. It loses it (``unconfirms``) when
inconsistent for lost_after_scans scans, or when its position std exceeds lost_position_std
(> 0; 0: never on the covariance alone).

Re-confirmation (``lapses``, ``lapse_ends``): a confirmed hypothesis alone in the bank that
loses its confirmation through inconsistent scans (a burst of wheel slip the filter's Q did
not cover, a post moved where the map has it) is *lapsed*: the same track, refuted for a
moment, not a new pose found by the search. While it stays alone and its evidence recovers,
it is confirmed again after confirm_scans consistent scans that matched reconfirm_posts (> 0)
distinct posts, one or two a scan, without waiting for a search (which needs two detections
in a scan) or for min_posts_to_confirm posts in one scan: no rival has appeared, and one
away from the track would need the robot to jump. A rival in the bank, or lost_after_scans
further inconsistent scans (the evidence keeps saying it is wrong), end the lapse; the
hypothesis is then confirmed only as a new one is.
"""
from __future__ import annotations

from typing import NamedTuple

INITIALIZING = 'INITIALIZING'
LOCALIZED = 'LOCALIZED'
DEGRADED = 'DEGRADED'
AMBIGUOUS = 'AMBIGUOUS'
LOST = 'LOST'
STATUSES = (INITIALIZING, LOCALIZED, DEGRADED, AMBIGUOUS, LOST)
PUBLISHED_STATUSES = (LOCALIZED, DEGRADED)


class StatusLimits(NamedTuple):
    """The thresholds of the decisions (GlobalLocalizerConfig's, the DEGRADED ones in metres
    and radians: sigmas times the sensor's noise)."""
    confirm_scans: int
    min_posts_to_confirm: int
    confirm_views: int
    lost_after_scans: int
    lost_position_std: float        # [m]; 0: off
    degraded_min_posts: int
    degraded_position_std: float    # [m]
    degraded_yaw_std: float         # [rad]
    run_posts_to_confirm: int = 0   # distinct posts over a lone consistent run; 0: off
    reconfirm_posts: int = 0        # distinct posts that re-confirm a lapsed one; 0: off


class Standing(NamedTuple):
    """What the decisions read of one hypothesis."""
    vetted: bool
    confirmed: bool
    consistent_run: int             # consecutive consistent scans since vetted
    inconsistent_run: int           # consecutive inconsistent scans
    most_posts: int                 # most posts matched in one scan since vetted
    views: int                      # viewpoints with posts matched since vetted
    position_std: float             # largest position std [m]
    yaw_std: float                  # [rad]
    run_posts: int = 0              # distinct posts over its consistent run while alone
    lapsed: bool = False            # lost its confirmation alone, by inconsistent scans


def lost_by_covariance(position_std: float, limits: StatusLimits) -> bool:
    return limits.lost_position_std > 0.0 and position_std > limits.lost_position_std


def unconfirms(h: Standing, limits: StatusLimits) -> bool:
    """A confirmed hypothesis loses its confirmation (it must be vetted and confirmed again
    before it is published)."""
    return h.confirmed and (h.inconsistent_run >= limits.lost_after_scans
                            or lost_by_covariance(h.position_std, limits))


def lapses(h: Standing, alone: bool, limits: StatusLimits) -> bool:
    """A hypothesis that ``unconfirms`` is lapsed (re-confirmed by reconfirm_posts): alone, and
    by inconsistent scans, not by its covariance."""
    return (limits.reconfirm_posts > 0 and alone and h.confirmed
            and h.inconsistent_run >= limits.lost_after_scans
            and not lost_by_covariance(h.position_std, limits))


def lapse_ends(h: Standing, alone: bool, limits: StatusLimits) -> bool:
    """A lapsed hypothesis is one like any other again: a rival is in the bank, or
    lost_after_scans more scans (2 x lost_after_scans in a row) were inconsistent."""
    return h.lapsed and (not alone or h.inconsistent_run >= 2 * limits.lost_after_scans)


def confirms(h: Standing, alone: bool, limits: StatusLimits) -> bool:
    """An unconfirmed hypothesis becomes confirmed (a lapsed one re-confirmed)."""
    if (alone and h.lapsed and not h.confirmed and 0 < limits.reconfirm_posts <= h.run_posts
            and h.consistent_run >= limits.confirm_scans):
        return True
    return (alone and not h.confirmed and h.vetted
            and h.consistent_run >= limits.confirm_scans
            and (h.most_posts >= limits.min_posts_to_confirm
                 or 0 < limits.run_posts_to_confirm <= h.run_posts
                 or 0 < limits.confirm_views <= h.views))


def degraded(h: Standing, scanned: bool, window_posts: int, consistent: bool,
             nis_above_bound: bool, limits: StatusLimits) -> bool:
    """A published pose is flagged: few posts matched over the window or an inconsistent
    last scan (when a scan reached it), a covariance beyond the DEGRADED limits, or the
    windowed NIS above its bound."""
    return ((scanned and (window_posts < limits.degraded_min_posts or not consistent))
            or h.position_std > limits.degraded_position_std
            or h.yaw_std > limits.degraded_yaw_std
            or nis_above_bound)


def after_scan(hypotheses: int, confirmed: bool, ever_localized: bool,
               is_degraded: bool) -> str:
    """The status once a scan has been taken and the bank pruned: hypotheses in the bank,
    whether the lone one is confirmed, whether a pose was ever published, and ``degraded``
    of the lone confirmed one."""
    if hypotheses > 1:
        return AMBIGUOUS
    if hypotheses == 0 or not confirmed:
        return LOST if ever_localized else INITIALIZING
    return DEGRADED if is_degraded else LOCALIZED


def between_scans(status: str, hypotheses: int, position_std: float,
                  limits: StatusLimits) -> str:
    """The status after an odometry message: a published lone pose follows its growing
    covariance (DEGRADED, then LOST if lost_position_std is set); anything else stays."""
    if status not in PUBLISHED_STATUSES or hypotheses != 1:
        return status
    if lost_by_covariance(position_std, limits):
        return LOST
    if position_std > limits.degraded_position_std:
        return DEGRADED
    return status
