# omni_sim_node: the built-in stand-in for the course's CoppeliaSim scene.
# The world (posts, walls, motors, slip, LiDAR, faults) is in the world file: worlds/*.yaml.
omni_sim:
  ros__parameters:
    world: ''                     # empty: worlds/default.yaml (16 posts, start (-2, 2, 90 deg))
    seed: -1                      # -1: the world file's seed
    real_time_factor: 1.0         # simulated seconds per wall second (sync: at most; 0 or max: unpaced)
    sync: false                   # lock-step: wait for the nodes at every instant (./omni up turns it on)
    sync_nodes: [omni_odometry, laser_detector, ekf_localizer, trajectory_follower]
    sync_timeout: 10.0            # [s] of wall time before naming a node that does not answer
    sync_start_timeout: 60.0      # [s] of wall time for every node to answer before the start
    sync_timeout_action: continue # continue (without it until it catches up) | stop
    step_period: 0.01             # [s] wall period of stepping and of /clock (without sync)
    ground_truth_rate: 50.0       # [Hz] /robot/ground_truth
    ground_truth_tf_rate: 20.0    # [Hz] odom -> base_link_gt on /tf
    publish_map_to_odom: true     # map -> odom on /tf_static, as the course scene
    map_frame: map
    odom_frame: odom
    base_frame: base_link
    ground_truth_frame: base_link_gt
    laser_frame: front_laser
