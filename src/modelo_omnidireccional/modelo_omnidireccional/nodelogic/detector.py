"""laser_detector_node's logic: a LaserScan -> /landmarks and /landmarks/markers, with the laser
pose from TF (base_frame -> the scan's frame) or, where TF has none, from the parameters."""
from __future__ import annotations

import numpy as np

from ..core.detector import PostDetector, validate_scan
from .messages import Step

LANDMARKS, MARKERS = '/landmarks', '/landmarks/markers'
LANDMARKS_T, MARKERS_T = 'robmovil_msgs/msg/LandmarkArray', 'visualization_msgs/msg/MarkerArray'
LANDMARK_T, MARKER_T = 'robmovil_msgs/msg/Landmark', 'visualization_msgs/msg/Marker'
MARKER_HEIGHT = 0.5   # [m] of the RViz cylinders (the posts' height is not part of the model)
MARKER_NAMESPACE = 'landmarks'


class DetectorProcessor:
    """`config` is the node's LaserDetectorNodeConfig; `tf` a TransformTree (lookup only);
    `markers_wanted()` says whether anyone takes /landmarks/markers (a view for RViz and
    Foxglove: not built when nobody looks)."""

    def __init__(self, config, messages, tf, markers_wanted=lambda: True):
        self.config = config
        self.messages = messages
        self.tf = tf
        self.markers_wanted = markers_wanted
        self.detector = PostDetector(config.detector)
        self.scans_processed = 0     # scans turned into a LandmarkArray (possibly empty)
        self.scans_refused = 0       # scans whose fields contradict each other
        self._pose_source = None     # last logged laser pose source, to log each change once

    def reconfigure(self, config, changed: set) -> None:
        self.config = config
        self.detector = PostDetector(config.detector)
        if changed & {'laser_x', 'laser_y', 'laser_yaw'}:
            self._pose_source = None   # say again where the pose comes from, with its values

    def on_scan(self, msg) -> Step:
        step = Step()
        reason = validate_scan(len(msg.ranges), msg.angle_min, msg.angle_max,
                               msg.angle_increment)
        laser_pose = self.laser_pose(msg.header.frame_id, step) if reason is None else None
        if reason is None:
            result = self.detector.detect(np.asarray(msg.ranges, dtype=float), msg.angle_min,
                                          msg.angle_increment, msg.range_min, msg.range_max,
                                          laser_pose)
            reason = result.scan_error
        if reason is not None:
            self.scans_refused += 1
            step.refuse('scan_refused', f'scan refused: {reason}')
            return step
        self.scans_processed += 1
        if result.valid_beams == 0:
            # Still published (empty): downstream learns the scan was processed. But a scanner
            # that sees nothing at all in the arena is blind or broken, so say so.
            step.log('warn', f'scan has no valid beam: all {len(msg.ranges)} ranges are NaN, inf '
                             f'or outside [{msg.range_min:g}, {msg.range_max:g}] m; no post can '
                             'be seen', key='scan_blind', throttle=2.0)
        if result.rejected:
            step.log('debug', f'clusters rejected: {result.rejected_counts}',
                     key='clusters_rejected', throttle=5.0)
        self._publish(step, msg.header.stamp, result.detections)
        return step

    def laser_pose(self, frame: str, step: Step) -> tuple[float, float, float]:
        """Pose of the scan's frame in base_frame: from TF if known, else the parameters."""
        cfg = self.config
        found = self.tf.lookup(cfg.base_frame, frame) if frame else None
        if found is not None:
            pose = tuple(float(v) for v in found.pose)
            source = ('tf', frame, pose)
            text = (f'laser pose from TF {cfg.base_frame} -> {frame}: '
                    f'({pose[0]:.4g} m, {pose[1]:.4g} m, {pose[2]:.4g} rad)')
        else:
            pose = cfg.laser_pose
            source = ('parameters', frame, pose)
            why = f'no transform {cfg.base_frame} -> {frame}' if frame else 'scan has no frame_id'
            text = (f'laser pose from parameters laser_x/laser_y/laser_yaw ({why}): '
                    f'({pose[0]:.4g} m, {pose[1]:.4g} m, {pose[2]:.4g} rad)')
        if source != self._pose_source:
            self._pose_source = source
            step.log('info', text)
        return pose

    def _publish(self, step: Step, stamp, detections) -> None:
        cfg, messages = self.config, self.messages
        landmarks = messages.new(LANDMARKS_T)
        landmarks.header.stamp, landmarks.header.frame_id = stamp, cfg.base_frame
        items = []
        for d in detections:
            landmark = messages.new(LANDMARK_T)
            landmark.range, landmark.bearing = float(d.range), float(d.bearing)
            items.append(landmark)
        landmarks.landmarks = items
        step.publish(LANDMARKS, landmarks)
        if not self.markers_wanted():
            return

        Marker = messages.cls(MARKER_T)   # for its constants
        clear = messages.new(MARKER_T)
        clear.action, clear.ns = Marker.DELETEALL, MARKER_NAMESPACE
        clear.header.stamp, clear.header.frame_id = stamp, cfg.base_frame
        markers = [clear]
        diameter = 2.0 * cfg.detector.post_radius
        for k, d in enumerate(detections):
            m = messages.new(MARKER_T)
            m.ns, m.id, m.type, m.action = MARKER_NAMESPACE, k, Marker.CYLINDER, Marker.ADD
            m.header.stamp, m.header.frame_id = stamp, cfg.base_frame
            m.pose.position.x, m.pose.position.y = float(d.x), float(d.y)
            m.pose.position.z = 0.5 * MARKER_HEIGHT
            m.pose.orientation.w = 1.0
            m.scale.x, m.scale.y, m.scale.z = diameter, diameter, MARKER_HEIGHT
            m.color.r, m.color.g, m.color.b, m.color.a = 1.0, 0.5, 0.0, 0.8
            markers.append(m)
        array = messages.new(MARKERS_T)
        array.markers = markers
        step.publish(MARKERS, array)
