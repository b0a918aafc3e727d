"""The reference a localizer is measured against: a known-correspondence EKF.

It runs core.ekf.filter.LandmarkEkf (the localizer's own filter: the same state, the same R
and process noise from the same EkfConfig) on a finished run's EKF inputs, started at the
same known pose, but with no association and no global layer: every detection whose truth
says which post it came from updates the filter with that post; false detections, outliers
(truth -1) and objects that are not posts (truth -2) are skipped, and so are the detections
of posts the map has wrong (``world_to_map`` -1: a post the map keeps at another place). Its
error is what the localizer would reach if it never associated wrongly nor lost the pose.

Timing: each odometry message predicts with its pose increment over its interval, as the
localizer's default motion model does; a scan is applied to the state of the odometry of
its own instant (in the pipeline a scan's stamp is that of the instant's encoder reading;
one stamped later waits for the next odometry, one earlier is applied at the latest state).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from ..core.ekf import EkfConfig
from ..core.ekf.filter import LandmarkEkf
from ..core.errors import ConfigError
from ..core.geometry import between
from ..nodelogic.messages import pose2d_of, stamp_to_seconds


class KnownCorrespondenceEkf:
    """LandmarkEkf fed odometry increments and detections with their true posts.

    ``posts``: the map (P, 2) [m] the filter uses; ``world_to_map`` (W,) int: for each world
    post index (the truth indices), its index in ``posts`` or -1 to skip its detections."""

    def __init__(self, config: EkfConfig, initial_pose, posts, world_to_map):
        if not isinstance(config, EkfConfig):
            raise ConfigError(f'config must be an EkfConfig, got {type(config).__name__}')
        self.filter = LandmarkEkf(config, initial_pose, posts=np.asarray(posts, dtype=float))
        self.world_to_map = np.asarray(world_to_map, dtype=int).reshape(-1)
        self._odom_pose: Optional[np.ndarray] = None
        self._stamp: Optional[float] = None
        self.updates = 0

    @property
    def pose(self) -> np.ndarray:
        return self.filter.x[:3].copy()

    @property
    def covariance(self) -> np.ndarray:
        return self.filter.P[:3, :3].copy()

    def on_odometry(self, stamp: float, odom_pose) -> None:
        odom_pose = np.asarray(odom_pose, dtype=float)
        if self._odom_pose is not None:
            dt = stamp - self._stamp
            if dt <= 0.0:
                return   # a repeated or older stamp: the localizer refuses it too
            self.filter.predict(between(self._odom_pose, odom_pose), dt)
        self._odom_pose, self._stamp = odom_pose, float(stamp)

    def on_detections(self, detections, truth) -> None:
        """(M, 2) (range [m], bearing [rad]) in base_link, with their (M,) truth indices."""
        for z, index in zip(np.asarray(detections, dtype=float).reshape(-1, 2),
                            np.asarray(truth, dtype=int).reshape(-1)):
            if index < 0 or index >= len(self.world_to_map):
                continue
            post = int(self.world_to_map[index])
            if post < 0:
                continue
            if self.filter.update(z, post).accepted:
                self.updates += 1


def run_oracle(trace, config: EkfConfig, world_to_map=None) -> tuple:
    """(pose (N, 3), covariance (N, 3, 3)) of the oracle at the Trace's rows (after each
    instant's odometry and scan, as the trace records the EKFs), started where the primary
    EKF started (its initial_pose: the known start pose), on the map the EKFs were given
    (trace.map_posts). world_to_map None: the identity (the map is the world's)."""
    posts = trace.map_posts if trace.map_posts is not None else trace.posts
    if world_to_map is None:
        world_to_map = np.arange(len(trace.posts))
    start = np.asarray(trace.ekf.initial_pose, dtype=float)
    if not np.all(np.isfinite(start)):
        # A global start has no initial pose: the oracle starts at the truth.
        start = np.asarray(trace.truth[0], dtype=float) if len(trace.truth) else np.zeros(3)
    oracle = KnownCorrespondenceEkf(config, start, posts, world_to_map)
    by_stamp = {round(float(t) * 1e9): i for i, t in enumerate(trace.scan_t)}
    poses, covariances = [], []
    inputs = list(trace.ekf_inputs)
    started = False   # the localizer starts at the start pose at the first odometry message
    for i, (kind, msg, instant) in enumerate(inputs):
        if kind == 'odometry':
            oracle.on_odometry(stamp_to_seconds(msg.header.stamp), pose2d_of(msg.pose.pose))
            started = True
        else:
            scan = by_stamp.get(round(stamp_to_seconds(msg.header.stamp) * 1e9))
            if scan is not None and started:
                oracle.on_detections(trace.landmarks[scan], trace.landmark_truth[scan])
        last_of_instant = i + 1 == len(inputs) or inputs[i + 1][2] != instant
        if last_of_instant and any(k == 'odometry' and n == instant
                                   for k, _, n in inputs[max(0, i - 2):i + 1]):
            poses.append(oracle.pose)
            covariances.append(oracle.covariance)
    poses = np.array(poses, dtype=float).reshape(-1, 3)
    covariances = np.array(covariances, dtype=float).reshape(-1, 3, 3)
    return poses, covariances


__all__ = ['KnownCorrespondenceEkf', 'run_oracle']
