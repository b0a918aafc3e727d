# Stand-in for the course's CoppeliaSim scene (omni_ekf.ttt): every value is the default
# of SimConfig, written out so that the file documents the experiment. Units: SI, angles
# in degrees where the key ends in _deg. Layout and key reference:
# modelo_omnidireccional/core/simulator/world.py.
description: >
  Course scene stand-in: 16 posts (0.1 m) on a jittered ring outside the 4 m square,
  no walls, robot starting at (-2, 2) facing +y.
seed: 0
physics_rate: 200.0            # [Hz], a whole multiple of the encoder and LiDAR rates

initial_pose: {x: -2.0, y: 2.0, yaw_deg: 90.0}   # map -> odom: the robot's start pose

platform:
  wheel_radius: 0.05           # [m]
  half_length: 0.175           # lx [m]
  half_width: 0.175            # ly [m]
  ticks_per_revolution: 500

motors:
  time_constant: 0.05          # [s] first-order lag of each wheel's speed loop
  max_speed: 10.4              # [rad/s], measured saturation of the scene
  max_acceleration: 50.0       # [rad/s^2], assumed
  command_timeout: 0.5         # [s] of sim time; an older command counts as zero

slip:                          # ground truth / odometry, measured on the scene
  enabled: true
  scale_x: 0.98
  scale_y: 0.90
  scale_yaw: 1.10
  sigma_x: 0.009               # [m/sqrt(s)] Wiener density, body frame, while moving
  sigma_y: 0.005               # [m/sqrt(s)]
  sigma_yaw: 0.017             # [rad/sqrt(s)]
  moving_threshold: 0.01       # [rad/s] a wheel faster than this means "moving"

encoders:
  rate: 20.0                   # [Hz], stamps exactly k * 0.05 s

lidar:
  enabled: true
  mount_x: 0.2736              # base_link -> front_laser [m]
  mount_y: 0.0
  mount_yaw_deg: 0.0
  angle_min_deg: -120.0
  angle_max_deg: 120.0
  num_beams: 683
  range_min: 0.02              # [m]
  range_max: 5.6               # [m]
  rate: 10.0                   # [Hz]
  range_noise_std: 0.01        # [m]

faults:                        # none
  scan_dropouts: []            # [[t_start, t_end], ...] [s]
  nan_fraction: 0.0
  spurious_fraction: 0.0
  spurious_max_range: 1.0      # [m]
  lidar_latency: 0.0           # [s]
  encoder_dropouts: []
  encoder_glitches: []         # [{time, wheel, offset, permanent}, ...]
  kicks: []                    # [{time, dx, dy, dyaw_deg}, ...]

posts:
  diameter: 0.1                # [m]
  positions:                   # [x, y] in map [m]
    - [3.10, -2.57]
    - [3.26, -1.14]
    - [3.30, 1.36]
    - [3.65, 2.70]
    - [2.14, 3.62]
    - [0.24, 3.70]
    - [-1.08, 3.18]
    - [-2.77, 3.01]
    - [-3.38, 2.00]
    - [-3.58, 1.08]
    - [-3.47, -1.30]
    - [-3.48, -2.61]
    - [-2.58, -3.64]
    - [-1.07, -3.48]
    - [1.31, -3.58]
    - [3.07, -3.57]

cylinders: []                  # [[x, y, diameter], ...] distractors
walls: []                      # [[x1, y1, x2, y2], ...] segments
