"""`robustness`: the localizer across the class of conditions it must survive, in process on
the pipeline (the nodes' own processors and the simulator), every cell over seeds.

Cells (sensor/layout/motion):
    sensors   lidar      the course LiDAR (240 deg, 5.6 m) with the post detector
              lidar360   a 360 deg, 12 m LiDAR (720 beams, on base_link's origin) with the
                         detector
              camera     a forward range/bearing landmark sensor (sim/landmarks.py): fov
                         +-0.6 rad, 0.1-8 m, range sigma 0.15 m, bearing sigma 0.013 rad,
                         detection probability 0.7, 3 % outliers, 0.05 false landmarks per
                         scan, 10 Hz, mounted 0.2 m ahead of base_link; no LiDAR
    layouts   default (16 posts), clusters (worlds/clusters.yaml), sparse (worlds/sparse.yaml)
    motions   square     the follower on the seed's square (one lap), closed on the TRUE pose
                         so every sensor is measured on the same path
              wander     15 minutes (``--quick``: 150 s) as a differential-drive robot moves
                         (vy = 0, up to 0.3 m/s), with blind stretches of 30-120 s (``--quick``:
                         32-40 s) in which the camera sees no landmark (experiments/wander.py)
    odometry (course LiDAR and camera_r, default layout, both motions): noisy_odometry, the
              wheels' random slip three times the course scene's (densities x3, variances
              x9) while the EKF keeps its defaults: another robot's odometry
    map errors (course LiDAR, default layout, both motions): moved_post (world post 7 is
              0.3 m from where the map has it), missing_post (post 7 is in the map but not
              in the world), unmapped_object (a 0.1 m post-like cylinder at (1.2, 3.2) that
              the map does not have).
Every run: the EKF with initialization 'known' (the start pose given) and its parameters set
to the sensor (``ekf_params``, by ekf_node's names: range_std, bearing_std and the
sensor-model parameters). The oracle (experiments/oracle.py): a known-correspondence EKF on
the same run's odometry and detections, same R and process noise, same start.

Definitions (fixed before any run). Rows: the trace's odometry rows (20 Hz); "after the
first detection": rows stamped at or after the first scan with a detection.
    published_fraction   published rows after the first detection / rows after it
    rmse_m               position RMSE [m] of the published rows against the truth
    oracle_rmse_m        the oracle's position RMSE on the same rows
    rmse_ratio           rmse_m / oracle_rmse_m
    inside_99            fraction of published rows whose truth lies inside the published
                         99 % position ellipse: d^T P_xy^-1 d <= 9.21 (chi^2, 2 DoF)
    off_poses            published rows with error > max(0.3 m, 3 sigma), sigma = sqrt of the
                         largest eigenvalue of the published position covariance
    unmapped_associations  detections of objects that are not posts (truth -2) the EKF
                         accepted as a post
    false_associations   false landmarks and outliers (truth -1) the EKF accepted as a post
    wrong_post_associations  detections of a post the EKF accepted as another post (info)
    lost_transitions / ambiguous_transitions  entries into LOST / AMBIGUOUS
Goals per cell, each met when it holds on EVERY seed: published_fraction >= 0.95,
rmse_ratio <= 1.25, inside_99 >= 0.95, off_poses = 0, unmapped_associations = 0.

Global start (``--trials N`` per layout and sensor, default 10, ``--quick`` 2; trial i uses
seed GLOBAL_SEEDS + first seed + i): a uniformly random pose and heading in the free arena
(relocalization.Arena), initialization 'global', 0.5 s standing then 0.05 m/s forward
turning at 0.3 rad/s, 60 s of sim time.
    localized            some row at t <= 60 s is published within max(0.3 m, 3 sigma) of
                         the truth, and so is the last row (the pose is still held at 60 s)
    false confidence     a published row off by more than max(0.3 m, 3 sigma)
Goals: localized in >= 95 % of the trials, and 0 false-confidence rows over them.
"""
from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from ..core.ekf import ACCEPTED, EkfConfig
from ..offline.pipeline import Pipeline, PipelineConfig
from ..sim import LandmarkSensorConfig, LidarConfig, SimConfig
from ..sim.world import load_world, worlds_directory
from . import plots
from .oracle import run_oracle
from .relocalization import GENTLE, Arena
from .report import write_report
from .wander import Wander, blind_stretches, room_of

