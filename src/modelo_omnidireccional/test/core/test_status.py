"""The localization status (core/ekf/status.py), decision by decision, from tables."""
import pytest

from modelo_omnidireccional.core.ekf import status as s
from modelo_omnidireccional.core.ekf.status import (AMBIGUOUS, DEGRADED, INITIALIZING,
                                                    LOCALIZED, LOST, Standing, StatusLimits)

LIMITS = StatusLimits(confirm_scans=3, min_posts_to_confirm=3, confirm_views=0,
                      lost_after_scans=3, lost_position_std=0.0, degraded_min_posts=2,
                      degraded_position_std=0.05, degraded_yaw_std=0.05)
WITH_VIEWS = LIMITS._replace(confirm_views=4)
WITH_LOST_STD = LIMITS._replace(lost_position_std=0.5)
WITH_RUN = LIMITS._replace(run_posts_to_confirm=4)
WITH_LAPSE = LIMITS._replace(reconfirm_posts=2)


def standing(vetted=True, confirmed=False, consistent_run=0, inconsistent_run=0, most_posts=0,
             views=0, position_std=0.01, yaw_std=0.01, run_posts=0, lapsed=False):
    return Standing(vetted, confirmed, consistent_run, inconsistent_run, most_posts, views,
                    position_std, yaw_std, run_posts, lapsed)


@pytest.mark.parametrize('h, alone, limits, expected', [
    (standing(consistent_run=3, most_posts=3), True, LIMITS, True),
    (standing(consistent_run=3, most_posts=3), False, LIMITS, False),          # not alone
    (standing(vetted=False, consistent_run=3, most_posts=3), True, LIMITS, False),
    (standing(consistent_run=2, most_posts=3), True, LIMITS, False),           # too few scans
    (standing(consistent_run=3, most_posts=2), True, LIMITS, False),           # two posts
    (standing(consistent_run=3, most_posts=2, views=4), True, LIMITS, False),  # views off
    (standing(consistent_run=3, most_posts=2, views=4), True, WITH_VIEWS, True),
    (standing(consistent_run=3, most_posts=2, views=3), True, WITH_VIEWS, False),
    (standing(confirmed=True, consistent_run=9, most_posts=9), True, LIMITS, False),  # already
    (standing(consistent_run=3, most_posts=2, run_posts=4), True, LIMITS, False),  # run off
    (standing(consistent_run=3, most_posts=2, run_posts=4), True, WITH_RUN, True),
    (standing(consistent_run=3, most_posts=2, run_posts=3), True, WITH_RUN, False),
    (standing(consistent_run=3, most_posts=2, run_posts=4), False, WITH_RUN, False),  # rivals
    # A lapsed hypothesis (not vetted: no search since) re-confirmed by two distinct posts.
    (standing(vetted=False, lapsed=True, consistent_run=3, run_posts=2), True, WITH_LAPSE, True),
    (standing(vetted=False, lapsed=True, consistent_run=3, run_posts=1), True, WITH_LAPSE,
     False),                                                                   # one post
    (standing(vetted=False, lapsed=True, consistent_run=2, run_posts=2), True, WITH_LAPSE,
     False),                                                                   # too few scans
    (standing(vetted=False, lapsed=True, consistent_run=3, run_posts=2), False, WITH_LAPSE,
     False),                                                                   # a rival
    (standing(vetted=False, lapsed=True, consistent_run=3, run_posts=2), True, LIMITS, False),
    (standing(vetted=False, lapsed=False, consistent_run=3, run_posts=2), True, WITH_LAPSE,
     False),                                                                   # not lapsed
])
def test_confirmation(h, alone, limits, expected):
    assert s.confirms(h, alone, limits) is expected


@pytest.mark.parametrize('h, limits, expected', [
    (standing(confirmed=True, inconsistent_run=2), LIMITS, False),
    (standing(confirmed=True, inconsistent_run=3), LIMITS, True),
    (standing(confirmed=False, inconsistent_run=9), LIMITS, False),            # nothing to lose
    (standing(confirmed=True, position_std=9.0), LIMITS, False),               # std alone: no
    (standing(confirmed=True, position_std=0.49), WITH_LOST_STD, False),
    (standing(confirmed=True, position_std=0.51), WITH_LOST_STD, True),
])
def test_losing_the_confirmation(h, limits, expected):
    assert s.unconfirms(h, limits) is expected


