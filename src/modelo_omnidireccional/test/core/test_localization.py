"""The one interface to the localization (core/ekf/localization.py): the global layer and the
plain filter behind the same calls, and every input counted once, whatever happens to the
hypotheses behind it."""
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import ACCEPTED, EkfConfig, measurement_model
from modelo_omnidireccional.core.ekf.global_localizer import (INITIALIZING, LOCALIZED,
                                                              GlobalLocalizerConfig)
from modelo_omnidireccional.core.ekf.localization import COUNTER_KEYS, Localization
from modelo_omnidireccional.core.ekf.search import ScannerModel
from modelo_omnidireccional.core.errors import ConfigError
from modelo_omnidireccional.core.geometry import compose
from modelo_omnidireccional.sim import DEFAULT_POSTS

POSTS = np.array(DEFAULT_POSTS, dtype=float)
START = np.array([0.3, -0.2, 0.4])
UPDATES = ('accepted', 'rejected', 'ambiguous', 'invalid')


def inputs(seed, seconds=8.0, twist=(0.15, 0.05, 0.1)):
    """Odometry at 20 Hz (exact) and a scan of the visible posts with the EKF's noise at every
    second odometry stamp: [('odom', t, pose, twist) | ('scan', t, z)]."""
    rng = np.random.default_rng(seed)
    std = np.sqrt(np.diag(EkfConfig().measurement_covariance))
    truth, odom, events = START.copy(), np.zeros(3), []
    twist = np.asarray(twist, dtype=float)
    for k in range(1, int(round(seconds / 0.05)) + 1):
        t = round(0.05 * k, 9)
        truth, odom = compose(truth, twist * 0.05), compose(odom, twist * 0.05)
        events.append(('odom', t, odom.copy(), twist))
        if k % 2 == 0:
            seen = np.flatnonzero(ScannerModel().visible(truth, POSTS))
            z = np.array([measurement_model(truth, POSTS[j]) for j in seen]).reshape(-1, 2)
            events.append(('scan', t, z + rng.standard_normal(z.shape) * std))
    return events


def feed(localization, events):
    """Every event in order; returns the outcomes and the expected counts."""
    outcomes = []
    for event in events:
        if event[0] == 'odom':
            outcomes.append(localization.on_odometry(*event[1:]))
        else:
            outcomes.append(localization.on_landmarks(*event[1:]))
    return outcomes


def counted_updates(outcomes) -> dict:
    counts = dict.fromkeys(UPDATES, 0)
    for outcome in outcomes:
        for _, updates in outcome.scans:
            for u in updates:
                counts[{ACCEPTED: 'accepted'}.get(u.status, u.status)] += 1
    return counts


def make(kind, pose=START):
    if kind == 'plain':
        return Localization(EkfConfig(), POSTS, None, pose)
    return Localization(EkfConfig(), POSTS, GlobalLocalizerConfig(), pose)


@pytest.mark.parametrize('kind', ['plain', 'known', 'global'])
def test_every_input_is_counted_once(kind):
    """Odometry and scans counted one each, the updates of each scan once, whichever
    hypotheses are born (with a replay of the buffered odometry) or reported meanwhile."""
    events = inputs(seed=3)
    localization = make(kind, None if kind == 'global' else START)
    outcomes = feed(localization, events)
    counters = localization.counters()
    assert counters['odometry_accepted'] == sum(e[0] == 'odom' for e in events)
    assert counters['scans_applied'] == sum(e[0] == 'scan' and len(e[2]) > 0 for e in events)
    for key in ('odometry_refused', 'odometry_late', 'scans_late', 'scans_dropped',
                'scans_refused'):
        assert counters[key] == 0, key
    expected = counted_updates(outcomes)
    assert {key: counters[key] for key in UPDATES} == expected
    assert expected['accepted'] > 100          # the filter did see the posts
    assert localization.status == LOCALIZED and localization.published
    assert set(counters) == set(COUNTER_KEYS) | {'last_nis'}