SENSORS = ('lidar', 'lidar360', 'camera', 'camera_r')
LAYOUTS = ('default', 'clusters', 'sparse')
MOTIONS = ('square', 'wander')
MAP_ERRORS = ('moved_post', 'missing_post', 'unmapped_object')
NOISY_ODOMETRY = 'noisy_odometry'
SLIP_FACTOR = 3.0                # noisy_odometry: the slip densities times this
CHANGED_POST = 7                 # the post moved or removed by the map errors
MOVE = (0.3, 0.0)                # [m] of moved_post
UNMAPPED_OBJECT = (1.2, 3.2, 0.1)   # [m] x, y, diameter of unmapped_object
WANDER_DURATION, WANDER_QUICK = 900.0, 150.0      # [s]
BLIND, BLIND_QUICK = (30.0, 120.0), (32.0, 40.0)  # [s] blind stretches
SQUARE_DURATION = 200.0          # [s] at most (a lap takes about 90 s)
GLOBAL_DURATION = 60.0           # [s]
GLOBAL_SEEDS = 300_000           # offset of the global trials' seeds
RUNS_FILE = 'runs.jsonl'         # each run's result, written as it ends (--resume)
WANDER_SEEDS = 1_000             # offset of the wander driver's seed from the run's
CHI2_99_2DOF = 9.21
OFF_FLOOR = 0.3                  # [m]
GOALS = (('published_fraction', '>=', 0.95), ('rmse_ratio', '<=', 1.25),
         ('inside_99', '>=', 0.95), ('off_poses', '<=', 0),
         ('unmapped_associations', '<=', 0))
GLOBAL_GOALS = (('localized_fraction', '>=', 0.95), ('false_confidence', '<=', 0))
FIGURES = ('published_fraction', 'rmse_m', 'oracle_rmse_m', 'rmse_ratio', 'inside_99',
           'off_poses', 'unmapped_associations', 'false_associations',
           'wrong_post_associations', 'lost_transitions', 'ambiguous_transitions',
           'odometry_final_error_m')
WANDER_FIGURES = ('longest_blind_s', 'blind_stretches_30s', 'max_command_speed',
                  'max_command_vy')

CAMERA = LandmarkSensorConfig(
    enabled=True, mount_x=0.2, mount_y=0.0, mount_yaw=0.0, angle_min=-0.6, angle_max=0.6,
    range_min=0.1, range_max=8.0, rate=10.0, range_std=0.15, bearing_std=0.013,
    detection_probability=0.7, outlier_probability=0.03, false_per_scan=0.05)
LIDAR = LidarConfig()
LIDAR360 = LidarConfig(mount_x=0.0, angle_min=-math.pi, angle_max=math.pi - 2 * math.pi / 720,
                       num_beams=720, range_max=12.0)


def lidar_visible_range(lidar: LidarConfig, post_radius: float = 0.05,
                        beams: float = 3.1) -> float:
    """[m] how far the detector reliably reports a post of post_radius with this LiDAR:
    where the post still spans `beams` beams (the detector needs 3 returns; on the course
    LiDAR its recall is 100 % to 5.2 m, where a 0.1 m post spans 3.1 beams), and 0.4 m
    inside the scanner's range_max (a cluster next to range_max is refused). The course
    LiDAR: 5.2 m of its 5.6 m (the EKF's default); the 360 deg one: 3.7 m of its 12 m."""
    spanned = post_radius / math.sin(0.5 * beams * lidar.angle_increment)
    return float(min(lidar.range_max - 0.4, spanned))


def sensor_params(sensor: str) -> dict:
    """ekf_node parameters matching the sensor: R, and the sensor model (mount, field of view,
    range limits, detection probability, clutter)."""
    if sensor == 'camera_r':
        return dict(range_std=float(CAMERA.range_std), bearing_std=float(CAMERA.bearing_std))
    if sensor == 'camera':
        c = CAMERA
        params = dict(range_std=c.range_std, bearing_std=c.bearing_std,
                      sensor_mount_x=c.mount_x, sensor_mount_y=c.mount_y,
                      sensor_mount_yaw=c.mount_yaw, sensor_angle_min=c.angle_min,
                      sensor_angle_max=c.angle_max, sensor_range_min=c.range_min,
                      sensor_range_max=c.range_max,
                      detection_probability=c.detection_probability,
                      # false landmarks plus outliers (3 % of about two detections a scan)
                      clutter_per_scan=c.false_per_scan + 0.06)
    else:
        lidar = LIDAR if sensor == 'lidar' else LIDAR360
        default = EkfConfig()
        # R: the detector's measured error (the EKF's defaults); the detector's recall is
        # 99.8 % and it reports no false posts on walls and cylinders of another size.
        params = dict(range_std=float(default.range_std), bearing_std=float(default.bearing_std),
                      sensor_mount_x=lidar.mount_x, sensor_mount_y=lidar.mount_y,
                      sensor_mount_yaw=lidar.mount_yaw, sensor_angle_min=lidar.angle_min,
                      sensor_angle_max=lidar.angle_max, sensor_range_min=lidar.range_min,
                      sensor_range_max=lidar_visible_range(lidar),
                      detection_probability=0.99, clutter_per_scan=0.01)
    return {k: float(v) for k, v in params.items()}


