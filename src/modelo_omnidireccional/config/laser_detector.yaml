# laser_detector_node: LiDAR scans -> posts as range/bearing (the seed's values).
# Generated from the node's parameter table (nodelogic): edit the table, then run
#   ./omni exec python -m modelo_omnidireccional.nodelogic
# `ros2 param describe` gives each parameter's range. Keyed /**/<node name>: the node in
# any namespace (a bare name would match it at the root only).
/**/laser_detector:
  ros__parameters:
    # Post centre estimate: fixed-radius least-squares circle fit, or the seed's centroid
    #   (biased about pi/4 * post_radius towards the sensor) (one of: circle_fit, centroid)
    method: circle_fit
    # Radius R of the posts [m]
    post_radius: 0.05
    # 1-sigma range noise of the scanner; scales the break-point gap, the residual limit and the
    #   reported covariance [m]
    range_noise_std: 0.01
    # Consecutive beams stay in one cluster while their range jump is below range_jump_base +
    #   range_jump_per_metre * range [m]
    range_jump_base: 0.05
    # Growth of the allowed range jump with range [m/m]
    range_jump_per_metre: 0.03
    # Adaptive break-point angle lambda (Borges & Aldon 2004): the shallowest surface incidence
    #   kept in one cluster; must exceed the scan increment [rad]
    breakpoint_angle: 0.17453292519943295
    # Noise allowance of the break-point gap, in range_noise_std [-]
    breakpoint_sigmas: 3.0
    # Fewest beams a post may return [beams]
    min_points: 3
    # A fit is accepted while its RMS residual is below max(residual_floor, residual_sigmas *
    #   range_noise_std) [-]
    residual_sigmas: 2.5
    # Floor of the accepted RMS fit residual [m]
    residual_floor: 0.005
    # Robot body frame: the frame of the published landmarks
    base_frame: base_link
    # Prepended to each of this node's frames but map_frame, so that robots share one TF tree
    #   (e.g. 'r2/': r2/odom, r2/base_link); empty: the frames as named
    frame_prefix: ''
    # The laser mount (base_frame -> scan frame) is static: read it from /tf_static only, as REP
    #   105 robots publish sensor mounts (the node then handles no /tf message of the robot's
    #   motion); false: also from /tf, for a mount that moves
    static_laser_mount: true
    # Laser x in base_link, used only where TF has no base_frame -> scan frame [m]
    laser_x: 0.2736
    # Laser y in base_link, used only where TF has no base_frame -> scan frame [m]
    laser_y: 0.0
    # Laser yaw in base_link, used only where TF has no base_frame -> scan frame [rad]
    laser_yaw: 0.0
