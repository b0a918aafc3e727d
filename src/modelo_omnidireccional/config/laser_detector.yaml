# laser_detector_node: the seed's values. `ros2 param describe` gives each one's meaning and range.
laser_detector:
  ros__parameters:
    method: circle_fit            # circle_fit (fixed-radius least squares) | centroid (the seed's)
    post_radius: 0.05             # R [m]: the course's posts are 0.1 m in diameter
    range_noise_std: 0.01         # [m] 1-sigma range noise of the scanner
    range_jump_base: 0.05         # [m] beams join a cluster while |dr| <= base + per_metre * r
    range_jump_per_metre: 0.03    # [m/m]
    breakpoint_angle: 0.17453292519943295   # [rad] (10 deg) adaptive break-point lambda
    breakpoint_sigmas: 3.0        # [-] noise allowance of the break-point gap
    min_points: 3                 # [beams] fewest beams a post may return
    residual_sigmas: 2.5          # [-] RMS fit residual <= max(floor, sigmas * range_noise_std)
    residual_floor: 0.005         # [m]
    base_frame: base_link         # frame of the published landmarks
    static_laser_mount: true      # laser mount from /tf_static only (false: /tf too)
    laser_x: 0.2736               # [m] laser pose in base_link, used only where TF has none
    laser_y: 0.0                  # [m]
    laser_yaw: 0.0                # [rad]
