"""Pose time series from recorded messages: the frames of a run, whatever recorded them.

Works on message objects by field name, so rosbags' deserialised messages and rclpy's alike.
A course-scene recording holds only /tf (odom -> base_link, map -> base_link_ekf, map -> odom,
odom -> base_link_gt); our runs add /robot/ground_truth, /robot/odometry and /robot/odometry_ekf.
Everything is brought into `map` so estimates and ground truth compare directly.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.geometry import compose, quaternion_to_yaw, wrap_angle


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _pose_of_transform(t) -> tuple[float, float, float]:
    q = t.rotation
    return (t.translation.x, t.translation.y, quaternion_to_yaw(q.x, q.y, q.z, q.w))


def _pose_of_pose(p) -> tuple[float, float, float]:
    q = p.orientation
    return (p.position.x, p.position.y, quaternion_to_yaw(q.x, q.y, q.z, q.w))


@dataclass
class PoseSeries:
    """Stamped planar poses [s; m, m, rad], sorted by stamp, optionally with 3x3 covariances."""

    t: np.ndarray
    pose: np.ndarray                  # (N, 3)
    cov: np.ndarray | None = None     # (N, 3, 3)

    def __len__(self) -> int:
        return len(self.t)

    def at(self, times) -> np.ndarray:
        """Poses interpolated linearly at `times` (yaw unwrapped first); NaN outside the span."""
        times = np.asarray(times, dtype=float)
        out = np.full((len(times), 3), np.nan)
        if len(self.t) == 0:
            return out
        inside = (times >= self.t[0]) & (times <= self.t[-1])
        yaw = np.unwrap(self.pose[:, 2])
        for k, column in enumerate((self.pose[:, 0], self.pose[:, 1], yaw)):
            out[inside, k] = np.interp(times[inside], self.t, column)
        out[:, 2] = wrap_angle(out[:, 2])
        return out

    def cov_at(self, times) -> np.ndarray | None:
        """Covariance of the newest sample at or before each time (None if none recorded)."""
        if self.cov is None or len(self.t) == 0:
            return None
        idx = np.clip(np.searchsorted(self.t, times, side='right') - 1, 0, len(self.t) - 1)
        return self.cov[idx]


def _series(samples: list) -> PoseSeries:
    samples.sort(key=lambda s: s[0])
    t = np.array([s[0] for s in samples], dtype=float)
    pose = np.array([s[1] for s in samples], dtype=float).reshape(-1, 3)
    covs = [s[2] for s in samples]
    cov = None if not samples or any(c is None for c in covs) else np.array(covs)
    return PoseSeries(t, pose, cov)


def _cov3(flat36) -> np.ndarray:
    full = np.asarray(flat36, dtype=float).reshape(6, 6)
    idx = [0, 1, 5]
    return full[np.ix_(idx, idx)]


@dataclass
class Timeline:
    """Every transform edge and pose topic of a run, as time series."""

    edges: dict = field(default_factory=dict)     # (parent, child) -> list of (t, pose)
    static: dict = field(default_factory=dict)    # (parent, child) -> pose
    topics: dict = field(default_factory=dict)    # topic -> list of (t, pose, cov)

    def add(self, topic: str, msg) -> None:
        """Feed one message of /tf, /tf_static or a nav_msgs/Odometry topic."""
        if topic in ('/tf', '/tf_static'):
            for t in msg.transforms:
                key = (t.header.frame_id.lstrip('/'), t.child_frame_id.lstrip('/'))
                pose = _pose_of_transform(t.transform)
                if not all(math.isfinite(v) for v in pose):
                    continue
                if topic == '/tf_static':
                    self.static[key] = pose
                else:
                    self.edges.setdefault(key, []).append((_stamp(t.header), pose, None))
        elif hasattr(msg, 'pose') and hasattr(msg.pose, 'covariance'):
            self.topics.setdefault(topic, []).append(
                (_stamp(msg.header), _pose_of_pose(msg.pose.pose), _cov3(msg.pose.covariance)))

    def edge(self, parent: str, child: str) -> PoseSeries | None:
        if (parent, child) in self.edges:
            return _series(list(self.edges[(parent, child)]))
        return None

    def topic(self, name: str) -> PoseSeries | None:
        return _series(list(self.topics[name])) if self.topics.get(name) else None

    def map_to_odom(self) -> np.ndarray | None:
        """The (constant) start pose, from /tf_static or the first map -> odom on /tf."""
        if ('map', 'odom') in self.static:
            return np.array(self.static[('map', 'odom')])
        series = self.edge('map', 'odom')
        return series.pose[0] if series is not None and len(series) else None

    def in_map(self, odom_child: str) -> PoseSeries | None:
        """odom -> child brought into map by map -> odom."""
        series = self.edge('odom', odom_child)
        origin = self.map_to_odom()
        if series is None or origin is None:
            return None
        return PoseSeries(series.t, np.array([compose(origin, p) for p in series.pose]))

    def ground_truth(self) -> PoseSeries | None:
        return self.topic('/robot/ground_truth') or self.in_map('base_link_gt')

    def odometry(self) -> PoseSeries | None:
        return self.in_map('base_link')

    def ekf(self) -> PoseSeries | None:
        """The EKF pose in map, with covariance where /robot/odometry_ekf was recorded."""
        return self.topic('/robot/odometry_ekf') or self.edge('map', 'base_link_ekf')
