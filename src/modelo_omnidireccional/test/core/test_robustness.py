"""The robustness experiment: its wander, its oracle, every cell's set-up, its report, and a
few of its cells on a few seeds held to the experiment's own goals (robustness.py GOALS).

The goals the localizer misses are marked xfail(strict): each names the figure it misses,
and flips to a failure (so the mark must go) the day it meets it. No goal is loosened here."""
import dataclasses
import json
import math

import numpy as np
import pytest

from modelo_omnidireccional.core.ekf import EkfConfig
from modelo_omnidireccional.core.ekf.models import measurement_jacobian, measurement_model
from modelo_omnidireccional.experiments import robustness
from modelo_omnidireccional.experiments.oracle import KnownCorrespondenceEkf
from modelo_omnidireccional.experiments.wander import blind_stretches, room_of
from modelo_omnidireccional.offline.pipeline import Pipeline
from modelo_omnidireccional.sim.landmarks import visible


# --- the wander -------------------------------------------------------------------------------
def test_the_wander_drives_like_a_differential_robot_in_the_room_with_blind_stretches():
    config, _ = robustness.pipeline_config('camera', 'default', 'wander', seed=2, quick=True)
    trace = Pipeline(config).run()
    assert trace.duration == pytest.approx(robustness.WANDER_QUICK)
    command = trace.command
    assert np.all(command[:, 1] == 0.0)                                   # vy = 0
    assert np.max(np.hypot(command[:, 0], command[:, 1])) <= 0.3 + 1e-12   # [m/s]
    assert np.max(np.abs(command[:, 0])) > 0.25                            # it does drive
    x0, x1, y0, y1 = room_of(config.sim.world)
    truth = trace.truth
    assert np.all((truth[:, 0] > x0) & (truth[:, 0] < x1) & (truth[:, 1] > y0)
                  & (truth[:, 1] < y1))
    # No landmark in view of the forward sensor for 30 s or more (counted here row by row).
    circles = config.sim.world.circles()
    seen = np.array([visible(robustness.CAMERA, p, circles).any() for p in truth])
    longest = run = 0
    for s in seen:
        run = 0 if s else run + 1
        longest = max(longest, run)
    assert longest * 0.05 >= 30.0          # rows every 0.05 s (20 Hz odometry)
    assert max(blind_stretches(trace.t, truth, robustness.CAMERA, circles)) == \
        pytest.approx(longest * 0.05, abs=0.051)
    # The slip makes the odometry drift (0.5 m in 150 s; metres over the full 15 minutes).
    assert np.hypot(*(trace.odom_map[-1, :2] - truth[-1, :2])) > 0.5


def test_the_wander_is_a_function_of_its_seed():
    def commands(seed):
        config, _ = robustness.pipeline_config('camera', 'sparse', 'wander', seed=seed,
                                               quick=True)
        from dataclasses import replace
        return Pipeline(replace(config, duration=40.0)).run().command
    assert np.array_equal(commands(4), commands(4))
    assert not np.array_equal(commands(4), commands(5))


def test_the_wander_leaves_a_landmark_it_overshot_towards():
    """A robot inside a landmark's clearance (the controller overshot a corner) still gets a
    goal, on a path that takes it no nearer; from outside, paths keep the whole clearance."""
    from modelo_omnidireccional.experiments.wander import CLEARANCE, Wander
    world = robustness.world_and_map('default')[0].world
    wander = Wander(world, robustness.CAMERA, seed=3)
    centre = wander.circles[0, :2]
    here = tuple(centre + (0.5 * CLEARANCE, 0.0))
    for _ in range(20):
        goal = np.asarray(wander._random_goal(here))
        t = np.linspace(0.0, 1.0, 200)[:, None]
        path = np.asarray(here) + t * (goal - np.asarray(here))
        assert np.min(np.hypot(*(path - centre).T)) >= 0.5 * CLEARANCE - 1e-6
    outside = tuple(centre + (CLEARANCE + 0.3, 0.0))
    assert not wander._clear(outside, tuple(centre + (-CLEARANCE - 0.3, 0.0)))   # through it
    assert not wander._clear(here, tuple(centre + (-0.5 * CLEARANCE, 0.0)))      # nearer


