# omni_odometry_node: Twist -> wheel commands, encoder ticks -> odometry (the seed's platform).
# Generated from the node's parameter table (nodelogic): edit the table, then run
#   ./omni exec python -m modelo_omnidireccional.nodelogic
# `ros2 param describe` gives each parameter's range. Keyed /**/<node name>: the node in
# any namespace (a bare name would match it at the root only).
/**/omni_odometry:
  ros__parameters:
    # Wheel radius r [m]
    wheel_radius: 0.05
    # Half wheelbase lx, centre to axle along x [m]
    half_length: 0.175
    # Half track ly, centre to wheel along y [m]
    half_width: 0.175
    # Encoder ticks per wheel revolution
    ticks_per_revolution: 500
    # Odometry step: exact SE(2) arc, or the seed's Euler step (one of: exact, euler)
    integration: exact
    # Slip noise along x per sqrt(metre rolled) [m/sqrt(m)]
    slip_std_x: 0.023
    # Slip noise along y per sqrt(metre rolled) [m/sqrt(m)]
    slip_std_y: 0.013
    # Slip noise in yaw per sqrt(metre rolled) [rad/sqrt(m)]
    slip_std_yaw: 0.044
    # An encoder increment implying a faster wheel is a glitch and is not integrated [rad/s]
    max_plausible_wheel_speed: 31.2
    # Motor limit; infeasible commands are scaled as a whole to keep direction [rad/s]
    max_wheel_speed: 10.4
    # Wheels are commanded to 0 when no Twist arrived for this long [s]
    cmd_timeout: 0.5
    # Rate of the command timer: it re-sends the wheel commands when none went out for a period,
    #   and applies cmd_timeout [Hz]
    command_rate: 20.0
    # Frame of the odometry pose
    odom_frame: odom
    # Robot body frame
    base_frame: base_link
    # Prepended to each of this node's frames but map_frame, so that robots share one TF tree
    #   (e.g. 'r2/': r2/odom, r2/base_link); empty: the frames as named
    frame_prefix: ''
    # Publish odom -> base_link on /tf
    publish_tf: true
