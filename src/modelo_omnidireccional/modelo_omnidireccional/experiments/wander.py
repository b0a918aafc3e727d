"""The wander: a long seeded drive as a differential-drive robot moves (vy = 0), with long
stretches in which a forward sensor sees no landmark.

A closed loop on ground truth (the pipeline's ``control='driver'``) alternates
  legs      to random goals in the room (uniform, at least CLEARANCE from every landmark and
            the walls, on a straight path that passes no landmark closer than CLEARANCE):
            turn in place towards the goal, then drive at up to ``speed`` [m/s] steering
            onto it;
  blind     a stretch of ``blind_min``-``blind_max`` s (uniform) in which no landmark is in
            view of the forward sensor: go to a pose facing away from every landmark (found
            by sampling, checked with a field of view BLIND_FOV_MARGIN wider and a range
            BLIND_RANGE_MARGIN longer than the sensor's, at both ends of its shuttle), turn
            to its heading, then shuttle back and forth along that heading (forward and in
            reverse, BLIND_SPEED) for the stretch.
Legs come ``legs_between`` at a time between blind stretches. Everything is drawn from the
driver's own generator (its seed), and the loop reads only the true pose, so a run is a
function of the seeds. The body slip (0.98 x, 1.10 yaw and the Wiener noise) makes the
odometry drift metres over a 15-minute run.
"""
from __future__ import annotations

import math

import numpy as np

from ..core.geometry import wrap_angle
from ..sim.landmarks import LandmarkSensorConfig, visible

CLEARANCE = 0.6          # [m] goals and paths from landmarks; goals from the walls
BLIND_FOV_MARGIN = 0.25  # [rad] on each side of the sensor's field of view, for blind poses
BLIND_RANGE_MARGIN = 1.0  # [m]
BLIND_SHUTTLE = 0.6      # [m] length of the shuttle
BLIND_SPEED = 0.12       # [m/s]
TURN_RATE = 0.8          # [rad/s] at most
HEADING_GAIN = 1.5       # [1/s]
ARRIVED = 0.15           # [m]
FACED = 0.03             # [rad]


def room_of(world, margin: float = 1.3) -> tuple:
    """(x_min, x_max, y_min, y_max) [m]: the walls' bounding box, or without walls the posts'
    bounding box grown by ``margin``."""
    walls = world.segments()
    if len(walls):
        xs, ys = walls[:, [0, 2]].ravel(), walls[:, [1, 3]].ravel()
        return float(xs.min()), float(xs.max()), float(ys.min()), float(ys.max())
    posts = world.post_array
    return (float(posts[:, 0].min() - margin), float(posts[:, 0].max() + margin),
            float(posts[:, 1].min() - margin), float(posts[:, 1].max() + margin))


def landmark_circles(world) -> np.ndarray:
    """(K, 3) (x, y, radius) of everything post-like in the world (posts and cylinders)."""
    return world.circles()


def blind(sensor: LandmarkSensorConfig, pose, circles) -> bool:
    """No landmark of circles (K, 3) in view of ``sensor`` from pose (x, y, yaw)."""
    return not visible(sensor, pose, circles).any()


def blind_stretches(t, poses, sensor: LandmarkSensorConfig, circles) -> list:
    """Lengths [s] of the stretches of rows (t [s], poses in map) in which no landmark of
    circles is in view of the sensor."""
    seen = [visible(sensor, p, circles).any() for p in poses]
    out, start = [], None
    for i, s in enumerate(seen):
        if not s and start is None:
            start = i
        if s and start is not None:
            out.append(float(t[i] - t[start]))
            start = None
    if start is not None:
        out.append(float(t[-1] - t[start]))
    return out


