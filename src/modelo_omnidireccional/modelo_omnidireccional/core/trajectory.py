"""The square trajectory of the seed: waypoints, the nearest start and the distance to the path.

All poses and points are in ``map`` (REP 105): (x [m], y [m], theta [rad]).

The square is centred on the map origin with corners, in counter-clockwise order,

    corner 0 = ( h, -h),  corner 1 = ( h,  h),  corner 2 = (-h,  h),  corner 3 = (-h, -h)

with ``h`` the half side. The default ``h = 2.0 m`` gives the seed's corners (2, -2) ->
(2, 2) -> (-2, 2) -> (-2, -2), a 4 m side; the course statement speaks of a "2 m side",
which is ``half_side=1.0``. We default to the seed's corners because the course scene
starts the robot on (-2, 2), a corner of the 4 m square (map -> odom, platform.md).

Which points are the waypoints (``per_side = n``):

* ``ccw``: side k runs from corner k to corner k+1 (k = 0..3, wrapping). Each side
  contributes n points equally spaced by ``2h / n``, EXCLUDING its start corner and
  INCLUDING its end corner, so every corner appears exactly once and the spacing is the
  same across corners. The list therefore begins just after corner 0, at (h, -h + 2h/n),
  and ends on corner 0; with the defaults corner 1 is index 19, corner 2 index 39,
  corner 3 index 59 and corner 0 index 79.
* ``cw``: the same rule walking corner 0 -> 3 -> 2 -> 1 -> 0. It is the same set of
  points in the reversed cyclic order: ``cw == np.roll(ccw[::-1], -1, axis=0)``, so it too
  begins next to corner 0 and ends on corner 0.

Each waypoint faces away from the centre, theta_i = atan2(y_i, x_i), whatever the
direction (the seed's choice; it is not the direction of travel).

Where the lap starts is not a property of the list: the follower starts at the waypoint
nearest the robot (``nearest_waypoint_index``) and wraps around.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import validation as check
from .errors import ConfigError

DIRECTIONS = ('ccw', 'cw')


@dataclass(frozen=True)
class SquareConfig:
    """The square trajectory's parameters; defaults are the seed's."""

    half_side: float = 2.0     # h [m]: corners at (+-h, +-h) in map; side 2h
    per_side: int = 20         # waypoints per side (start corner excluded, end corner included)
    direction: str = 'ccw'     # 'ccw' (seed) or 'cw', seen from +z

    def __post_init__(self):
        _check_half_side(self.half_side)
        value = self.per_side
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(value) or value != int(value) or value < 1:
            raise ConfigError(f'per_side must be a whole number >= 1, got {value!r}')
        # ROS integer parameters may arrive as 20.0 from YAML/launch files; store an int.
        object.__setattr__(self, 'per_side', int(value))
        if self.direction not in DIRECTIONS:
            raise ConfigError(f"direction must be 'ccw' or 'cw', got {self.direction!r}")

    @property
    def spacing(self) -> float:
        """Distance between consecutive waypoints [m], the same across corners."""
        return 2.0 * self.half_side / self.per_side

    @property
    def count(self) -> int:
        """Number of waypoints in one lap (4 * per_side)."""
        return 4 * self.per_side

    def corners(self) -> np.ndarray:
        """(4, 2) corners [m] in the order they are visited, starting at corner 0 (h, -h)."""
        return square_corners(self.half_side, self.direction)

    def waypoints(self) -> np.ndarray:
        """(4 * per_side, 3) waypoints (x [m], y [m], theta [rad]) in map; see the module doc."""
        corners = self.corners()
        sides = []
        for k in range(4):
            start, end = corners[k], corners[(k + 1) % 4]
            # linspace lands exactly on the end corner, so corners compare equal to themselves.
            sides.append(np.linspace(start, end, self.per_side + 1)[1:])
        xy = np.concatenate(sides)
        theta = np.arctan2(xy[:, 1], xy[:, 0])
        return np.column_stack([xy, theta])


def _check_half_side(half_side) -> None:
    check.number('half_side', half_side, minimum=0.0, strict=True)   # [m]


def square_corners(half_side: float = 2.0, direction: str = 'ccw') -> np.ndarray:
    """(4, 2) corners [m] in map, starting at corner 0 (h, -h), in visiting order."""
    _check_half_side(half_side)
    if direction not in DIRECTIONS:
        raise ConfigError(f"direction must be 'ccw' or 'cw', got {direction!r}")
    h = float(half_side)
    ccw = np.array([[h, -h], [h, h], [-h, h], [-h, -h]])
    return ccw if direction == 'ccw' else ccw[[0, 3, 2, 1]]


def square_waypoints(half_side: float = 2.0, per_side: int = 20,
                     direction: str = 'ccw') -> np.ndarray:
    """(4 * per_side, 3) waypoints (x [m], y [m], theta [rad]) in map.

    Defaults: the seed's 80 waypoints on the square (2, -2) -> (2, 2) -> (-2, 2) -> (-2, -2),
    counter-clockwise, 0.2 m apart, each facing away from the centre. Which points are
    included (end corners, not start corners) is described in the module docstring.
    Raises ConfigError on an invalid parameter."""
    return SquareConfig(half_side=half_side, per_side=per_side, direction=direction).waypoints()


def nearest_waypoint_index(waypoints, position) -> int:
    """Index of the waypoint nearest (Euclidean, x-y only) to ``position`` [m] in map.

    ``position`` may be a pose (x, y, theta); theta is ignored, since the follower turns
    in place as needed. Ties go to the lowest index. The caller checks that ``position``
    is finite (a NaN position has no nearest waypoint)."""
    points = np.asarray(waypoints, dtype=float)[:, :2]
    x, y = float(position[0]), float(position[1])
    squared = (points[:, 0] - x) ** 2 + (points[:, 1] - y) ** 2
    return int(np.argmin(squared))


def distance_to_square(points, half_side: float = 2.0) -> np.ndarray:
    """Distance [m] from each point to the square PATH (its boundary, not the filled square).

    ``points``: (..., 2) positions (x, y) [m] in map; returns shape (...,). For a point
    with a = |x|, b = |y| this is |signed distance to the box|:

        outside (a > h or b > h):  hypot(max(a - h, 0), max(b - h, 0))
        inside  (a <= h, b <= h):  h - max(a, b)

    It is independent of the waypoints (the continuous path), so the path RMSE of a run is
    ``sqrt(mean(distance_to_square(xy, h) ** 2))``. A non-finite point gives NaN, so the
    caller sees it instead of a silently wrong metric."""
    _check_half_side(half_side)
    p = np.asarray(points, dtype=float)
    if p.shape[-1:] != (2,):
        raise ValueError(f'points must have shape (..., 2), got {p.shape}')
    q = np.abs(p) - float(half_side)              # per-axis excess over the half side
    outside = np.hypot(np.maximum(q[..., 0], 0.0), np.maximum(q[..., 1], 0.0))
    inside = np.minimum(np.maximum(q[..., 0], q[..., 1]), 0.0)
    return np.abs(outside + inside)
