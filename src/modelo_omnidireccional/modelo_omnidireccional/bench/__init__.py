"""Benchmarks of `./omni bench`: measured speed of the core and of the node graph.

Every figure is timed with time.perf_counter after a warm-up, over several repeats, and the
MEDIAN over repeats is reported; within a repeat the figure is the mean per call over the
whole data set (all odometry steps, all landmarks, all scans). Every benchmark also checks
the outputs it timed against an independent reference (``checks``): a fast path that
changes results is a bug, so a failed check is reported next to the figure, never hidden.

Modules: common (seed, settings, checks, goals), pipeline (the in-process lap and its
profile), ekf (the filter replayed, against filterpy), detector, scaling (16 to 256 posts),
graph (the five nodes over DDS), machine (the speed reference), references (the independent
references the checks use: filterpy running the seed's filter, brute-force association, a
plain ray cast).

Figures (JSON keys; times in microseconds per call unless the name says otherwise):
  pipeline_rtf         simulated seconds / wall seconds of offline.pipeline.run_pipeline over one
                       lap of the square, follower on the EKF pose (PipelineConfig defaults).
  ekf_predict_us       LandmarkEkf.predict, EkfConfig.seed() (twist x dt, per-step Q), replaying
                       the odometry of that lap.
  ekf_update_us        LandmarkEkf.update_landmark per landmark (the seed's L1 association over
                       the 16 posts + Joseph-form update), replaying the lap's landmarks.
  filterpy_update_us   filterpy.kalman.ExtendedKalmanFilter.update per landmark on the same
                       data, the post given (association done untimed, outside filterpy).
  filterpy_speed_ratio ours / filterpy update time (median over repeats of the ratio within a
                       repeat): ours includes the association that filterpy's figure leaves
                       out, so the ratio is on filterpy's side;
                       ekf_update_known_post_us / filterpy_speed_ratio_known_post: ours doing
                       only filterpy's share, LandmarkEkf.update(z, post).
  ekf_predict_default_us, ekf_update_default_us   the same for EkfConfig() (six states, chi^2
                       gate), the default filter, on the same data.
  filterpy_max_abs_diff  max |ours - filterpy| over every state and covariance entry after every
                       odometry step of the sequence (yaw difference wrapped).
  detector_us_683/_2880  PostDetector.detect (circle_fit) per scan of 683 / 2880 beams (240 deg),
                       scans cast by the core simulator's LiDAR in worlds/default.yaml from poses
                       of the lap, with its 1 cm range noise (seeded).
  centroid_us_683      the same scans with method='centroid'.
  scaling              {ekf_update_association: {n: us}, scan_cast: {n: us}, each with
                       'exponent': the log-log slope of time vs n} for 16, 64, 256 posts.
  graph_rtf_lockstep   the DDS graph in lock-step (`./omni up --rtf max`): its achieved real-time
                       factor (see bench_graph); graph_messages_per_sim_s its messages per
                       second of sim time, graph_messages_per_sim_s_wall the same on wall time
                       at 4x (the simulator then sends /clock at 100 Hz of wall time).
  graph_latency_ms_p50/_p99, rss_mb   scan to EKF output in lock-step, memory per node.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Callable

from .common import GOALS, Checks, Settings, goal_met
from .detector import bench_detector
from .ekf import bench_ekf
from .graph import WALL_RTF, bench_graph, first_output_after, graph_figures
from .machine import machine_info, machine_reference
from .pipeline import bench_pipeline, pipeline_config, profile_pipeline
from .scaling import SCALING_POSTS, bench_scaling

__all__ = ['GOALS', 'GRAPH_KEYS', 'KEYS', 'SCALING_POSTS', 'Checks', 'Settings',
           'first_output_after', 'goal_met', 'pipeline_config', 'profile_pipeline', 'run']

# The headline figures, in the order of the table.
KEYS = ('pipeline_rtf', 'ekf_predict_us', 'ekf_update_us', 'ekf_update_default_us',
        'filterpy_update_us', 'filterpy_speed_ratio', 'filterpy_max_abs_diff',
        'detector_us_683', 'detector_us_2880', 'centroid_us_683', 'scaling',
        'graph_rtf_lockstep', 'graph_messages_per_sim_s', 'graph_messages_per_sim_s_wall',
        'graph_latency_ms_p50', 'graph_latency_ms_p99', 'rss_mb')
GRAPH_KEYS = ('graph_rtf_lockstep', 'graph_messages_per_sim_s', 'graph_messages_per_sim_s_wall',
              'graph_latency_ms_p50', 'graph_latency_ms_p99', 'rss_mb')


def run(settings: Settings | None = None, graph: bool = True,
        progress: Callable[[str], None] | None = None) -> dict:
    """Every benchmark; a dict with KEYS (graph ones None without graph), extra figures,
    'checks' ({name: {passed, detail}}), 'checks_passed', 'machine' and 'settings'."""
    settings = Settings() if settings is None else settings
    say = progress or (lambda _text: None)
    checks = Checks()
    results: dict = {key: None for key in KEYS}
    machine = machine_info()
    machine['reference_us'] = machine_reference()
    say('pipeline: one lap of the square, EKF feedback')
    figures, trace = bench_pipeline(settings, checks)
    results.update(figures)
    if settings.profile_when_short and not goal_met('pipeline_rtf', results['pipeline_rtf']):
        say('pipeline short of its goal: profiling one lap')
        results['pipeline_profile'] = profile_pipeline()
    say('EKF and filterpy on the recorded lap')
    results.update(bench_ekf(trace, settings, checks))
    say('detector at 683 and 2880 beams')
    results.update(bench_detector(trace, settings, checks))
    say('scaling with 16, 64, 256 posts')
    results.update(bench_scaling(trace, settings, checks))
    say('global localization: search per scan, tracking with the global layer')
    from .localization import localization_figures
    results['localization'] = localization_figures()
    if graph:
        domain = os.environ.get('ROS_DOMAIN_ID', '0 (ROS_DOMAIN_ID unset: shared default)')
        say(f'DDS graph in lock-step, as fast as it goes, for {settings.graph_seconds:g} s, '
            f'domain {domain}')
        lockstep = bench_graph(settings, checks)
        say(f'DDS graph on wall time at {WALL_RTF:g}x for {settings.graph_seconds:g} s')
        wall = bench_graph(settings, checks, sync=False, real_time_factor=WALL_RTF)
        results.update(graph_figures(lockstep, wall))
        from .viewer import bench_viewer
        say('DDS graph in lock-step with the live viewer and a client attached, and without')
        results['viewer'] = bench_viewer(settings, checks, bench_graph)
    machine['load_average_end'] = list(os.getloadavg())
    results.update({'checks': checks.results, 'checks_passed': checks.passed,
                    'machine': machine, 'settings': dataclasses.asdict(settings),
                    'graph_run': graph})
    return results
