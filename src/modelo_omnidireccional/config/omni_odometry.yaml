# omni_odometry_node: the seed's values. `ros2 param describe` gives each one's meaning and range.
omni_odometry:
  ros__parameters:
    wheel_radius: 0.05            # r [m]
    half_length: 0.175            # lx [m]
    half_width: 0.175             # ly [m]
    ticks_per_revolution: 500
    integration: exact            # exact | euler (the seed's)
    slip_std_x: 0.023             # [m/sqrt(m)] odometry covariance growth per metre rolled
    slip_std_y: 0.013             # [m/sqrt(m)]
    slip_std_yaw: 0.044           # [rad/sqrt(m)]
    max_plausible_wheel_speed: 31.2   # [rad/s] faster increments are encoder glitches
    max_wheel_speed: 10.4         # [rad/s] motor saturation measured on the course scene
    cmd_timeout: 0.5              # [s] no Twist for this long: wheels to 0
    command_rate: 20.0            # [Hz] command timer: re-sends commands no Twist sent for a period; cmd_timeout
    odom_frame: odom
    base_frame: base_link
    publish_tf: true
