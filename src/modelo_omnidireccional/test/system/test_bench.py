"""./omni bench --quick --no-graph --json, in process: every headline figure is there and
is a finite positive number, and the outputs the benchmark timed passed their checks (our EKF
equals filterpy's to 1e-9, the detector finds the posts, ...). Timings are never asserted."""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math

import pytest

from modelo_omnidireccional import bench
from modelo_omnidireccional.cli import bench as bench_cli

pytest.importorskip('filterpy')
pytestmark = pytest.mark.system   # the whole system, in process (no DDS: --no-graph)

NUMBER_KEYS = [key for key in bench.KEYS if key not in bench.GRAPH_KEYS + ('scaling',)]


@pytest.fixture(scope='module')
def report():
    """The JSON object `./omni bench --quick --no-graph --json` prints, and its exit status."""
    args = argparse.Namespace(json=True, quick=True, no_graph=True, graph_seconds=None)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = bench_cli.main(args)
    return json.loads(out.getvalue()), status


def positive_finite(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value) and value > 0


def test_every_headline_key_is_present(report):
    results, _ = report
    assert set(bench.KEYS) <= set(results)
    # No DDS part was run: its figures are there, empty.
    assert all(results[key] is None for key in bench.GRAPH_KEYS)


def test_figures_are_finite_and_positive(report):
    results, _ = report
    for key in NUMBER_KEYS:
        if key == 'filterpy_max_abs_diff':
            continue   # a difference may be exactly 0
        assert positive_finite(results[key]), (key, results[key])
    for item in ('ekf_update_association', 'scan_cast'):
        figures = results['scaling'][item]
        assert sorted(map(int, figures['us'])) == list(bench.SCALING_POSTS)
        assert all(positive_finite(us) for us in figures['us'].values())
        assert math.isfinite(figures['exponent'])


def test_our_ekf_equals_filterpy_on_the_recorded_lap(report):
    """A correctness property of the timed code, not a timing."""
    results, _ = report
    assert 0.0 <= results['filterpy_max_abs_diff'] <= 1e-9
    assert results['ekf_sequence']['landmark_updates'] > 3000


def test_every_output_check_passed(report):
    results, status = report
    failed = {name: c['detail'] for name, c in results['checks'].items() if not c['passed']}
    assert not failed
    assert results['checks_passed'] and status == 0
    # The checks cover each timed part.
    for name in ('pipeline_lap_done', 'ekf_matches_filterpy', 'detector_683_finds_the_posts',
                 'detector_2880_finds_the_posts', 'centroid_683_finds_the_posts',
                 'scaling_association_matches_brute_force',
                 'scaling_cast_matches_scalar_reference'):
        assert name in results['checks']


def test_goal_verdicts():
    assert bench.goal_met('pipeline_rtf', 100.0) is True
    assert bench.goal_met('pipeline_rtf', 99.9) is False
    assert bench.goal_met('filterpy_speed_ratio', 1.01) is False
    assert bench.goal_met('filterpy_max_abs_diff', 1e-12) is True
    assert bench.goal_met('detector_us_683', 5.0) is None


def test_first_output_after_pairs_each_scan_with_the_next_output_at_or_after_its_stamp():
    scans = [(100, 1.0), (200, 2.0), (300, 3.0)]
    # (stamp_ns, received): an output older than the scan, or received before it, never counts.
    outputs = [(100, 0.9), (50, 1.1), (100, 1.5), (250, 2.2), (250, 3.1), (300, 3.4)]
    assert bench.first_output_after(scans, outputs) == pytest.approx([0.5, 0.2, 0.4])
    assert bench.first_output_after([(400, 4.0)], outputs) == []
    # Counted from the scan, but only outputs after a later event (its /landmarks) answer it.
    assert bench.first_output_after(scans, outputs, not_before=[2.0, 2.1, 3.0]) == \
        pytest.approx([1.2, 0.2, 0.4])


def test_the_machine_speed_reference_is_reported(report):
    results, _ = report
    reference = results['machine']['reference_us']
    assert positive_finite(reference['numpy_call']) and positive_finite(reference['python_loop'])


def test_every_profiled_stage_is_seen_in_a_profiled_run():
    """The profile sums cProfile rows by (file, function name): a stage whose function the
    pipeline no longer calls would silently read 0 s (it did: the simulator's stage named
    step() after the pipeline moved to advance())."""
    import dataclasses
    config = dataclasses.replace(bench.pipeline_config(), duration=3.0)
    profile = bench.profile_pipeline(config)
    for label, seconds, share in profile['stages']:
        assert seconds > 0.0 and 0.0 < share < 1.0, label


def test_the_localization_figures_are_there_and_the_search_found_every_pose(report):
    results, _ = report
    figures = results['localization']
    for key in ('search_cpu_ms_median', 'search_cpu_ms_p95', 'search_cpu_ms_max',
                'tracking_scan_us_ekf', 'tracking_scan_us_global', 'tracking_scan_ratio',
                'tracking_odometry_ratio', 'loop_reference_us', 'search_cpu_ms_max_at_40us'):
        assert positive_finite(figures[key]), (key, figures[key])
    # The search's output is checked, its time only reported: the best candidate of every
    # first scan is within 5 cm of the true pose.
    assert figures['search_found_within_5cm'] == figures['search_scans']
    # One confirmed hypothesis on the square's lap: published at every scan, and a search (a
    # scan the pose did not explain, e.g. a burst of the simulator's random slip of 4 sigma
    # in one odometry step, which refutes the pose and finds it again in the same scan) on at
    # most 1 % of the scans, so the ratio measures tracking.
    assert figures['tracking_unpublished_scans'] == 0
    assert figures['tracking_searches'] <= 0.01 * figures['tracking_scans']
