"""One timeline of the inputs feeding several tracks (core/ekf/timeline.py): each input kept
once, each track checkpointed per input it applied, late inputs rewinding every track to the
in-order result, tracks born later, scans held for odometry and released one at a time; and
the global layer's bounded search log."""
import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import EkfConfig, measurement_model
from modelo_omnidireccional.core.ekf.filter import LandmarkEkf
from modelo_omnidireccional.core.ekf.global_localizer import SearchLog
from modelo_omnidireccional.core.ekf.search import ScannerModel
from modelo_omnidireccional.core.ekf.timeline import EkfLocalizer, Timeline, Track
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim import DEFAULT_POSTS

POSTS = np.array(DEFAULT_POSTS, dtype=float)
CONFIG = EkfConfig()
STARTS = ((0.3, -0.2, 0.4), (0.32, -0.18, 0.41))


def inputs(seed, steps=40, twist=(0.2, 0.05, 0.15)):
    """[('odom', t, pose, twist) | ('scan', t, z)] of a robot with exact odometry; a scan of
    the visible posts (the EKF's noise) at every second odometry stamp."""
    rng = np.random.default_rng(seed)
    std = np.sqrt(np.diag(CONFIG.measurement_covariance))
    truth, odom, out = np.array(STARTS[0]), np.zeros(3), []
    twist = np.asarray(twist, dtype=float)
    for k in range(1, steps + 1):
        t = round(0.05 * k, 9)
        truth, odom = compose(truth, twist * 0.05), compose(odom, twist * 0.05)
        out.append(('odom', t, odom.copy(), twist))
        if k % 2 == 0:
            seen = np.flatnonzero(ScannerModel().visible(truth, POSTS))
            z = np.array([measurement_model(truth, POSTS[j]) for j in seen]).reshape(-1, 2)
            out.append(('scan', t, z + rng.standard_normal(z.shape) * std))
    return out


def feed_timeline(timeline, tracks, events):
    for event in events:
        if event[0] == 'odom':
            assert timeline.add_odometry(event[1], event[2], event[3], tracks)[0]
            while timeline.ready():
                timeline.release(tracks)
        else:
            assert timeline.add_scan(event[1], event[2], None, tracks)[0]


def in_order(start, events):
    localizer = EkfLocalizer(CONFIG, start, posts=POSTS)
    for event in sorted(events, key=lambda e: (e[1], e[0] == 'scan')):
        if event[0] == 'odom':
            localizer.on_odometry(*event[1:])
        else:
            localizer.on_landmarks(*event[1:])
    return localizer


def tracks_at(starts):
    return [Track(CONFIG, LandmarkEkf(CONFIG, start, posts=POSTS)) for start in starts]


@pytest.mark.parametrize('seed', range(3))
def test_a_late_scan_rewinds_every_track_to_its_in_order_result(seed):
    events = inputs(seed)
    scans = [i for i, e in enumerate(events) if e[0] == 'scan']
    late = scans[len(scans) // 2]
    shuffled = events[:late] + events[late + 1:late + 7] + [events[late]] + events[late + 7:]
    timeline, tracks = Timeline(CONFIG), tracks_at(STARTS)
    feed_timeline(timeline, tracks, shuffled)
    for track, start in zip(tracks, STARTS):
        reference = in_order(start, events)
        np.testing.assert_array_equal(track.filter.x, reference.filter.x)
        np.testing.assert_array_equal(track.filter.P, reference.filter.P)
        assert track.stamp == reference.stamp == events[-1][1]
    # Each input once (the last buffer_duration of them), whatever the number of tracks;
    # each track a checkpoint per input, not a copy of it.
    kept = [e for e in events if e[1] >= events[-1][1] - CONFIG.buffer_duration]
    assert len(kept) - 1 <= len(timeline.events) <= len(kept) < len(events)
    assert len({e.key for e in timeline.events}) == len(timeline.events)
    for track in tracks:
        assert set(track._after) == {e.key[2] for e in timeline.events}
        assert not any(hasattr(c, 'detections') for c in track._after.values())


def test_scans_held_for_odometry_are_released_one_at_a_time_in_stamp_order():
    events = inputs(seed=4, steps=12)
    timeline, (track,) = Timeline(CONFIG), tracks_at(STARTS[:1])
    feed_timeline(timeline, [track], events[:3])             # odometry 1, 2 and the scan at 2
    # Two scans stamped after the newest odometry (2 and 3 intervals ahead), out of order.
    z = events[2][2]
    for t in (0.2, 0.15):
        accepted, _, _, pending = timeline.add_scan(t, z, None, [track])
        assert accepted and pending
    assert [e.stamp for e in timeline.pending] == [0.15, 0.2] and not timeline.ready()
    timeline.add_odometry(0.2, compose(events[0][2], (0.0, 0.0, 0.0)), events[0][3], [track])
    released = []
    while timeline.ready():
        released.append(timeline.release([track]).stamp)
        assert track.took                                    # each applied as it is released
    assert released == [0.15, 0.2] and timeline.pending == []


def test_a_track_born_later_applies_the_later_inputs_not_the_scans_before_its_birth():
    events = inputs(seed=5, steps=10)
    timeline, (old,) = Timeline(CONFIG), tracks_at(STARTS[:1])
    feed_timeline(timeline, [old], events)
    index, anchor = timeline.odometry_at_or_before(0.3)
    assert anchor.stamp == 0.3 and timeline.events[index + 1].kind == 1    # the scan at 0.3
    young = tracks_at(STARTS[1:])[0]
    timeline.start_track(young, index)
    assert events[-1][0] == 'scan' and young.stamp == timeline.newest_odometry == events[-2][1]
    skipped = [e for e in timeline.events[index + 1:] if e.kind == 1]
    assert skipped and not any(e.key[2] in young._after for e in skipped)
    assert all(e.key[2] in young._after for e in timeline.events[index + 1:] if e.kind == 0)
    # Older inputs are not its own; newer ones are applied to both.
    assert not young.owns(timeline.events[0])
    t = round(events[-1][1] + 0.05, 9)
    timeline.add_odometry(t, compose(events[-2][2], (0.01, 0.0, 0.0)), events[0][3],
                          [old, young])
    scan = inputs(seed=5, steps=12)[-1]
    assert timeline.add_scan(t, scan[2], None, [old, young])[0]
    assert old.took and young.took and young.stamp == old.stamp == t


def test_the_search_log_keeps_the_latest_searches_in_order_in_a_fixed_array():
    log = SearchLog(4)
    assert len(log) == 0 and log.array().shape == (0, 3)
    for k in range(10):
        log.append((float(k), 0.1 * k, 0.01 * k))
        assert len(log) == min(k + 1, 4)
    np.testing.assert_array_equal(log.array()[:, 0], [6.0, 7.0, 8.0, 9.0])
    assert log._rows.shape == (4, 3)                          # allocated once