def _layout_world(layout: str) -> SimConfig:
    if layout == 'default':
        return load_world(worlds_directory() / 'default.yaml')
    return load_world(worlds_directory() / f'{layout}.yaml')


def world_and_map(layout: str) -> tuple:
    """(SimConfig of the world, the EKF's map (P, 2), world_to_map (W,)): the map is the
    world's posts except for the map errors; world_to_map gives each world post's index in
    the map, -1 for a post the map has in the wrong place (the oracle skips it)."""
    if layout == NOISY_ODOMETRY:
        base, posts, world_to_map = world_and_map('default')
        slip = base.slip
        slip = dataclasses.replace(slip, sigma_x=slip.sigma_x * SLIP_FACTOR,
                                   sigma_y=slip.sigma_y * SLIP_FACTOR,
                                   sigma_yaw=slip.sigma_yaw * SLIP_FACTOR)
        return dataclasses.replace(base, slip=slip), posts, world_to_map
    if layout in MAP_ERRORS:
        base = _layout_world('default')
        posts = base.world.post_array
        k = CHANGED_POST
        if layout == 'moved_post':
            moved = posts.copy()
            moved[k] += MOVE
            world = dataclasses.replace(base.world, posts=tuple(map(tuple, moved)))
            world_to_map = np.arange(len(posts))
            world_to_map[k] = -1
        elif layout == 'missing_post':
            kept = [i for i in range(len(posts)) if i != k]
            world = dataclasses.replace(
                base.world, posts=tuple(map(tuple, posts[kept])),
                post_diameters=tuple(base.world.post_diameters[i] for i in kept))
            world_to_map = np.array(kept)
        else:
            world = dataclasses.replace(base.world,
                                        cylinders=base.world.cylinders + (UNMAPPED_OBJECT,))
            world_to_map = np.arange(len(posts))
        return dataclasses.replace(base, world=world), posts, world_to_map
    base = _layout_world(layout)
    posts = base.world.post_array
    return base, posts, np.arange(len(posts))


def with_sensor(base: SimConfig, sensor: str) -> SimConfig:
    if sensor in ('camera', 'camera_r'):
        return dataclasses.replace(base, lidar=dataclasses.replace(LIDAR, enabled=False),
                                   landmark_sensor=CAMERA)
    return dataclasses.replace(base, lidar=LIDAR if sensor == 'lidar' else LIDAR360)


def cells() -> list:
    """(name, sensor, layout, motion) of every cell of the table."""
    out = [(f'{s}/{l}/{m}', s, l, m) for s in SENSORS for l in LAYOUTS for m in MOTIONS]
    out += [(f'{s}/{NOISY_ODOMETRY}/{m}', s, NOISY_ODOMETRY, m) for s in ('lidar', 'camera_r')
            for m in MOTIONS]
    out += [(f'lidar/{e}/{m}', 'lidar', e, m) for e in MAP_ERRORS for m in MOTIONS]
    return out


def pipeline_config(sensor: str, layout: str, motion: str, seed: int, quick: bool,
                    initialization: str = 'known') -> tuple:
    """(PipelineConfig, world_to_map) of one run."""
    base, posts, world_to_map = world_and_map(layout)
    sim = with_sensor(base, sensor)
    params = dict(sensor_params(sensor), initialization=initialization)
    common = dict(sim=sim, seed=seed, ekf_params=params,
                  map_posts=tuple(map(tuple, posts)))
    if motion == 'square':
        config = PipelineConfig(**common, control='follower', pose_source='truth',
                                duration=SQUARE_DURATION)
    else:
        low, high = BLIND_QUICK if quick else BLIND
        driver = Wander(base.world, CAMERA, seed + WANDER_SEEDS, blind_min=low, blind_max=high,
                        legs_between=1 if quick else 2)
        config = PipelineConfig(**common, control='driver', driver=driver,
                                duration=WANDER_QUICK if quick else WANDER_DURATION)
    return config, world_to_map