def test_a_run_that_fails_is_reported_and_fails_its_cell_without_losing_the_others():
    good = dict(cell='c', seed=0, **{k: 0.0 for k in robustness.FIGURES})
    good.update(published_fraction=1.0, rmse_ratio=1.0, inside_99=1.0)
    summary = robustness.summarize_cell([good, dict(cell='c', seed=1, error='RuntimeError: x')])
    assert not summary['passed'] and summary['errors'] == [dict(seed=1, error='RuntimeError: x')]
    assert summary['figures']['published_fraction']['min'] == 1.0       # from the run that ran
    assert robustness.summarize_cell([good])['passed']
    failed = robustness.run_cell(('lidar/default/wander', 'lidar', 'nowhere', 'wander', 0, True,
                                  False))
    assert failed['seed'] == 0 and failed['error'].startswith(('ConfigError', 'KeyError',
                                                               'ValueError', 'OmniError'))


# --- the oracle -------------------------------------------------------------------------------
@pytest.mark.parametrize('invariant', [False, True])
def test_the_oracle_is_a_plain_ekf_with_the_true_posts(invariant):
    """Closed form: a robot standing still, per-step process noise, two detections of known
    posts: x, P after the textbook EKF (F = I for a zero increment, Q added once, K = P H^T
    S^-1, Joseph form; with invariant_update, P then carried to the moved estimate by
    T = I + (J shift) e_theta^T) equal the oracle's."""
    config = EkfConfig(estimate_odometry_scale=False, process_noise='per_step',
                       step_noise_std=(0.02, 0.03, 0.01), range_std=0.1, bearing_std=0.02,
                       invariant_update=invariant)
    posts = np.array([[2.0, 1.0], [-1.0, 3.0]])
    x = np.array([0.1, -0.2, 0.3])
    oracle = KnownCorrespondenceEkf(config, x, posts, world_to_map=[0, 1])
    oracle.on_odometry(0.0, (0.0, 0.0, 0.0))
    oracle.on_odometry(0.05, (0.0, 0.0, 0.0))
    z = [np.array([2.1, 0.1]), np.array([3.0, 1.7])]
    oracle.on_detections(np.array(z), [0, 1])
    P = config.initial_covariance[:3, :3] + np.diag(np.square(config.step_noise_std))
    R = np.diag([0.1 ** 2, 0.02 ** 2])
    for zi, post in zip(z, posts):
        H = measurement_jacobian(x, post)
        y = zi - measurement_model(x, post)
        y[1] = math.atan2(math.sin(y[1]), math.cos(y[1]))
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        shift = K @ y
        x = x + shift
        A = np.eye(3) - K @ H
        P = A @ P @ A.T + K @ R @ K.T
        if invariant:
            T = np.eye(3)
            T[0, 2], T[1, 2] = -shift[1], shift[0]
            P = T @ P @ T.T
    assert oracle.updates == 2
    assert np.allclose(oracle.pose, x, atol=1e-12, rtol=0)
    assert np.allclose(oracle.covariance, P, atol=1e-12, rtol=0)


def test_the_oracle_skips_false_unmapped_and_misplaced_detections():
    config = EkfConfig(estimate_odometry_scale=False)
    oracle = KnownCorrespondenceEkf(config, (0.0, 0.0, 0.0), [[2.0, 0.0], [0.0, 2.0]],
                                    world_to_map=[0, -1])
    oracle.on_odometry(0.0, (0.0, 0.0, 0.0))
    before = oracle.pose, oracle.covariance
    oracle.on_detections(np.array([[1.0, 0.5], [2.5, 0.2], [2.0, 1.6]]), [-1, -2, 1])
    assert oracle.updates == 0
    assert np.array_equal(oracle.pose, before[0]) and np.array_equal(oracle.covariance,
                                                                     before[1])
    oracle.on_detections(np.array([[2.0, 0.0]]), [0])
    assert oracle.updates == 1


def test_a_false_landmark_within_the_noise_of_a_post_does_not_pull_the_path_when_replayed():
    """The camera's sparse-world wander, seed 3, its first 330 s: a false landmark 0.4 m from
    a post, seen under a wide prior, waited for a second sighting; the post's own detections
    gave it one, and the replay applied it as the post: the path moved 0.3 m, the post's
    later detections were refused, and three poses were off by more than max(0.3 m, 3 sigma)
    at 323.5 s. A second sighting's replay is kept only if its path explains the scans it
    replays as well as before."""
    config, _ = robustness.pipeline_config('camera', 'sparse', 'wander', 3, False)
    trace = Pipeline(dataclasses.replace(config, duration=330.0)).run()
    e = trace.ekf
    published = np.asarray(e.published, dtype=bool)
    error = np.hypot(*(e.pose[:, :2] - trace.truth[:, :2]).T)
    assert published[trace.t > 300.0].all()
    bound = robustness._bound(e.covariance[published])
    assert np.count_nonzero(error[published] > bound) == 0


