"""laser_detector_node's logic: a LaserScan -> /landmarks and /landmarks/markers, with the laser
pose from TF (base_frame -> the scan's frame) or, where TF has none, from the parameters."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.detector import (DEFAULT_LASER_POSE, METHODS, DetectorConfig, PostDetector,
                             validate_scan)
from ..core.errors import ConfigError
from .messages import Step, all_finite
from .names import frame_prefix_param, prefixed
from .params import Param

NODE_NAME = 'laser_detector'
EXECUTABLE = 'laser_detector_node'
CONFIG_FILE = 'laser_detector.yaml'   # config/: its defaults, generated from PARAMS

LANDMARKS, MARKERS = '/landmarks', '/landmarks/markers'
LANDMARKS_T, MARKERS_T = 'robmovil_msgs/msg/LandmarkArray', 'visualization_msgs/msg/MarkerArray'
LANDMARK_T, MARKER_T = 'robmovil_msgs/msg/Landmark', 'visualization_msgs/msg/Marker'
MARKER_HEIGHT = 0.5   # [m] of the RViz cylinders (the posts' height is not part of the model)
MARKER_NAMESPACE = 'landmarks'

_DEFAULTS = DetectorConfig()

PARAMS = [
    Param('method', _DEFAULTS.method,
          'Post centre estimate: fixed-radius least-squares circle fit, or the seed\'s centroid '
          '(biased about pi/4 * post_radius towards the sensor)', choices=METHODS),
    Param('post_radius', _DEFAULTS.post_radius, 'Radius R of the posts [m]', (1e-3, 10.0)),
    Param('range_noise_std', _DEFAULTS.range_noise_std,
          '1-sigma range noise of the scanner; scales the break-point gap, the residual limit '
          'and the reported covariance [m]', (1e-6, 1.0)),
    Param('range_jump_base', _DEFAULTS.range_jump_base,
          'Consecutive beams stay in one cluster while their range jump is below '
          'range_jump_base + range_jump_per_metre * range [m]', (0.0, 10.0)),
    Param('range_jump_per_metre', _DEFAULTS.range_jump_per_metre,
          'Growth of the allowed range jump with range [m/m]', (0.0, 10.0)),
    Param('breakpoint_angle', _DEFAULTS.breakpoint_angle,
          'Adaptive break-point angle lambda (Borges & Aldon 2004): the shallowest surface '
          'incidence kept in one cluster; must exceed the scan increment [rad]',
          (1e-4, 1.57)),
    Param('breakpoint_sigmas', _DEFAULTS.breakpoint_sigmas,
          'Noise allowance of the break-point gap, in range_noise_std [-]', (0.0, 100.0)),
    Param('min_points', _DEFAULTS.min_points, 'Fewest beams a post may return [beams]',
          (3, 100_000)),
    Param('residual_sigmas', _DEFAULTS.residual_sigmas,
          'A fit is accepted while its RMS residual is below max(residual_floor, '
          'residual_sigmas * range_noise_std) [-]', (1e-3, 100.0)),
    Param('residual_floor', _DEFAULTS.residual_floor,
          'Floor of the accepted RMS fit residual [m]', (0.0, 1.0)),
    Param('base_frame', 'base_link', 'Robot body frame: the frame of the published landmarks',
          read_only=True),
    frame_prefix_param(),
    Param('static_laser_mount', True,
          'The laser mount (base_frame -> scan frame) is static: read it from /tf_static only, '
          'as REP 105 robots publish sensor mounts (the node then handles no /tf message of '
          'the robot\'s motion); false: also from /tf, for a mount that moves',
          read_only=True),
    Param('laser_x', DEFAULT_LASER_POSE[0],
          'Laser x in base_link, used only where TF has no base_frame -> scan frame [m]',
          (-100.0, 100.0)),
    Param('laser_y', DEFAULT_LASER_POSE[1],
          'Laser y in base_link, used only where TF has no base_frame -> scan frame [m]',
          (-100.0, 100.0)),
    Param('laser_yaw', DEFAULT_LASER_POSE[2],
          'Laser yaw in base_link, used only where TF has no base_frame -> scan frame [rad]',
          (-math.pi, math.pi)),
]

_DETECTOR_FIELDS = ('method', 'post_radius', 'range_noise_std', 'range_jump_base',
                    'range_jump_per_metre', 'breakpoint_angle', 'breakpoint_sigmas',
                    'min_points', 'residual_sigmas', 'residual_floor')


@dataclass(frozen=True)
class LaserDetectorNodeConfig:
    detector: DetectorConfig
    base_frame: str
    laser_pose: tuple[float, float, float]   # fallback (x [m], y [m], yaw [rad]) in base_link
    static_laser_mount: bool = True


def build_config(v: dict) -> LaserDetectorNodeConfig:
    detector = DetectorConfig(**{name: v[name] for name in _DETECTOR_FIELDS})
    if not v['base_frame']:
        raise ConfigError('base_frame must not be empty')
    laser_pose = (v['laser_x'], v['laser_y'], v['laser_yaw'])
    if not all_finite(laser_pose):
        raise ConfigError(f'laser_x, laser_y, laser_yaw must be finite, got {laser_pose}')
    base_frame = prefixed({'base_frame': v['base_frame']}, v['frame_prefix'])['base_frame']
    return LaserDetectorNodeConfig(detector, base_frame, laser_pose,
                                   v['static_laser_mount'])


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
