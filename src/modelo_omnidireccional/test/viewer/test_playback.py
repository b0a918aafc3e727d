"""The bag stream's clock and the time broadcast's throttle (no DDS)."""
import pytest

from modelo_omnidireccional.viewer.server import PlaybackClock, TimeThrottle, ViewerError

S = 1_000_000_000


def test_messages_are_due_at_bag_time_over_speed():
    clock = PlaybackClock(start_ns=10 * S, speed=2.0)
    clock.start(wall=100.0)
    assert clock.due(10 * S) == 100.0
    assert clock.due(14 * S) == pytest.approx(102.0)
    assert clock.now_ns(101.0) == 12 * S


def test_a_pause_freezes_bag_time_and_resuming_does_not_jump():
    clock = PlaybackClock(start_ns=0)
    clock.start(wall=0.0)
    clock.set_paused(True, wall=3.0)
    assert clock.now_ns(50.0) == 3 * S
    clock.set_paused(False, wall=50.0)
    assert clock.now_ns(51.0) == 4 * S
    assert clock.due(5 * S) == pytest.approx(52.0)


def test_a_speed_change_keeps_the_current_bag_time():
    clock = PlaybackClock(start_ns=0)
    clock.start(wall=0.0)
    clock.set_speed(4.0, wall=2.0)
    assert clock.now_ns(2.0) == 2 * S
    assert clock.now_ns(3.0) == 6 * S


def test_a_seek_restarts_from_the_requested_time():
    clock = PlaybackClock(start_ns=0)
    clock.start(wall=0.0)
    clock.seek(30 * S, wall=5.0)
    assert clock.now_ns(6.0) == 31 * S


def test_the_speed_must_be_positive():
    with pytest.raises(ViewerError):
        PlaybackClock(start_ns=0, speed=0.0)


def test_time_broadcasts_are_throttled_and_follow_a_clock_that_goes_back():
    throttle = TimeThrottle(period_ns=50)
    assert [throttle.due(t) for t in (0, 10, 49, 50, 60, 120, 5)] == \
        [True, False, False, True, False, True, True]
