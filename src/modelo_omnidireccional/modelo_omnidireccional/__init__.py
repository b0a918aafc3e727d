"""modelo_omnidireccional: odometry, landmarks, EKF and trajectory following for a Mecanum robot.

Layers, each importing only those above it in this list (test/core/test_structure.py checks):
  core/        numpy only, no rclpy, no messages: the algorithms.
               geometry (the one SE(2): wrap, compose, exact step), validation (the configuration
               checks), kinematics (Taheri et al. 2015), odometry, detector, trajectory, control,
               metrics, errors
  core/ekf/    the landmark EKF: config, models (each formula once), association, filter,
               timeline (stamps, late scans, rewinds: what the node forwards to)
  sim/         the stand-in for the course's CoppeliaSim scene: config, world, motors, slip,
               lidar, simulator
  nodelogic/   each node's logic without rclpy: its parameter table (params: declared once,
               defaults from the core's dataclasses), build_config and processor, for odometry,
               detector, ekf, follower and sim; messages (factories, conversions), tf (the
               transform tree), lockstep (the simulator's half of the lock-step protocol);
               `python -m modelo_omnidireccional.nodelogic` writes config/*.yaml from the tables
  ros/         rclpy glue shared by the nodes: node_main (one main, one signal handling), params
               (declaring a table), step_publisher, tf_cache, lockstep (a node's half), qos,
               conversions
  nodes/       one thin rclpy executable per node (imported by nothing)
  launching.py the node set of `./omni up` and of the launch file, and its supervision
  offline/     the system without DDS: pipeline (the five processors in one process), replay
               (a bag through the nodes' logic), bags (rosbags types, reading, writing),
               recorder (recording and playing over DDS)
  viewer/      `./omni view`: a Foxglove WebSocket relay of the live topics (schema, server,
               relay, client), bag streaming (bagstream), rerun's web viewer (rerun_view), and
               running it beside a run (launch); never part of the lock-step
  experiments/ the course's experiments on the real nodes: runner, one module per experiment,
               timeline, report, plots
  bench/       `./omni bench`: common, pipeline, ekf, detector, scaling, graph, machine, and
               references (the independent references the checks use)
  cli/         `./omni`: argument parsing and printing only; nothing outside imports it
"""
