"""`square`: the whole system on the seed's square, the follower closing its loop on the EKF
(or on odometry).

Figures, all in map over the lap (from the start of the run to the 80th waypoint, or to the
end of the run if the lap is not completed):
    path_rmse_m       RMS distance of the TRUE position to the square path (what an observer
                      sees the robot do)
    ate_rmse_m        RMS distance between the true position and the estimate the follower
                      used (map -> base_link_ekf, or map -> odom -> base_link)
    heading_rmse_rad  RMS of true yaw - atan2(y, x) (the waypoints face away from the centre)
    lap_time_s        sim time from the start to the 80th waypoint (None: not completed)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core import metrics as core_metrics
from ..launching import NODES, SIMULATOR
from ..nodelogic.sim import TWO_ROBOT_HALF_SIDES, TWO_ROBOTS
from . import plots
from .report import position_errors, rms, write_report
from .runner import (BASE_TOPICS, LiveRun, RunSpec, posts_of, read_bag, robot_topics,
                     robot_view)

TITLE = 'Square trajectory'
TOPICS = BASE_TOPICS + ('/robot/odometry_ekf', '/landmarks', '/trajectory/goal',
                        '/trajectory/waypoints_reached', '/trajectory_waypoints',
                        '/ekf/diagnostics', '/robot/front_laser/scan')
SIDE_WAYPOINTS = 20
HALF_SIDE = 2.0


def run(out: Path, *, seed: int = 0, rtf: float = 0.0, sync: bool = True, pose_source: str = 'ekf',
        duration: float = 150.0, half_side: float = HALF_SIDE,
        waypoints_per_side: int = SIDE_WAYPOINTS, label: str = 'square') -> dict:
    from std_msgs.msg import Int32
    total = 4 * waypoints_per_side

    def lap_done(_elapsed, latest) -> bool:
        msg = latest.get('/trajectory/waypoints_reached')
        return msg is not None and msg.data >= total

    spec = RunSpec(out_dir=out, executables=(SIMULATOR,) + tuple(NODES), record_topics=TOPICS,
                   duration=duration, real_time_factor=rtf, sync=sync, pose_source=pose_source,
                   params={'omni_sim': {'seed': seed},
                           'trajectory_follower': {'half_side': half_side,
                                                   'waypoints_per_side': waypoints_per_side}},
                   stop_when=lap_done, watch_topics={'/trajectory/waypoints_reached': Int32},
                   label=f'{label} ({pose_source})')
    record = LiveRun(spec).execute()
    return analyse(out, record.t0, pose_source, total, half_side)


def run_robots(out: Path, *, seed: int = 0, rtf: float = 0.0, sync: bool = True,
               pose_source: str = 'ekf', duration: float = 150.0,
               waypoints_per_side: int = SIDE_WAYPOINTS, label: str = 'square') -> dict:
    """Two robots in one world (nodelogic.sim.TWO_ROBOTS): r1 on the 4 m square from the
    world's start pose (seed `seed`), r2 on the 2 m square inside it from the opposite corner
    (seed + 1), each robot's nodes in its namespace; the run ends when both laps are complete.
    OUT/<robot>/metrics.json (and report, plots) per robot, with `other_robot_detections`:
    the detections of that robot's detector that lie on the other robot's true body, none of
    them near a post; OUT/metrics.json holds both."""
    from std_msgs.msg import Int32
    total = 4 * waypoints_per_side
    names = [r.namespace for r in TWO_ROBOTS]
    reached = {n: f'/{n}/trajectory/waypoints_reached' for n in names}

    def laps_done(_elapsed, latest) -> bool:
        return all(latest.get(topic) is not None and latest[topic].data >= total
                   for topic in reached.values())

    topics = tuple(t for n in names for t in robot_topics(TOPICS, n))
    spec = RunSpec(out_dir=out, executables=(SIMULATOR,) + tuple(NODES),
                   record_topics=tuple(dict.fromkeys(topics)), duration=duration,
                   real_time_factor=rtf, sync=sync, pose_source=pose_source,
                   params={'omni_sim': {'seed': seed},
                           '/**/trajectory_follower': {'waypoints_per_side': waypoints_per_side}},
                   stop_when=laps_done, watch_topics={t: Int32 for t in reached.values()},
                   label=f'{label}, two robots ({pose_source})', robots=len(TWO_ROBOTS))
    record = LiveRun(spec).execute()
    data = read_bag(out / 'bag')
    views = {n: robot_view(data, n) for n in names}
    result = {'robots': {}}
    for (name, view), half_side, other in zip(views.items(), TWO_ROBOT_HALF_SIDES,
                                              reversed(list(views.values()))):
        figures = analyse(out / name, record.t0, pose_source, total, half_side, data=view,
                          title=f'{TITLE}, robot {name}')
        figures['other_robot_detections'] = other_robot_detections(view, other)
        figures['scans_seeing_other_robot'] = scans_seeing(view, other)
        figures['half_side_m'] = half_side
        write_report(out / name, f'{TITLE}, robot {name} (pose_source: {pose_source})',
                     figures, ['path.png', 'position_error.png'], notes=(
                         f'Robot {name} of two in one world, on the {2 * half_side:g} m square; '
                         '`scans_seeing_other_robot`: its scans with at least three beams '
                         'ending on the other robot\'s body; `other_robot_detections`: its '
                         'detector\'s outputs (posts as it sees them) on that body.'))
        result['robots'][name] = figures
    for key in ('ate_rmse_m', 'waypoints_reached', 'lap_time_s', 'other_robot_detections',
                'scans_seeing_other_robot'):
        for name in names:
            result[f'{name}_{key}'] = result['robots'][name][key]
    write_report(out, f'{TITLE}, two robots (pose_source: {pose_source})', result,
                 [f'{n}/path.png' for n in names], notes=(
                     'Two robots in one world, each with its own nodes in its namespace; each '
                     "robot's figures in its directory."))
    return result


def other_robot_detections(robot, other, margin: float = 0.15) -> int:
    """Detections (/landmarks, range and bearing in base_link) of `robot` whose position in
    map, placed with its true pose, lies within the other robot's footprint circle (its
    circumscribed radius) plus `margin` of the other's true position and farther than 0.3 m
    from every post: a detector output made by the other robot's body."""
    import math
    from .runner import stamp_of
    truth, other_truth = robot.timeline().ground_truth(), other.timeline().ground_truth()
    posts = posts_of(robot)
    msgs = robot.get('/landmarks')
    if truth is None or other_truth is None or not msgs:
        return 0
    radius = math.hypot(*_body_extents()) + margin
    stamps = np.array([stamp_of(m) for _, m in msgs])
    poses, others = truth.at(stamps), other_truth.at(stamps)
    count = 0
    for (_, msg), pose, there in zip(msgs, poses, others):
        for lm in msg.landmarks:
            angle = pose[2] + lm.bearing
            x, y = pose[0] + lm.range * math.cos(angle), pose[1] + lm.range * math.sin(angle)
            near_post = posts is not None and len(posts) and \
                np.min(np.hypot(posts[:, 0] - x, posts[:, 1] - y)) < 0.3
            if not near_post and math.hypot(x - there[0], y - there[1]) <= radius:
                count += 1
    return count