# --- one run -------------------------------------------------------------------------------------
def _bound(covariance) -> np.ndarray:
    """max(0.3 m, 3 sigma) per row, sigma = sqrt(largest eigenvalue of P_xy)."""
    values = np.linalg.eigvalsh(covariance[:, :2, :2]) if len(covariance) else np.zeros((0, 2))
    return np.maximum(OFF_FLOOR, 3.0 * np.sqrt(np.maximum(values[:, -1], 0.0)))


def _mahalanobis2(d, covariance) -> np.ndarray:
    out = np.full(len(d), np.inf)
    for i in range(len(d)):
        try:
            out[i] = float(d[i] @ np.linalg.solve(covariance[i, :2, :2], d[i]))
        except np.linalg.LinAlgError:
            pass
    return out


def _transitions(status, into: str) -> int:
    status = np.asarray(status, dtype=object)
    if not status.size:
        return 0
    entered = (status[1:] == into) & (status[:-1] != into)
    return int(entered.sum() + (status[0] == into))


def analyse(trace, oracle_pose, world_to_map) -> dict:
    """One run's figures (module doc)."""
    e, t = trace.ekf, trace.t
    world_to_map = np.asarray(world_to_map, dtype=int)
    with_detections = [s for s, n in zip(trace.scan_t, trace.scan_detections) if n > 0]
    first = with_detections[0] if with_detections else math.inf
    after = t >= first - 1e-9
    published = np.asarray(e.published, dtype=bool) & after
    d = e.pose[:, :2] - trace.truth[:, :2]
    error = np.hypot(d[:, 0], d[:, 1])
    rows = np.flatnonzero(published)
    rmse = float(np.sqrt(np.mean(error[rows] ** 2))) if rows.size else math.nan
    od = oracle_pose[:, :2] - trace.truth[:, :2]
    oracle_error = np.hypot(od[:, 0], od[:, 1])
    oracle_rmse = float(np.sqrt(np.mean(oracle_error[rows] ** 2))) if rows.size else math.nan
    inside = off = 0
    if rows.size:
        d2 = _mahalanobis2(d[rows], e.covariance[rows])
        inside = float(np.mean(d2 <= CHI2_99_2DOF))
        off = int(np.sum(error[rows] > _bound(e.covariance[rows])))
    counts = dict(unmapped=0, false=0, wrong=0)
    for truth, status, post in zip(trace.landmark_truth, trace.landmark_status,
                                   trace.landmark_post):
        accepted = status == ACCEPTED
        counts['unmapped'] += int(np.sum(accepted & (truth == -2)))
        counts['false'] += int(np.sum(accepted & (truth == -1)))
        real = accepted & (truth >= 0)
        expected = world_to_map[truth[real]]
        counts['wrong'] += int(np.sum((expected >= 0) & (post[real] != expected)))
    return dict(
        published_fraction=float(published.sum() / max(1, after.sum())) if after.any()
        else 0.0,
        rmse_m=rmse, oracle_rmse_m=oracle_rmse,
        rmse_ratio=rmse / oracle_rmse if rows.size and oracle_rmse > 0 else math.nan,
        inside_99=inside if rows.size else math.nan, off_poses=off,
        unmapped_associations=counts['unmapped'], false_associations=counts['false'],
        wrong_post_associations=counts['wrong'],
        lost_transitions=_transitions(e.status, 'LOST'),
        ambiguous_transitions=_transitions(e.status, 'AMBIGUOUS'),
        odometry_final_error_m=float(np.hypot(*(trace.odom_map[-1, :2] - trace.truth[-1, :2])))
        if len(trace.t) else math.nan,
        duration_s=float(trace.duration),
        detections=int(sum(trace.scan_detections)),
        unmapped_detections=int(sum(np.sum(x == -2) for x in trace.landmark_truth)),
        false_detections=int(sum(np.sum(x == -1) for x in trace.landmark_truth)))


def run_cell(job, duration=None) -> dict:
    """One cell on one seed (a worker's job): the figures, and the decimated paths when the
    job asks for them (for the plot); a run that fails is reported with its reason (``error``)
    instead of ending the experiment and losing the others. ``duration``: [s] of sim time
    instead of the motion's own (a short run that checks the cell's set-up, not its figures)."""
    try:
        return _run_cell(job, duration)
    except Exception as error:          # noqa: BLE001 - reported, with its reason
        return dict(cell=job[0], seed=job[4], error=f'{type(error).__name__}: {error}')


