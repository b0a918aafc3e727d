"""laser_detector_node: LiDAR scans -> posts (landmarks) in base_link, for the EKF and for RViz.

Subscribes  /robot/front_laser/scan (sensor_msgs/LaserScan, sensor QoS, frame: the laser's)
            /tf_static, /tf (via TransformCache: the pose of the scan's frame in base_link)
Publishes   /landmarks (robmovil_msgs/LandmarkArray: range [m] and bearing [rad] of each post
            centre in base_link, stamped with the scan's stamp; empty when no post is seen, so
            downstream knows the scan was processed)
            /landmarks/markers (visualization_msgs/MarkerArray: a DELETEALL, then one CYLINDER
            per post at its centre in base_link)

The laser pose comes from TF (base_link -> the scan's header.frame_id, as the course scene
publishes on /tf_static); where no such transform is known, the laser_x/laser_y/laser_yaw
parameters supply it. Which of the two is used is logged once, and again whenever it changes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from rclpy.node import Node
from robmovil_msgs.msg import Landmark, LandmarkArray
from sensor_msgs.msg import LaserScan
from visualization_msgs.msg import Marker, MarkerArray

from ..core.detector import DEFAULT_LASER_POSE, METHODS, DetectorConfig, PostDetector, validate_scan
from ..core.errors import ConfigError
from ..ros import qos
from ..ros.conversions import all_finite
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param
from ..ros.tf_cache import TransformCache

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

MARKER_HEIGHT = 0.5   # [m] of the RViz cylinders (the posts' height is not part of the model)
MARKER_NAMESPACE = 'landmarks'


@dataclass(frozen=True)
class LaserDetectorNodeConfig:
    detector: DetectorConfig
    base_frame: str
    laser_pose: tuple[float, float, float]   # fallback (x [m], y [m], yaw [rad]) in base_link


def build_config(v: dict) -> LaserDetectorNodeConfig:
    detector = DetectorConfig(**{name: v[name] for name in _DETECTOR_FIELDS})
    if not v['base_frame']:
        raise ConfigError('base_frame must not be empty')
    laser_pose = (v['laser_x'], v['laser_y'], v['laser_yaw'])
    if not all_finite(laser_pose):
        raise ConfigError(f'laser_x, laser_y, laser_yaw must be finite, got {laser_pose}')
    return LaserDetectorNodeConfig(detector, v['base_frame'], laser_pose)


class LaserDetectorNode(Node):
    def __init__(self, **kwargs):
        super().__init__('laser_detector', **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters_changed)
        self.detector = PostDetector(self.params.config.detector)
        self.tf = TransformCache(self)

        self.landmarks_pub = self.create_publisher(LandmarkArray, '/landmarks', qos.DEFAULT)
        self.markers_pub = self.create_publisher(MarkerArray, '/landmarks/markers', qos.DEFAULT)
        self.create_subscription(LaserScan, '/robot/front_laser/scan', self.on_scan, qos.SENSOR)

        self.scans_processed = 0     # scans turned into a LandmarkArray (possibly empty)
        self.scans_refused = 0       # scans whose fields contradict each other
        self._pose_source = None     # last logged laser pose source, to log each change once

    def on_parameters_changed(self, config: LaserDetectorNodeConfig, changed: set[str]) -> None:
        self.detector = PostDetector(config.detector)
        if changed & {'laser_x', 'laser_y', 'laser_yaw'}:
            self._pose_source = None   # say again where the pose comes from, with its values

    # --- scans ----------------------------------------------------------------------------------
    def on_scan(self, msg: LaserScan) -> None:
        reason = validate_scan(len(msg.ranges), msg.angle_min, msg.angle_max,
                               msg.angle_increment)
        laser_pose = self.laser_pose(msg.header.frame_id) if reason is None else None
        if reason is None:
            result = self.detector.detect(np.asarray(msg.ranges, dtype=float), msg.angle_min,
                                          msg.angle_increment, msg.range_min, msg.range_max,
                                          laser_pose)
            reason = result.scan_error
        if reason is not None:
            self.scans_refused += 1
            self.get_logger().warn(f'scan refused: {reason}', throttle_duration_sec=2.0)
            return
        self.scans_processed += 1
        if result.valid_beams == 0:
            # Still published (empty): downstream learns the scan was processed. But a scanner
            # that sees nothing at all in the arena is blind or broken, so say so.
            self.get_logger().warn(
                f'scan has no valid beam: all {len(msg.ranges)} ranges are NaN, inf or outside '
                f'[{msg.range_min:g}, {msg.range_max:g}] m; no post can be seen',
                throttle_duration_sec=2.0)
        if result.rejected:
            self.get_logger().debug(f'clusters rejected: {result.rejected_counts}',
                                    throttle_duration_sec=5.0)
        self.publish(msg.header.stamp, result.detections)

    def laser_pose(self, frame: str) -> tuple[float, float, float]:
        """Pose of the scan's frame in base_frame: from TF if known, else the parameters."""
        cfg = self.params.config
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
            self.get_logger().info(text)
        return pose

    # --- outputs --------------------------------------------------------------------------------
    def publish(self, stamp, detections) -> None:
        cfg = self.params.config
        landmarks = LandmarkArray()
        landmarks.header.stamp = stamp
        landmarks.header.frame_id = cfg.base_frame
        landmarks.landmarks = [Landmark(range=d.range, bearing=d.bearing) for d in detections]
        self.landmarks_pub.publish(landmarks)

        clear = Marker(action=Marker.DELETEALL, ns=MARKER_NAMESPACE)
        clear.header.stamp, clear.header.frame_id = stamp, cfg.base_frame
        markers = [clear]
        diameter = 2.0 * cfg.detector.post_radius
        for k, d in enumerate(detections):
            m = Marker(ns=MARKER_NAMESPACE, id=k, type=Marker.CYLINDER, action=Marker.ADD)
            m.header.stamp, m.header.frame_id = stamp, cfg.base_frame
            m.pose.position.x, m.pose.position.y = d.x, d.y
            m.pose.position.z = 0.5 * MARKER_HEIGHT
            m.pose.orientation.w = 1.0
            m.scale.x, m.scale.y, m.scale.z = diameter, diameter, MARKER_HEIGHT
            m.color.r, m.color.g, m.color.b, m.color.a = 1.0, 0.5, 0.0, 0.8
            markers.append(m)
        self.markers_pub.publish(MarkerArray(markers=markers))


def main(args=None) -> int:
    return run(LaserDetectorNode, 'laser_detector_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