def _body_extents():
    from ..sim import load_world
    from ..sim.fleet import body_half_extents
    from ..sim.world import default_world_path
    return body_half_extents(load_world(default_world_path()))


def scans_seeing(robot, other, min_beams: int = 3, margin: float = 0.02) -> int:
    """Scans of `robot` (its recorded LiDAR scans, placed with its true pose and the
    base_link -> laser transform) with at least `min_beams` beams ending within `margin` of
    the other robot's true footprint: the scans in which the other robot is in its view."""
    import math
    from .runner import stamp_of
    truth, other_truth = robot.timeline().ground_truth(), other.timeline().ground_truth()
    mount = robot.timeline().static.get(('base_link', 'front_laser'))
    msgs = robot.get('/robot/front_laser/scan')
    if truth is None or other_truth is None or mount is None or not msgs:
        return 0
    half_x, half_y = _body_extents()
    stamps = np.array([stamp_of(m) for _, m in msgs])
    poses, others = truth.at(stamps), other_truth.at(stamps)
    seen = 0
    for (_, msg), pose, there in zip(msgs, poses, others):
        ranges = np.asarray(msg.ranges, dtype=float)
        angles = msg.angle_min + msg.angle_increment * np.arange(len(ranges))
        ok = np.isfinite(ranges) & (ranges >= msg.range_min) & (ranges <= msg.range_max)
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        lx = pose[0] + c * mount[0] - s_ * mount[1]
        ly = pose[1] + s_ * mount[0] + c * mount[1]
        heading = pose[2] + mount[2] + angles[ok]
        x, y = lx + ranges[ok] * np.cos(heading), ly + ranges[ok] * np.sin(heading)
        dx, dy = x - there[0], y - there[1]
        co, so = math.cos(there[2]), math.sin(there[2])
        bx, by = co * dx + so * dy, -so * dx + co * dy
        hits = np.sum((np.abs(bx) <= half_x + margin) & (np.abs(by) <= half_y + margin))
        seen += int(hits >= min_beams)
    return seen


