"""The latest planar transforms from /tf and /tf_static, without tf2_ros and without rclpy:
the newest transform of every parent -> child edge, and lookups along the tree that compose
them. Only the planar part (x, y, yaw) is kept, which is all this robot needs; lookups at a
past time are not offered (no node here needs them: the EKF buffers its own odometry).
ros.tf_cache.TransformCache feeds one from a node's subscriptions; the replay and the
in-process pipeline feed theirs from bag or processor messages."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.geometry import compose, inverse
from .messages import all_finite, pose2d_of_transform, stamp_to_seconds


@dataclass
class _Edge:
    parent: str
    pose: np.ndarray      # child's pose in parent
    stamp: float          # [s]
    static: bool


@dataclass(frozen=True)
class Lookup:
    pose: np.ndarray      # child's pose in the target frame
    stamp: float          # [s] oldest stamp among the dynamic edges used (inf if all static)


class TransformTree:
    """The store and the lookups, fed by `store(msg, static)`; no node (offline replay uses it).

    `warn(text)` is told about each transform ignored."""

    def __init__(self, warn, on_update=None):
        self._edges: dict[str, _Edge] = {}
        self._on_update = on_update
        self._warn = warn

    def store(self, msg, static: bool) -> None:
        """Keep the transforms of a TFMessage (rclpy's or a rosbags-deserialised one)."""
        for t in msg.transforms:
            pose = pose2d_of_transform(t.transform)
            if not all_finite(pose) or not t.child_frame_id or not t.header.frame_id:
                self._warn(f'ignoring a transform {t.header.frame_id!r} -> {t.child_frame_id!r}: '
                           'non-finite values or empty frame names')
                continue
            self._edges[t.child_frame_id] = _Edge(t.header.frame_id, pose,
                                                  stamp_to_seconds(t.header.stamp), static)
            if self._on_update is not None:
                self._on_update(t.header.frame_id, t.child_frame_id)

    def _chain_to_root(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self._edges and len(chain) < 64:
            chain.append(self._edges[chain[-1]].parent)
        return chain

    def lookup(self, target: str, source: str) -> Lookup | None:
        """Pose of frame `source` in frame `target`, or None if they are not connected."""
        up_source = self._chain_to_root(source)
        up_target = self._chain_to_root(target)
        common = next((f for f in up_source if f in up_target), None)
        if common is None:
            return None
        stamp = float('inf')

        def pose_in_common(chain):
            nonlocal stamp
            pose = np.zeros(3)
            for frame in chain[:chain.index(common)]:
                edge = self._edges[frame]
                pose = compose(edge.pose, pose)
                if not edge.static:
                    stamp = min(stamp, edge.stamp)
            return pose

        source_in_common = pose_in_common(up_source)
        target_in_common = pose_in_common(up_target)
        return Lookup(compose(inverse(target_in_common), source_in_common), stamp)
