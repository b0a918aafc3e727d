"""laser_detector_node: LiDAR scans -> posts (landmarks) in base_link, for the EKF and for RViz.

Subscribes  /robot/front_laser/scan (sensor_msgs/LaserScan, sensor QoS, frame: the laser's)
            /tf_static, /tf (via TransformCache: the pose of the scan's frame in base_link)
Publishes   /landmarks (robmovil_msgs/LandmarkArray: range [m] and bearing [rad] of each post
            centre in base_link, stamped with the scan's stamp; empty when no post is seen, so
            downstream knows the scan was processed)
            /landmarks/markers (visualization_msgs/MarkerArray: a DELETEALL, then one CYLINDER
            per post at its centre in base_link)

Topics are relative, named here as they resolve at the root namespace (under /r2:
/r2/robot/...); /tf, /tf_static and /clock are global. frame_prefix (e.g. r2/) prefixes every
frame of the node but map (nodelogic/names.py).

The laser pose comes from TF (base_link -> the scan's header.frame_id, as the course scene
publishes on /tf_static); where no such transform is known, the laser_x/laser_y/laser_yaw
parameters supply it. Which of the two is used is logged once, and again whenever it changes.
"""
from __future__ import annotations

from robmovil_msgs.msg import LandmarkArray
from sensor_msgs.msg import LaserScan
from visualization_msgs.msg import MarkerArray

from ..nodelogic.detector import (LANDMARKS, MARKERS, NODE_NAME, PARAMS, DetectorProcessor,
                                  LaserDetectorNodeConfig, build_config)
from ..nodelogic.messages import RclpyMessages
from ..nodelogic.names import relative
from ..ros import qos
from ..ros.lockstep import LockstepNode
from ..ros.node_main import run
from ..ros.params import DeclaredParameters
from ..ros.step_publisher import StepPublisher
from ..ros.tf_cache import TransformCache


class LaserDetectorNode(LockstepNode):
    """Wires the scan, TF, the parameters and the publishers to a DetectorProcessor."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.params = DeclaredParameters(self, PARAMS, build_config, self.on_parameters_changed)
        self.tf = TransformCache(self, dynamic=not self.params.config.static_laser_mount)
        self.landmarks_pub = self.create_publisher(LandmarkArray, relative(LANDMARKS), qos.DEFAULT)
        self.markers_pub = self.create_publisher(MarkerArray, relative(MARKERS), qos.DEFAULT)
        self.processor = DetectorProcessor(
            self.params.config, RclpyMessages(), self.tf,
            markers_wanted=lambda: self.markers_pub.get_subscription_count() > 0)
        self.emit = StepPublisher(self.get_logger(), {LANDMARKS: self.landmarks_pub,
                                                        MARKERS: self.markers_pub})
        self.create_subscription(LaserScan, relative('/robot/front_laser/scan'), self.on_scan,
                                 qos.SENSOR)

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
