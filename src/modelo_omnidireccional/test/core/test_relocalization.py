"""The relocalization experiment in a short form: its metrics.json keys, and the figures that
must hold on any seed (the symmetric world is never localized; no false confidence)."""
import json

import numpy as np
import pytest

from modelo_omnidireccional.experiments import relocalization
from modelo_omnidireccional.sim import SimConfig

KEYS = {'trials', 'success_rate', 'success_ci95_low', 'time_to_localize_s_median',
        'time_to_localize_s_p95', 'false_confidence_outputs', 'ambiguous_trials', 'kidnap',
        'symmetric_world'}


def test_the_free_arena_keeps_clear_of_posts_and_inside_the_ring():
    arena = relocalization.Arena(SimConfig().world.post_array)
    rng = np.random.default_rng(5)
    poses = np.array([arena.sample_pose(rng) for _ in range(300)])
    posts = arena.posts
    nearest = np.min(np.hypot(poses[:, None, 0] - posts[None, :, 0],
                              poses[:, None, 1] - posts[None, :, 1]), axis=1)
    assert nearest.min() >= relocalization.CLEARANCE
    assert np.hypot(poses[:, 0], poses[:, 1]).max() < np.hypot(posts[:, 0], posts[:, 1]).max()
    assert poses[:, 2].min() >= -np.pi and poses[:, 2].max() <= np.pi
    assert not arena.contains((0.0, 10.0)) and arena.contains((0.0, 0.0))


def test_the_symmetric_world_is_exactly_four_fold():
    posts = relocalization.symmetric_world().world.post_array
    turned = np.column_stack((-posts[:, 1], posts[:, 0]))     # a quarter turn, exactly
    assert sorted(map(tuple, turned)) == sorted(map(tuple, posts))


def test_a_short_run_writes_the_metrics_and_never_localizes_the_symmetric_world(tmp_path):
    m = relocalization.run(tmp_path, trials=2, seed=7)
    assert KEYS <= set(m)
    assert m['trials'] == 2 and m['false_confidence_outputs'] == 0
    assert set(m['kidnap']) == {name for name, _, _ in relocalization.kidnap_cells()}
    for cell in m['kidnap'].values():
        assert {'recovered_in_s', 'trials', 'detected_within_1s'} <= set(cell)
    assert m['symmetric_world']['localized_trials'] == 0
    assert m['symmetric_world']['trials'] == 2
    stored = json.loads((tmp_path / 'metrics.json').read_text())
    assert stored['symmetric_world'] == m['symmetric_world']
    for name in ('time_to_localize.png', 'success_by_distance.png', 'ambiguous_hypotheses.png'):
        assert (tmp_path / name).is_file()


def test_clopper_pearson_is_what_the_success_ci_reports():
    results = [dict(success=k < 9, time_to_localize_s=0.3, false_confidence_outputs=0,
                    ambiguous=False, localized=True, max_hypotheses=1) for k in range(10)]
    summary = relocalization.summarize(results)
    assert summary['success_rate'] == pytest.approx(0.9)
    # Two-sided 95 % exact interval for 9 of 10 (the beta quantile, by hand with scipy).
    from scipy.stats import beta
    assert summary['success_ci95_low'] == pytest.approx(beta.ppf(0.025, 9, 2), rel=1e-9)