# --- a few cells, held to the goals -----------------------------------------------------------
SEEDS = (0, 1)
# A cell whose misses the table shows on other seeds is held on those (the full table's
# seeds 0-4, quick form: the 360 deg LiDAR in the sparse world published 0.73 of seed 4,
# AMBIGUOUS against a mirror of a landmark pair after a one-scan refutation, 1.0 once a jump
# needs a reason (jump_probability); the camera told only its R, on the square, published
# 0.67 of seed 8 with the configured detection model, 1.0 with the learned one).
CELL_SEEDS = {'lidar360/sparse/wander': (2, 4), 'camera_r/default/square': (8,)}
LIDAR_CELLS = ('lidar/default/square', 'lidar/unmapped_object/square',
               'lidar/moved_post/square', 'lidar360/sparse/wander')
CAMERA_CELLS = ('camera/default/square', 'camera/clusters/wander', 'camera_r/clusters/wander',
                'camera_r/default/square')


# Every run this module made, by job (robustness.map_jobs): the report below reuses the
# cells' and the global starts' runs on its seed instead of making them again.
_KNOWN: dict = {}


def cell_runs(name):
    """The cell's runs on SEEDS (quick form), computed once per session, in parallel."""
    table = {n: (s, l, m) for n, s, l, m in robustness.cells()}
    jobs = [(name, *table[name], seed, True, False) for seed in CELL_SEEDS.get(name, SEEDS)]
    return robustness.map_jobs(robustness.run_cell, jobs, known=_KNOWN)


def _meets(runs, key):
    _, op, goal = next(g for g in robustness.GOALS if g[0] == key)
    values = [r[key] for r in runs]
    ok = [v is not None and math.isfinite(v) and (v >= goal if op == '>=' else v <= goal)
          for v in values]
    return all(ok), values


# What the localizer misses on these cells, by figure: nothing today.
TODAY_MISSES: dict = {}


def _case(cell, goal):
    reason = TODAY_MISSES.get((cell, goal))
    marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
    return pytest.param(cell, goal, marks=marks, id=f'{cell}:{goal}')


@pytest.mark.parametrize('cell, goal', [_case(c, g[0]) for c in LIDAR_CELLS + CAMERA_CELLS
                                        for g in robustness.GOALS])
def test_cells_meet_the_goals(cell, goal):
    ok, values = _meets(cell_runs(cell), goal)
    assert ok, f'{cell} {goal}: {values} on seeds {CELL_SEEDS.get(cell, SEEDS)}'


GLOBAL_MISSES: dict = {}    # (cell, goal) -> what it misses; none on these trials today
_GLOBAL: dict = {}
# Trials other than 0 and 1, where the full table showed a miss: the camera told only its R
# among clusters, trial 7, confirmed a pose 3.6 m off for 3 s (62 rows) when the search's
# candidates were kept to the wide priors of hypotheses none of which was confirmed yet, the
# truth outside them all (the one near it had its heading a half turn off).
GLOBAL_TRIALS = {'camera_r/clusters': (7,)}


@pytest.mark.parametrize('cell, goal', [
    pytest.param(c, g, marks=[pytest.mark.xfail(strict=True, reason=GLOBAL_MISSES[c, g])]
                 if (c, g) in GLOBAL_MISSES else [], id=f'{c}:{g}')
    for c in ('lidar/default', 'camera/default', 'camera/clusters', 'camera/sparse',
              'camera_r/clusters')
    for g, _, _ in robustness.GLOBAL_GOALS])
def test_global_start_localizes_without_false_confidence(cell, goal):
    if cell not in _GLOBAL:
        sensor, layout = cell.split('/')
        jobs = [(cell, sensor, layout, robustness.GLOBAL_SEEDS + i)
                for i in GLOBAL_TRIALS.get(cell, range(2))]
        _GLOBAL[cell] = robustness.summarize_global(robustness.map_jobs(robustness.run_global,
                                                                        jobs, known=_KNOWN))
    summary = _GLOBAL[cell]
    assert summary['goals'][goal], summary


def _square(job):
    _square.calls.append(job)
    return job * job


