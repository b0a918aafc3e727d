# trajectory_follower_node: the seed's values. `ros2 param describe` gives each one's meaning and range.
# Gains, tolerances, speed limits, loops, pose_timeout and pose_source may change at run time
# (`ros2 param set`) keeping the progress; half_side, waypoints_per_side and direction restart
# the lap; frames and control_rate are read-only.
trajectory_follower:
  ros__parameters:
    control_rate: 20.0            # [Hz] on the node clock (follows /clock with use_sim_time)
    pose_source: odom             # odom: map -> odom -> base_link | ekf: map -> base_link_ekf
    map_frame: map
    base_frame: base_link         # robot frame of the odometry (pose_source odom)
    ekf_frame: base_link_ekf      # robot frame of the EKF (pose_source ekf)
    pose_timeout: 0.5             # [s] an older (or missing) pose stops the robot
    half_side: 2.0                # [m] HALF side: corners (+-2, +-2) as in the seed; the course
    #                               statement's "2 m side" is half_side 1.0
    waypoints_per_side: 20        # 80 waypoints, 0.2 m apart
    direction: ccw                # ccw | cw
    loops: 1                      # laps before holding still
    kp_x: 1.0                     # [1/s]
    kp_y: 1.0                     # [1/s]
    kp_theta: 1.0                 # [1/s]
    position_tolerance: 0.1       # [m]
    angle_tolerance: 0.15         # [rad]
    max_linear_speed: 0.5         # [m/s] bound on hypot(vx, vy)
    max_angular_speed: 1.0        # [rad/s] bound on |wz|
