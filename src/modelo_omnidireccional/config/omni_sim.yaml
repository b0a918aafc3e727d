# omni_sim_node: the built-in stand-in for the course's CoppeliaSim scene; the world (posts,
# walls, motors, slip, LiDAR, faults) is in the world file, worlds/*.yaml.
# Generated from the node's parameter table (nodelogic): edit the table, then run
#   ./omni exec python -m modelo_omnidireccional.nodelogic
# `ros2 param describe` gives each parameter's range. Keyed /**/<node name>: the node in
# any namespace (a bare name would match it at the root only).
/**/omni_sim:
  ros__parameters:
    # World file (YAML); empty: the default course-scene stand-in
    world: ''
    # Random seed; -1: the world file's
    seed: -1
    # Simulated seconds per wall second; with sync, the most it paces to, and 0 (or max) as fast
    #   as the nodes answer (or 'max' for 0.0)
    real_time_factor: 1.0
    # Lock-step: advance the clock only once the nodes of sync_nodes have processed everything
    #   published up to it (see README, "Lock-step simulation")
    sync: false
    # Nodes a lock-step run waits for, when sync_participants is 0: fully qualified names, or
    #   relative ones resolved in this node's namespace (omni_odometry under /r2:
    #   /r2/omni_odometry)
    sync_nodes: [omni_odometry, laser_detector, ekf_localizer, trajectory_follower]
    # Lock-step: wait for this many participants, whatever their names and namespaces (each
    #   announces its fully qualified name when it acknowledges): every node that answers before
    #   the first instant is waited for, and sync_nodes is not used; 0: the nodes of sync_nodes
    sync_participants: 0
    # Lock-step: wall time to wait for the graph to settle before naming the nodes that did not
    #   answer [s]
    sync_timeout: 10.0
    # Lock-step: wall time to wait for every node of sync_nodes to answer before the first
    #   instant (node start-up and DDS discovery) [s]
    sync_start_timeout: 60.0
    # Lock-step, after sync_timeout: continue without the nodes that did not answer (until they
    #   catch up), or stop the simulation (exit status 1) (one of: continue, stop)
    sync_timeout_action: continue
    # Wall period of the stepping timer, and of /clock, without sync [s]
    step_period: 0.01
    # Rate of /robot/ground_truth (true pose in map) [Hz]
    ground_truth_rate: 50.0
    # Rate of the TF odom -> base_link_gt (map -> base_link_gt without map -> odom) [Hz]
    ground_truth_tf_rate: 20.0
    # Publish map -> odom (the start pose) on /tf_static, as the course scene does; turn off
    #   when the EKF publishes it (REP 105 mode): the truth is then published as map ->
    #   base_link_gt, odom being the EKF's
    publish_map_to_odom: true
    # World frame
    map_frame: map
    # Odometry frame (its origin is the start pose)
    odom_frame: odom
    # Robot body frame
    base_frame: base_link
    # Frame of the true body pose
    ground_truth_frame: base_link_gt
    # Frame of the LiDAR scans
    laser_frame: front_laser
    # Prepended to each of this node's frames but map_frame, so that robots share one TF tree
    #   (e.g. 'r2/': r2/odom, r2/base_link); empty: the frames as named
    frame_prefix: ''
    # Robots stepped in this one world, each in a namespace of its own: entries 'NS' or 'NS={x:
    #   X, y: Y, yaw_deg: YAW}' separated by ';' (e.g. 'r1; r2={x: 1.0, y: -1.0, yaw_deg:
    #   -90.0}'), NS relative to this node's namespace, the start pose in map [m, deg] (default:
    #   the world's); robot k (from 0) draws its random streams from seed + k, its topics are
    #   under NS and its frames get frame_prefix + NS/, and each one's LiDAR sees the others'
    #   bodies; empty: one robot in this node's namespace, as the course scene has
    robots: ''