def test_map_jobs_runs_only_the_jobs_it_does_not_know_and_keeps_their_order():
    known: dict = {}
    _square.calls = []
    assert robustness.map_jobs(_square, [3, 1], workers=1, known=known) == [9, 1]
    assert robustness.map_jobs(_square, [1, 2, 3], workers=1, known=known) == [1, 4, 9]
    assert _square.calls == [3, 1, 2]
    assert known == {('_square', 1): 1, ('_square', 2): 4, ('_square', 3): 9}


def test_map_jobs_keeps_each_result_in_its_store_and_a_later_call_goes_on_from_there(tmp_path):
    """Each result is appended to the store as it ends; a later call (a new process: nothing
    known in memory) runs only the jobs the store lacks; a record cut off by a killed run is
    skipped, and its job run again."""
    store = tmp_path / 'runs.jsonl'
    _square.calls = []
    assert robustness.map_jobs(_square, [3, 1], workers=1, store=store) == [9, 1]
    with open(store, 'a', encoding='utf-8') as f:
        f.write('{"function": "_square", "job": 2, "res')     # killed while writing
    assert robustness.map_jobs(_square, [1, 2, 3], workers=1, store=store) == [1, 4, 9]
    assert _square.calls == [3, 1, 2]
    assert robustness.load_store(store) == {('_square', 3): 9, ('_square', 1): 1,
                                            ('_square', 2): 4}


# --- the table and its report -----------------------------------------------------------------
SETUP_SECONDS = 10.0   # [s] of sim time: enough to build, run and analyse a cell's set-up


def test_every_cell_and_global_start_of_the_table_runs():
    """Each of the table's cells (and each global-start cell) builds its world, sensor, map and
    motion, runs on the pipeline and is analysed, on a short run (its figures are the held
    cells' and the report's concern, below)."""
    names = [name for name, *_ in robustness.cells()]
    assert len(names) == len(set(names)) == 34
    for name, sensor, layout, motion in robustness.cells():
        result = robustness.run_cell((name, sensor, layout, motion, 0, True, False),
                                     duration=SETUP_SECONDS)
        assert 'error' not in result, result
        assert set(robustness.FIGURES) <= set(result) and result['cell'] == name
        if motion == 'wander':
            assert result['max_command_vy'] == 0.0 and result['inside_room'] is True
    for sensor in robustness.SENSORS:
        for layout in robustness.LAYOUTS:
            cell = f'{sensor}/{layout}'
            result = robustness.run_global((cell, sensor, layout, robustness.GLOBAL_SEEDS),
                                           duration=SETUP_SECONDS)
            assert 'error' not in result, result
            assert result['cell'] == cell and 0.0 <= result['published_fraction'] <= 1.0


# The report over cells this module runs anyway (the held cells on seed 0, the global starts'
# trial 0) and the wander of the path plot: both motions, three sensors, two map errors, and
# global starts in three layouts; every cell's own set-up is the test above's.
REPORTED = ('lidar/default/square', 'lidar/unmapped_object/square', 'lidar/moved_post/square',
            'camera/default/square', 'camera/clusters/wander', 'camera_r/clusters/wander',
            'camera/default/wander', 'lidar/default', 'camera/default', 'camera/clusters',
            'camera/sparse')


def test_the_quick_form_reports_the_cells_it_ran(tmp_path):
    m = robustness.run(tmp_path, seeds=(0,), trials=1, quick=True, only=REPORTED, known=_KNOWN)
    names = {name for name, *_ in robustness.cells() if name in REPORTED}
    assert set(m['cells']) == names and len(names) == 7
    assert set(m['global_start']) == set(REPORTED) - names
    for name, cell in m['cells'].items():
        assert set(cell['goals']) == {g[0] for g in robustness.GOALS}
        assert set(robustness.FIGURES) <= set(cell['figures']) and cell['seeds'] == [0]
        if name.endswith('/wander'):
            # The quick wander: vy = 0, <= 0.3 m/s, in the room, a 30 s blind stretch.
            f = cell['figures']
            assert f['max_command_vy']['max'] == 0.0
            assert f['max_command_speed']['max'] <= 0.3 + 1e-12
            assert f['inside_room'] is True
            assert f['longest_blind_s']['min'] >= 30.0
    stored = json.loads((tmp_path / 'metrics.json').read_text())
    assert set(stored['cells']) == names
    report = (tmp_path / 'report.md').read_text()
    for name in REPORTED:
        assert f'`{name}`' in report
    assert report.count('**FAIL**') == len(m['failing'])
    assert (tmp_path / 'cells.png').is_file() and (tmp_path / 'wander_path.png').is_file()
