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

from rclpy.node import Node
from robmovil_msgs.msg import LandmarkArray
from sensor_msgs.msg import LaserScan
from visualization_msgs.msg import MarkerArray

from ..core.detector import DEFAULT_LASER_POSE, METHODS, DetectorConfig
from ..core.errors import ConfigError
from ..nodelogic.detector import LANDMARKS, MARKERS, DetectorProcessor
from ..nodelogic.messages import RclpyMessages, all_finite
from ..ros import qos
from ..ros.node_main import run
from ..ros.params import DeclaredParameters, Param
from ..ros.step_publisher import StepPublisher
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
    return LaserDetectorNodeConfig(detector, v['base_frame'], laser_pose,
                                   v['static_laser_mount'])


class LaserDetectorNode(Node):
    """Wires the scan, TF, the parameters and the publishers to a DetectorProcessor."""

    def __init__(self, **kwargs):
        super().__init__('laser_detector', **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters_changed)
        self.tf = TransformCache(self, dynamic=not self.params.config.static_laser_mount)
        self.landmarks_pub = self.create_publisher(LandmarkArray, LANDMARKS, qos.DEFAULT)
        self.markers_pub = self.create_publisher(MarkerArray, MARKERS, qos.DEFAULT)
        self.processor = DetectorProcessor(
            self.params.config, RclpyMessages(), self.tf,
            markers_wanted=lambda: self.markers_pub.get_subscription_count() > 0)
        self.emit = StepPublisher(self.get_logger(), {LANDMARKS: self.landmarks_pub,
                                                        MARKERS: self.markers_pub})
        self.create_subscription(LaserScan, '/robot/front_laser/scan', self.on_scan, qos.SENSOR)

    # The processor's state, read by tests and tools as the node's.
    detector = property(lambda self: self.processor.detector)
    scans_processed = property(lambda self: self.processor.scans_processed)
    scans_refused = property(lambda self: self.processor.scans_refused)

    def on_parameters_changed(self, config: LaserDetectorNodeConfig, changed: set[str]) -> None:
        self.processor.reconfigure(config, changed)

    def on_scan(self, msg: LaserScan) -> None:
        self.emit(self.processor.on_scan(msg))


def main(args=None) -> int:
    return run(LaserDetectorNode, 'laser_detector_node', args)


if __name__ == '__main__':
    raise SystemExit(main())
