"""Simulator of the course's CoppeliaSim scene: Mecanum platform, wheel motors with
saturation and watchdog, body slip, absolute encoders, a 2D LiDAR, a range/bearing
landmark sensor and fault injection.

numpy only; the ROS node that publishes its output lives elsewhere (nodes/).
"""
from .config import (DEFAULT_INITIAL_POSE, DEFAULT_POSTS, EncoderConfig, EncoderGlitch,
                     FaultConfig, Kick, SimConfig, World)
from .landmarks import LandmarkScan, LandmarkSensorConfig
from .lidar import LidarConfig, Scan, cast_rays, measured_ranges
from .motors import MotorConfig, WheelMotors
from .simulator import (CommandResult, EncoderReading, GroundTruth, Simulator, StepOutput,
                        angles_to_ticks, wrap_int32)
from .slip import SlipConfig, slipped_increments
from .world import config_from_dict, default_world_path, load_world, worlds_directory

__all__ = [
    'CommandResult', 'DEFAULT_INITIAL_POSE', 'DEFAULT_POSTS', 'EncoderConfig', 'EncoderGlitch',
    'EncoderReading', 'FaultConfig', 'GroundTruth', 'Kick', 'LandmarkScan',
    'LandmarkSensorConfig', 'LidarConfig', 'MotorConfig',
    'Scan', 'SimConfig', 'Simulator', 'SlipConfig', 'StepOutput', 'WheelMotors', 'World',
    'angles_to_ticks', 'cast_rays', 'config_from_dict', 'default_world_path', 'load_world',
    'measured_ranges', 'slipped_increments', 'worlds_directory', 'wrap_int32',
]