@pytest.mark.parametrize('kind', ['plain', 'known', 'global'])
def test_a_scan_waiting_for_odometry_counts_on_arrival_and_its_updates_when_applied(kind):
    events = inputs(seed=5, seconds=4.0)
    localization = make(kind, None if kind == 'global' else START)
    feed(localization, events[:-2])        # up to odometry k-1; odometry k held back
    odom, scan = events[-2:]
    assert odom[0] == 'odom' and scan[0] == 'scan' and odom[1] == scan[1]
    before = localization.counters()
    early = localization.on_landmarks(scan[1], scan[2])     # stamped after the newest odometry
    assert early.accepted and early.pending and early.scans == ()
    assert localization.waiting_scans == 1
    after_scan = localization.counters()
    assert after_scan['scans_applied'] == before['scans_applied'] + 1
    assert after_scan['accepted'] == before['accepted']
    covered = localization.on_odometry(*odom[1:])
    assert [stamp for stamp, _ in covered.scans] == [scan[1]]
    accepted = sum(u.status == ACCEPTED for u in covered.scans[0][1])
    assert accepted == len(scan[2]) > 0
    now = localization.counters()
    assert now['accepted'] == before['accepted'] + accepted
    assert now['scans_applied'] == after_scan['scans_applied']
    assert localization.waiting_scans == 0


@pytest.mark.parametrize('kind', ['plain', 'known', 'global'])
def test_bad_odometry_is_refused_with_a_reason_and_counted(kind):
    localization = make(kind, None if kind == 'global' else START)
    outcome = localization.on_odometry(0.1, (0.0, math.nan, 0.0), (0.0, 0.0, 0.0))
    assert not outcome.accepted and 'finite' in outcome.reason
    assert localization.on_odometry(0.2, np.zeros(3), np.zeros(3)).accepted
    duplicate = localization.on_odometry(0.2, np.zeros(3), np.zeros(3))
    counters = localization.counters()
    assert counters['odometry_accepted'] == 1
    assert counters['odometry_refused'] == 2
    assert not duplicate.accepted and '0.200000000 s' in duplicate.reason


def test_the_plain_filter_and_the_global_layer_answer_the_same_calls():
    plain, known = make('plain'), make('known')
    events = inputs(seed=7, seconds=3.0)
    feed(plain, events)
    feed(known, events)
    for localization in (plain, known):
        assert localization.status == LOCALIZED and localization.published
        assert len(localization.hypotheses) == 1
        np.testing.assert_allclose(localization.hypotheses[0], localization.estimate.pose)
        assert localization.estimate.stamp == events[-1][1]
        nis, dof, bound, unassociated = localization.window()
        assert 0.0 <= unassociated <= 1.0 and (dof == 0) == (bound == math.inf)
    assert not plain.searches_globally and known.searches_globally
    assert plain.reinitialize() is False
    assert known.reinitialize() is True and known.status == INITIALIZING
    assert not known.published and known.estimate is None and known.hypotheses == []


@pytest.mark.parametrize('kind', ['plain', 'known'])
def test_a_restart_keeps_the_estimate_and_starts_its_counts_again(kind):
    localization = make(kind)
    feed(localization, inputs(seed=9, seconds=3.0))
    pose, covariance = localization.estimate.pose, localization.estimate.covariance
    changed = EkfConfig(gate_probability=0.9)
    new = localization.restarted(changed)
    assert new.ekf_config == changed and new.searches_globally == localization.searches_globally
    np.testing.assert_allclose(new.estimate.pose, pose, atol=1e-12)
    np.testing.assert_allclose(new.estimate.covariance, covariance, atol=1e-12)
    assert all(value in (0, None) for value in new.counters().values())
    assert new.published


def test_a_restart_needs_odometry_and_the_plain_filter_a_pose():
    with pytest.raises(ConfigError, match='odometry'):
        make('plain').restarted(EkfConfig())
    with pytest.raises(ConfigError, match='pose'):
        Localization(EkfConfig(), POSTS, None, None)