def _run_cell(job, duration=None) -> dict:
    name, sensor, layout, motion, seed, quick, keep_path = job
    config, world_to_map = pipeline_config(sensor, layout, motion, seed, quick)
    if duration is not None:
        config = dataclasses.replace(config, duration=float(duration))
    pipeline = Pipeline(config)
    trace = pipeline.run()
    oracle_pose, _ = run_oracle(trace, pipeline.ekf_processor.config.ekf, world_to_map)
    if len(oracle_pose) != len(trace.t):
        raise RuntimeError(f'{name} seed {seed}: the oracle has {len(oracle_pose)} rows, the '
                           f'trace {len(trace.t)}')
    result = analyse(trace, oracle_pose, world_to_map)
    result.update(cell=name, seed=seed)
    if motion == 'wander':
        # What the wander promises, measured on the truth: vy = 0, at most 0.3 m/s, in the
        # room, stretches with no landmark in view of the forward sensor.
        x0, x1, y0, y1 = room_of(config.sim.world)
        truth = trace.truth
        stretches = blind_stretches(trace.t, truth, CAMERA, config.sim.world.circles())
        result.update(
            max_command_vy=float(np.max(np.abs(trace.command[:, 1]))),
            max_command_speed=float(np.max(np.hypot(trace.command[:, 0],
                                                    trace.command[:, 1]))),
            inside_room=bool(np.all((truth[:, 0] > x0) & (truth[:, 0] < x1)
                                    & (truth[:, 1] > y0) & (truth[:, 1] < y1))),
            longest_blind_s=max(stretches, default=0.0),
            blind_stretches_30s=sum(s >= 30.0 for s in stretches))
    if keep_path:
        every = max(1, len(trace.t) // 2000)
        ekf_pose = np.where(trace.ekf.published[:, None], trace.ekf.pose, np.nan)
        result['path'] = dict(truth=trace.truth[::every, :2].tolist(),
                              odometry=trace.odom_map[::every, :2].tolist(),
                              ekf=ekf_pose[::every, :2].tolist(),
                              oracle=oracle_pose[::every, :2].tolist(),
                              posts=trace.posts.tolist())
    return result


def run_global(job, duration=None) -> dict:
    """One global-start trial (module doc); a failed one is reported with its reason.
    ``duration``: [s] of sim time instead of GLOBAL_DURATION (as run_cell's)."""
    try:
        return _run_global(job, duration)
    except Exception as error:          # noqa: BLE001 - reported, with its reason
        return dict(cell=job[0], seed=job[3], error=f'{type(error).__name__}: {error}')


def _run_global(job, duration=None) -> dict:
    name, sensor, layout, seed = job
    base, posts, _ = world_and_map(layout)
    pose = Arena(posts).sample_pose(np.random.default_rng(seed))
    sim = with_sensor(dataclasses.replace(base, initial_pose=tuple(pose)), sensor)
    config = PipelineConfig(sim=sim, seed=seed, control='schedule', twist_schedule=GENTLE,
                            duration=GLOBAL_DURATION if duration is None else float(duration),
                            map_posts=tuple(map(tuple, posts)),
                            ekf_params=dict(sensor_params(sensor), initialization='global'))
    trace = Pipeline(config).run()
    e = trace.ekf
    published = np.asarray(e.published, dtype=bool)
    error = np.hypot(*(e.pose[:, :2] - trace.truth[:, :2]).T)
    error[~np.isfinite(error)] = np.inf
    bound = np.full(len(error), OFF_FLOOR)
    if published.any():
        bound[published] = _bound(e.covariance[published])
    good = published & (error <= bound)
    false = int(np.sum(published & (error > bound)))
    localized = bool(good.any() and good[-1])
    first = float(trace.t[np.flatnonzero(good)[0]]) if good.any() else math.inf
    return dict(cell=name, seed=seed, pose=list(pose), localized=localized,
                time_to_localize_s=first, false_confidence=false,
                published_fraction=float(published.mean()) if published.size else 0.0)


# --- over seeds ----------------------------------------------------------------------------------
def map_jobs(function, jobs, workers=None, known=None, store=None) -> list:
    """function(job) for each job, in worker processes ('spawn'), in order; the results are
    those of a loop (each job is a function of its arguments). ``known``: a dict of results
    already computed, by (function name, job): those are not run again, and the new ones are
    added to it. ``store``: a JSON-lines file of results: those it holds are known, and each
    new one is appended as soon as it is done, so a run stopped part way keeps what it
    finished and the next one goes on from there."""
    jobs = list(jobs)
    known = {} if known is None else known
    if store is not None:
        known.update(load_store(store))
        path = Path(store)
        if path.is_file() and path.stat().st_size:
            with open(path, 'rb+') as f:          # a record cut off: end its line
                f.seek(-1, os.SEEK_END)
                if f.read(1) != b'\n':
                    f.write(b'\n')
    keys = [(function.__name__, job) for job in jobs]
    todo = [job for key, job in zip(keys, jobs) if key not in known]

    def keep(job, result):
        known[(function.__name__, job)] = result
        if store is not None:
            with open(store, 'a', encoding='utf-8') as f:
                f.write(json.dumps(dict(function=function.__name__,
                                        job=list(job) if isinstance(job, tuple) else job,
                                        result=_clean(result))) + '\n')

    workers = min(len(todo), workers or os.cpu_count() or 1)
    if workers <= 1:
        for job in todo:
            keep(job, function(job))
    elif todo:
        from ..offline.bags import typestore
        typestore()
        context = multiprocessing.get_context('spawn')
        with ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = {pool.submit(function, job): job for job in todo}
            for future in as_completed(futures):
                keep(futures[future], future.result())
    return [known[key] for key in keys]


def load_store(store) -> dict:
    """The results a map_jobs store holds, by (function name, job); a line that is not a
    whole record (a run killed while writing it) is skipped."""
    out: dict = {}
    try:
        lines = Path(store).read_text(encoding='utf-8').splitlines()
    except FileNotFoundError:
        return out
    for line in lines:
        try:
            record = json.loads(line)
            job = record['job']
            out[(record['function'], tuple(job) if isinstance(job, list) else job)] = \
                record['result']
        except (ValueError, KeyError, TypeError):
            continue
    return out


def _stats(values) -> dict:
    values = np.asarray(values, dtype=float)
    finite = values[np.isfinite(values)]
    if not values.size:
        return dict(min=None, median=None, max=None)
    if finite.size < values.size:   # a NaN (nothing published) is the worst case
        return dict(min=float(finite.min()) if finite.size else None, median=None, max=None,
                    undefined=int(values.size - finite.size))
    return dict(min=float(finite.min()), median=float(np.median(finite)),
                max=float(finite.max()))


def _meets(value, op: str, goal: float) -> bool:
    if value is None or not math.isfinite(value):
        return False
    return value >= goal if op == '>=' else value <= goal


def summarize_cell(runs: list) -> dict:
    """Figures over the runs that ran; a run that failed (``error``) fails every goal."""
    errors = [dict(seed=r['seed'], error=r['error']) for r in runs if 'error' in r]
    ran = [r for r in runs if 'error' not in r]
    figures = {k: _stats([r[k] for r in ran]) for k in FIGURES}
    if ran and 'longest_blind_s' in ran[0]:
        figures.update({k: _stats([r[k] for r in ran]) for k in WANDER_FIGURES})
        figures['inside_room'] = all(r['inside_room'] for r in ran)
    goals = {}
    for key, op, goal in GOALS:
        goals[key] = not errors and all(_meets(r[key], op, goal) for r in ran)
    return dict(seeds=[r['seed'] for r in runs], figures=figures, goals=goals,
                passed=all(goals.values()), errors=errors,
                runs=[{k: v for k, v in r.items() if k != 'path'} for r in runs])


def summarize_global(trials: list) -> dict:
    """Over the trials that ran; a failed trial (``error``) counts as not localized."""
    errors = [dict(seed=t['seed'], error=t['error']) for t in trials if 'error' in t]
    n = len(trials)
    trials = [t for t in trials if 'error' not in t]
    localized = sum(t['localized'] for t in trials)
    false = sum(t['false_confidence'] for t in trials)
    fraction = localized / n if n else 0.0
    times = [t['time_to_localize_s'] for t in trials]
    goals = {'localized_fraction': _meets(fraction, '>=', 0.95),
             'false_confidence': false == 0}
    return dict(trials=n, localized=localized, localized_fraction=fraction,
                false_confidence=false,
                false_confidence_trials=sum(t['false_confidence'] > 0 for t in trials),
                time_to_localize_s_median=float(np.median(times)) if times else None,
                goals=goals, passed=all(goals.values()), errors=errors,
                seeds=[t['seed'] for t in trials])


def main(out: Path, args) -> dict:
    seeds = args.seeds if args.seeds is not None else (args.seed,)
    trials = args.trials if args.trials is not None else (2 if args.quick else 10)
    return run(out, seeds=tuple(seeds), trials=trials, quick=bool(args.quick),
               resume=bool(getattr(args, 'resume', False)))


def run(out: Path, *, seeds=(0,), trials: int = 10, quick: bool = False,
        only=None, workers=None, known=None, resume: bool = False) -> dict:
    """The table over seeds; ``only``: a subset of cell names (tests), global part included
    only when ``trials`` > 0; ``known``: runs already made (see map_jobs). Each run is written
    to out/runs.jsonl as it ends; ``resume``: the runs already there are kept (the code must be
    the same), else the file starts empty."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    store = out / RUNS_FILE
    if not resume:
        store.unlink(missing_ok=True)
    started = time.perf_counter()
    table = [c for c in cells() if only is None or c[0] in only]
    path_cell = 'camera/default/wander'
    jobs = [(name, s, l, m, seed, quick, name == path_cell and seed == seeds[0])
            for name, s, l, m in table for seed in seeds]
    results = map_jobs(run_cell, jobs, workers, known, store)
    by_cell = {name: [r for r in results if r['cell'] == name] for name, *_ in table}
    summary = {name: summarize_cell(runs) for name, runs in by_cell.items()}
    global_cells = [(f'{s}/{l}', s, l) for l in LAYOUTS for s in SENSORS] if trials > 0 else []
    if only is not None:
        global_cells = [c for c in global_cells if c[0] in only]
    global_jobs = [(name, s, l, GLOBAL_SEEDS + seeds[0] + i)
                   for name, s, l in global_cells for i in range(trials)]
    global_results = (map_jobs(run_global, global_jobs, workers, known, store) if global_jobs
                      else [])
    global_summary = {name: summarize_global([r for r in global_results if r['cell'] == name])
                      for name, *_ in global_cells}
    failing = [n for n, c in summary.items() if not c['passed']] + \
        [f'global {n}' for n, c in global_summary.items() if not c['passed']]
    metrics = dict(
        cells=summary, global_start=global_summary, seeds=list(seeds), quick=quick,
        trials=trials, cells_total=len(summary) + len(global_summary),
        cells_passed=len(summary) + len(global_summary) - len(failing),
        failing=failing,
        wander_duration_s=WANDER_QUICK if quick else WANDER_DURATION,
        ekf_params={s: sensor_params(s) for s in SENSORS},
        wall_seconds=time.perf_counter() - started)
    written = [_plot_cells(out, summary, global_summary)]
    path = next((r['path'] for r in results if 'path' in r), None)
    if path is not None:
        written.append(_plot_path(out, path, f'{path_cell}, seed {seeds[0]}'))
    _write(out, metrics, written)
    return metrics


# --- report --------------------------------------------------------------------------------------
def _clean(value):
    """JSON without NaN/inf (null) and with plain types."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def _fmt(stats: dict, digits: int = 3) -> str:
    def one(v):
        if v is None:
            return '-'
        if float(v).is_integer() and abs(v) >= 1:
            return f'{int(v)}'
        return f'{v:.{digits}g}'
    if stats.get('undefined'):
        return f'{one(stats["min"])} / - / - ({stats["undefined"]} none)'
    return f'{one(stats["min"])} / {one(stats["median"])} / {one(stats["max"])}'


def _write(out: Path, metrics: dict, written: list) -> None:
    metrics = _clean(metrics)
    seeds = metrics['seeds']
    lines = ['# Robustness of the localizer across sensors, layouts, motions and map errors', '',
             f"Seeds {seeds[0]}-{seeds[-1]} ({len(seeds)}), "
             f"{'quick form (wander 150 s)' if metrics['quick'] else 'full form (wander 15 min)'};"
             f" {metrics['cells_passed']} of {metrics['cells_total']} cells meet every goal. "
             'Each figure: min / median / max over the seeds. A goal is met when it holds on '
             'every seed. Definitions: the module doc of experiments/robustness.py.', '',
             '| cell | published | RMSE [m] | oracle [m] | ratio | inside 99 % | off | '
             'unmapped acc. | false acc. | wrong post | LOST | AMBIG. | odometry end error [m] | '
             'longest blind [s] | result |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for name, cell in metrics['cells'].items():
        f = cell['figures']
        failed = [k for k, ok in cell['goals'].items() if not ok]
        result = 'pass' if not failed else '**FAIL**: ' + ', '.join(failed)
        lines.append('| ' + ' | '.join([
            f'`{name}`', _fmt(f['published_fraction']), _fmt(f['rmse_m']),
            _fmt(f['oracle_rmse_m']), _fmt(f['rmse_ratio']), _fmt(f['inside_99']),
            _fmt(f['off_poses']), _fmt(f['unmapped_associations']),
            _fmt(f['false_associations']), _fmt(f['wrong_post_associations']),
            _fmt(f['lost_transitions']), _fmt(f['ambiguous_transitions']),
            _fmt(f['odometry_final_error_m']),
            _fmt(f['longest_blind_s']) if 'longest_blind_s' in f else '-', result]) + ' |')
    lines += ['', 'Goals: published >= 0.95, ratio <= 1.25, inside 99 % >= 0.95, off = 0, '
              'unmapped acc. = 0 (false acc., wrong post, LOST, AMBIG.: reported, no goal).', '']
    if metrics['global_start']:
        lines += [f"## Global start ({metrics['trials']} trials per cell, 60 s each)", '',
                  '| cell | localized | false-confidence rows (trials) | time to localize, '
                  'median [s] | result |', '|---|---|---|---|---|']
        for name, cell in metrics['global_start'].items():
            failed = [k for k, ok in cell['goals'].items() if not ok]
            result = 'pass' if not failed else '**FAIL**: ' + ', '.join(failed)
            median = cell['time_to_localize_s_median']
            lines.append(f"| `{name}` | {cell['localized']}/{cell['trials']} | "
                         f"{cell['false_confidence']} ({cell['false_confidence_trials']}) | "
                         f"{'-' if median is None else f'{median:.3g}'} | {result} |")
        lines += ['', 'Goals: localized in >= 95 % of the trials, 0 false-confidence rows.', '']
    if metrics['failing']:
        lines += ['Failing cells: ' + ', '.join(f'`{n}`' for n in metrics['failing']), '']
    errors = [(name, e) for part in ('cells', 'global_start')
              for name, cell in metrics[part].items() for e in cell.get('errors', ())]
    if errors:
        lines += ['Runs that failed (they fail their cell):', '']
        lines += [f"- `{name}` seed {e['seed']}: {e['error']}" for name, e in errors]
        lines.append('')
    lines += [f'![{p}]({p})' for p in written]
    (out / 'report.md').write_text('\n'.join(lines) + '\n')
    (out / 'metrics.json').write_text(json.dumps(metrics, indent=2) + '\n')


def _plot_cells(out: Path, summary: dict, global_summary: dict) -> str:
    plt = plots._plt()
    names = list(summary) + [f'global {n}' for n in global_summary]
    goal_names = [g[0] for g in GOALS] + [g[0] for g in GLOBAL_GOALS]
    grid = np.full((len(names), len(goal_names)), np.nan)
    for i, name in enumerate(summary):
        for j, (key, _, _) in enumerate(GOALS):
            grid[i, j] = 1.0 if summary[name]['goals'][key] else 0.0
    for i, name in enumerate(global_summary, start=len(summary)):
        for j, (key, _, _) in enumerate(GLOBAL_GOALS, start=len(GOALS)):
            grid[i, j] = 1.0 if global_summary[name]['goals'][key] else 0.0
    fig, ax = plt.subplots(figsize=(9, 0.28 * len(names) + 1.5))
    from matplotlib.colors import ListedColormap
    ax.imshow(np.ma.masked_invalid(grid), cmap=ListedColormap(['#d62728', '#2ca02c']),
              vmin=0, vmax=1, aspect='auto')
    ax.set_yticks(range(len(names)), names, fontsize=7)
    ax.set_xticks(range(len(goal_names)), goal_names, rotation=30, ha='right', fontsize=8)
    ax.set_title('Goals per cell (green: met on every seed, red: failed, blank: n/a)')
    return plots.save(fig, out, 'cells.png')


def _plot_path(out: Path, path: dict, title: str) -> str:
    plt = plots._plt()
    fig, ax = plt.subplots(figsize=(7, 7))
    posts = np.array(path['posts'])
    ax.plot(posts[:, 0], posts[:, 1], 'ko', ms=4, label='posts')
    for key, style in (('truth', 'k-'), ('odometry', 'C1-'), ('ekf', 'C0-'), ('oracle', 'C2:')):
        xy = np.array(path[key], dtype=float)
        ax.plot(xy[:, 0], xy[:, 1], style, lw=0.8, label=key)
    ax.set_aspect('equal')
    ax.set_xlabel('x [m]')
    ax.set_ylabel('y [m]')
    ax.set_title(f'Wander: truth, odometry, published EKF, oracle ({title})')
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    return plots.save(fig, out, 'wander_path.png')


__all__ = ['cells', 'run', 'run_cell', 'run_global', 'analyse', 'sensor_params',
           'world_and_map', 'pipeline_config', 'CAMERA', 'LIDAR360']
