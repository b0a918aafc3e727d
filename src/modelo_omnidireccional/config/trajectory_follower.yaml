# trajectory_follower_node: the square of waypoints, per-axis P control.
# Generated from the node's parameter table (nodelogic): edit the table, then run
#   ./omni exec python -m modelo_omnidireccional.nodelogic
# `ros2 param describe` gives each parameter's range. Keyed /**/<node name>: the node in
# any namespace (a bare name would match it at the root only).
/**/trajectory_follower:
  ros__parameters:
    # Control loop rate, on the node clock (follows use_sim_time) [Hz]
    control_rate: 20.0
    # Pose followed: odom = map -> odom -> base_frame (odometry), ekf = map -> ekf_frame (the
    #   EKF); switchable at run time, keeps the progress (one of: odom, ekf)
    pose_source: odom
    # Fixed frame of the waypoints and of the pose
    map_frame: map
    # Robot frame of the odometry (pose_source odom)
    base_frame: base_link
    # Robot frame of the EKF (pose_source ekf)
    ekf_frame: base_link_ekf
    # Prepended to each of this node's frames but map_frame, so that robots share one TF tree
    #   (e.g. 'r2/': r2/odom, r2/base_link); empty: the frames as named
    frame_prefix: ''
    # A pose older than this (node clock now - TF stamp) stops the robot [s]
    pose_timeout: 0.5
    # HALF side of the square, corners (+-h, +-h) in map; 2.0 = the seed, 1.0 = the course
    #   statement's 2 m side; a change restarts the lap [m]
    half_side: 2.0
    # Waypoints per side (end corner included); a change restarts the lap
    waypoints_per_side: 20
    # Direction of travel seen from +z; a change restarts the lap (one of: ccw, cw)
    direction: ccw
    # Laps of the square before holding still
    loops: 1
    # vx per metre of base_link x error [1/s]
    kp_x: 1.0
    # vy per metre of base_link y error [1/s]
    kp_y: 1.0
    # wz per radian of heading error [1/s]
    kp_theta: 1.0
    # A waypoint is reached within this distance ... [m]
    position_tolerance: 0.1
    # ... and within this heading error [rad]
    angle_tolerance: 0.15
    # Bound on hypot(vx, vy); the whole twist is scaled to keep its direction [m/s]
    max_linear_speed: 0.5
    # Bound on |wz|; the whole twist is scaled to keep its direction [rad/s]
    max_angular_speed: 1.0