def main(out: Path, args) -> dict:
    robots = getattr(args, 'robots', 1)
    go = run if robots == 1 else run_robots
    if args.quick:   # the same square with 5 waypoints a side (0.8 m apart): half the time
        return go(out, seed=args.seed, rtf=args.rtf, sync=args.sync,
                  pose_source=args.pose_source, duration=90.0, waypoints_per_side=5)
    return go(out, seed=args.seed, rtf=args.rtf, sync=args.sync, pose_source=args.pose_source)


def analyse(out: Path, t0: float, pose_source: str, total: int, half_side: float,
            data=None, title: str = TITLE) -> dict:
    """The figures of a run's bag (OUT/bag, or `data`: one robot's view of a bag of two)."""
    data = read_bag(out / 'bag') if data is None else data
    out.mkdir(parents=True, exist_ok=True)
    timeline = data.timeline()
    truth = timeline.ground_truth()
    feedback = timeline.edge('map', 'base_link_ekf') if pose_source == 'ekf' \
        else timeline.odometry()
    ekf = timeline.ekf()
    if truth is None or feedback is None:
        raise RuntimeError('the bag lacks the ground truth or the feedback pose')
    reached = [(t, m.data) for t, m in data.get('/trajectory/waypoints_reached')]
    times = np.array([t for t, _ in reached]) if reached else np.array([])
    counts = np.array([c for _, c in reached]) if reached else np.array([])
    lap = core_metrics.lap_time(times, counts, total, start_time=t0)
    t_end = t0 + lap if lap is not None else truth.t[-1]
    in_lap = (truth.t >= t0) & (truth.t <= t_end)
    gt = truth.pose[in_lap]
    est_t, est_err = position_errors(feedback, truth)
    ate = est_err[(est_t >= t0) & (est_t <= t_end)]
    result = {
        'pose_source': pose_source,
        'waypoints_reached': int(counts.max()) if counts.size else 0,
        'waypoints_total': total,
        'path_rmse_m': core_metrics.path_rmse(gt, half_side),
        'path_max_m': float(np.max(core_metrics.path_errors(gt, half_side))),
        'ate_rmse_m': rms(ate),
        'ate_max_m': float(np.max(ate)) if ate.size else float('nan'),
        'heading_rmse_rad': core_metrics.heading_rmse(gt),
        'lap_time_s': lap,
    }
    odom = timeline.odometry()
    if odom is not None:
        t, err = position_errors(odom, truth)
        result['odom_position_rmse_m'] = rms(err[(t >= t0) & (t <= t_end)])
    if ekf is not None:
        t, err = position_errors(ekf, truth)
        result['ekf_position_rmse_m'] = rms(err[(t >= t0) & (t <= t_end)])

    written = [plots.square_plane(out, truth, odom, ekf,
                                  title=f'Square, feedback on {pose_source}: path in the plane',
                                  half_side=half_side, t0=t0, t_end=t_end,
                                  posts=posts_of(data)),
               plots.errors_over_time(out, truth, {'odometry': odom, 'EKF': ekf}, t0=t0,
                                      title=f'{title}: position error vs ground truth')]
    lap_text = f'{lap:.1f} s' if lap is not None else 'not completed'
    write_report(out, f'{title} (pose_source: {pose_source})', result, written, notes=(
        f'The follower closed its loop on **{pose_source}**. {result["waypoints_reached"]} of '
        f'{total} waypoints reached; lap {lap_text}. `path_rmse_m` is the true position\'s '
        'distance to the square; `ate_rmse_m` the error of the pose the follower used; '
        '`heading_rmse_rad` the true yaw against atan2(y, x).'))
    return result
