"""modelo_omnidireccional: odometry, landmarks, EKF and trajectory following for a Mecanum robot.

Layout:
  core/   numpy-only algorithms (no rclpy import): kinematics, odometry, detector, EKF,
          trajectory and control, the simulator, metrics. Run in nodes, experiments and tests.
  ros/    glue shared by the nodes: parameters, message conversions, TF without tf2_ros.
  nodes/  thin rclpy adapters, one executable each.
  cli/    the ./omni tool: run, up, bag, replay, experiment, report, bench.
"""