@pytest.mark.parametrize('h, alone, limits, expected', [
    (standing(confirmed=True, inconsistent_run=3), True, WITH_LAPSE, True),
    (standing(confirmed=True, inconsistent_run=3), False, WITH_LAPSE, False),  # among rivals
    (standing(confirmed=True, inconsistent_run=3), True, LIMITS, False),       # off
    (standing(confirmed=True, inconsistent_run=2), True, WITH_LAPSE, False),   # not refuted
    (standing(confirmed=False, inconsistent_run=3), True, WITH_LAPSE, False),  # never confirmed
    # Refuted by its covariance, not by the scans: not a lapse.
    (standing(confirmed=True, inconsistent_run=3, position_std=0.6),
     True, WITH_LAPSE._replace(lost_position_std=0.5), False),
])
def test_a_refuted_pose_lapses(h, alone, limits, expected):
    assert s.lapses(h, alone, limits) is expected


@pytest.mark.parametrize('h, alone, expected', [
    (standing(vetted=False, lapsed=True, inconsistent_run=5), True, False),
    (standing(vetted=False, lapsed=True, inconsistent_run=6), True, True),    # still refuted
    (standing(vetted=False, lapsed=True), False, True),                       # a rival appeared
    (standing(vetted=False, lapsed=False, inconsistent_run=9), True, False),  # nothing to end
])
def test_the_lapse_ends(h, alone, expected):
    assert s.lapse_ends(h, alone, WITH_LAPSE) is expected


@pytest.mark.parametrize('h, scanned, window_posts, consistent, nis_high, expected', [
    (standing(), True, 2, True, False, False),
    (standing(), True, 1, True, False, True),           # few posts over the window
    (standing(), False, 0, True, False, False),         # no scan reached it: posts not judged
    (standing(), True, 5, False, False, True),          # an inconsistent scan
    (standing(), True, 5, True, True, True),            # windowed NIS above its bound
    (standing(position_std=0.051), True, 5, True, False, True),
    (standing(yaw_std=0.051), True, 5, True, False, True),
])
def test_degraded(h, scanned, window_posts, consistent, nis_high, expected):
    assert s.degraded(h, scanned, window_posts, consistent, nis_high, LIMITS) is expected


@pytest.mark.parametrize('hypotheses, confirmed, ever, is_degraded, expected', [
    (0, False, False, False, INITIALIZING),
    (0, False, True, False, LOST),
    (1, False, False, False, INITIALIZING),
    (1, False, True, False, LOST),
    (1, True, True, False, LOCALIZED),
    (1, True, True, True, DEGRADED),
    (2, False, False, False, AMBIGUOUS),
    (3, True, True, False, AMBIGUOUS),                  # several: never published
])
def test_status_after_a_scan(hypotheses, confirmed, ever, is_degraded, expected):
    assert s.after_scan(hypotheses, confirmed, ever, is_degraded) == expected


@pytest.mark.parametrize('status, hypotheses, std, limits, expected', [
    (LOCALIZED, 1, 0.01, LIMITS, LOCALIZED),
    (LOCALIZED, 1, 0.06, LIMITS, DEGRADED),             # the covariance grows between scans
    (DEGRADED, 1, 0.01, LIMITS, DEGRADED),              # only a scan makes it LOCALIZED again
    (LOCALIZED, 1, 9.0, LIMITS, DEGRADED),              # no LOST on the covariance alone
    (LOCALIZED, 1, 0.6, WITH_LOST_STD, LOST),
    (AMBIGUOUS, 2, 9.0, WITH_LOST_STD, AMBIGUOUS),
    (LOST, 1, 0.01, LIMITS, LOST),
    (INITIALIZING, 1, 0.01, LIMITS, INITIALIZING),
])
def test_status_between_scans(status, hypotheses, std, limits, expected):
    assert s.between_scans(status, hypotheses, std, limits) == expected