class Wander:
    """The driver: ``wander(t [s], true pose in map) -> (vx [m/s], 0, wz [rad/s])``."""

    def __init__(self, world, sensor: LandmarkSensorConfig, seed: int, *, speed: float = 0.3,
                 blind_min: float = 30.0, blind_max: float = 120.0, legs_between: int = 2,
                 wall_margin: float = 0.7):
        self.room = room_of(world)
        self.circles = landmark_circles(world)
        self.sensor = sensor
        # The widened sensor a blind pose is checked with (never visible, always enabled).
        self._wide = LandmarkSensorConfig(
            enabled=True, mount_x=sensor.mount_x, mount_y=sensor.mount_y,
            mount_yaw=sensor.mount_yaw,
            angle_min=max(-math.pi, sensor.angle_min - BLIND_FOV_MARGIN),
            angle_max=min(math.pi, sensor.angle_max + BLIND_FOV_MARGIN),
            range_min=0.0, range_max=sensor.range_max + BLIND_RANGE_MARGIN)
        self.speed = float(speed)
        self.blind_min, self.blind_max = float(blind_min), float(blind_max)
        self.legs_between = int(legs_between)
        self.wall_margin = float(wall_margin)
        self.rng = np.random.default_rng(seed)
        self._plan: list = []      # ('goto', (x, y)) | ('face', yaw) | ('shuttle', ...)
        self._legs = 0
        self._mode = None
        self.blind_stretches: list = []   # (t_start, t_end) [s] planned (for the record)

    # --- planning ----------------------------------------------------------------------------
    def _inside(self, xy, margin) -> bool:
        x0, x1, y0, y1 = self.room
        return x0 + margin <= xy[0] <= x1 - margin and y0 + margin <= xy[1] <= y1 - margin

    def _clear(self, a, b) -> bool:
        """The straight path a -> b passes no landmark closer than CLEARANCE, or, from a start
        already closer than that (the controller overshot a corner), closer than the start
        is: a path that leaves the margin is clear."""
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        d = b - a
        length2 = float(d @ d)
        centres = self.circles[:, :2]
        if length2 == 0.0:
            s = np.zeros(len(centres))
        else:
            s = np.clip((centres - a) @ d / length2, 0.0, 1.0)
        nearest = a + s[:, None] * d
        floor = np.minimum(CLEARANCE, np.hypot(*(centres - a).T) - 1e-9)
        return bool(np.all(np.hypot(*(centres - nearest).T) >= floor))

    def _random_goal(self, here):
        x0, x1, y0, y1 = self.room
        m = self.wall_margin
        for _ in range(2000):
            goal = self.rng.uniform((x0 + m, y0 + m), (x1 - m, y1 - m))
            if self._clear(goal, goal) and self._clear(here, goal) \
                    and math.dist(here, goal) > 1.0:
                return tuple(goal)
        raise RuntimeError('the wander finds no reachable goal in this room')

    def _blind_pose(self, here):
        """(start (x, y), heading, back (x, y)) of a shuttle with nothing in view, reachable
        on a clear straight path from here; None when none was found."""
        x0, x1, y0, y1 = self.room
        m = self.wall_margin
        for _ in range(3000):
            xy = self.rng.uniform((x0 + m, y0 + m), (x1 - m, y1 - m))
            heading = float(self.rng.uniform(-math.pi, math.pi))
            back = xy - BLIND_SHUTTLE * np.array([math.cos(heading), math.sin(heading)])
            if not (self._inside(back, m) and self._clear(xy, back) and self._clear(here, xy)):
                continue
            if blind(self._wide, (*xy, heading), self.circles) and \
                    blind(self._wide, (*back, heading), self.circles):
                return tuple(xy), heading, tuple(back)
        return None

    def _replan(self, t: float, pose) -> None:
        here = (float(pose[0]), float(pose[1]))
        if self._legs < self.legs_between:
            self._legs += 1
            self._plan = [('goto', self._random_goal(here))]
            return
        found = self._blind_pose(here)
        if found is None:   # nothing reachable from here: one more leg, then try again
            self._plan = [('goto', self._random_goal(here))]
            return
        self._legs = 0
        start, heading, back = found
        duration = float(self.rng.uniform(self.blind_min, self.blind_max))
        self._plan = [('goto', start), ('face', heading),
                      ('shuttle', (start, back, heading, duration))]

    # --- control -----------------------------------------------------------------------------
    def __call__(self, t: float, pose) -> tuple:
        x, y, yaw = (float(v) for v in pose)
        for _ in range(4):   # a finished step hands over to the next within the tick
            if not self._plan:
                self._replan(t, pose)
            kind, arg = self._plan[0]
            command = getattr(self, f'_{kind}')(t, x, y, yaw, arg)
            if command is not None:
                return command
            self._plan.pop(0)
            self._mode = None
        return 0.0, 0.0, 0.0

    def _goto(self, t, x, y, yaw, goal):
        dx, dy = goal[0] - x, goal[1] - y
        distance = math.hypot(dx, dy)
        if distance < ARRIVED:
            return None
        error = wrap_angle(math.atan2(dy, dx) - yaw)
        wz = max(-TURN_RATE, min(TURN_RATE, HEADING_GAIN * error))
        if abs(error) > 0.3:
            return 0.0, 0.0, wz   # turn in place first
        vx = min(self.speed, 0.6 * distance) * math.cos(error)
        return max(0.0, vx), 0.0, wz

    def _face(self, t, x, y, yaw, heading):
        error = wrap_angle(heading - yaw)
        if abs(error) < FACED:
            return None
        return 0.0, 0.0, max(-TURN_RATE, min(TURN_RATE, 2.0 * error))

    def _shuttle(self, t, x, y, yaw, arg):
        start, back, heading, duration = arg
        if self._mode is None:
            self._mode = dict(until=t + duration, forward=False)
            self.blind_stretches.append((t, t + duration))
        mode = self._mode
        if t >= mode['until']:
            return None
        # Position along the heading from the start (0) towards back (-BLIND_SHUTTLE).
        along = (x - start[0]) * math.cos(heading) + (y - start[1]) * math.sin(heading)
        if mode['forward'] and along >= -0.05:
            mode['forward'] = False
        elif not mode['forward'] and along <= -BLIND_SHUTTLE + 0.05:
            mode['forward'] = True
        # Hold the heading, and the line through start along it.
        across = -(x - start[0]) * math.sin(heading) + (y - start[1]) * math.cos(heading)
        direction = 1.0 if mode['forward'] else -1.0
        error = wrap_angle(heading - yaw) - direction * 0.8 * across
        wz = max(-TURN_RATE, min(TURN_RATE, 2.0 * error))
        return direction * BLIND_SPEED, 0.0, wz
