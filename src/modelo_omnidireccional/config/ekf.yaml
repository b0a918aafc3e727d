# ekf_node: the defaults (core.ekf.EkfConfig's, the improved filter). `ros2 param describe`
# gives each one's meaning and range. Filter parameters may change at run time (the filter
# restarts from its current estimate); frames, initial pose, map_file, diagnostics_rate are
# read-only.
#
# The seed's filter exactly (EkfConfig.seed()): preset: seed with the rest as below; or, by
# hand, motion_model: velocity, process_noise: per_step, association: l1, scan_timing: arrival,
# estimate_odometry_scale: false, range_std: 0.1, bearing_std: 0.0872664626 (5 deg),
# reacquire_after_scans: 0 (the other numbers below are already the seed's Q per step and Sigma0).
ekf_localizer:
  ros__parameters:
    preset: default               # default | seed (sets the four choices above to the seed's)
    motion_model: pose_increment  # pose_increment (odometry pose increment) | velocity (twist * dt)
    process_noise: per_second     # per_second (density + per distance) | per_step (the seed's)
    step_noise_std_x: 0.05        # [m] per odometry step, map frame (per_step)
    step_noise_std_y: 0.05        # [m]
    step_noise_std_yaw: 0.03490658503988659   # [rad] (2 deg)
    noise_density_x: 0.01         # [m/sqrt(s)] body frame (per_second)
    noise_density_y: 0.006        # [m/sqrt(s)]
    noise_density_yaw: 0.02       # [rad/sqrt(s)]
    noise_per_distance_x: 0.0045  # [sqrt(m)] body frame (per_second)
    noise_per_distance_y: 0.015   # [sqrt(m)]
    noise_per_distance_yaw: 0.015  # [sqrt(rad)]
    estimate_odometry_scale: true  # estimate the odometry's scale factors x, y, yaw as states
    initial_scale_std_x: 0.1      # [-] prior std of each scale factor around 1
    initial_scale_std_y: 0.1      # [-]
    initial_scale_std_yaw: 0.1    # [-]
    scale_noise_density_x: 0.001  # [1/sqrt(s)] random walk of the scale factors
    scale_noise_density_y: 0.001  # [1/sqrt(s)]
    scale_noise_density_yaw: 0.001  # [1/sqrt(s)]
    range_std: 0.005              # [m] landmark range noise (the circle fit's, measured)
    bearing_std: 0.002            # [rad] landmark bearing noise
    association: mahalanobis      # mahalanobis (chi^2-gated nearest neighbour) | l1 (the seed's)
    gate_probability: 0.99        # chi^2 (2 DoF) gate probability, in (0, 1)
    ambiguity_margin: 9.210340371976184   # [-] 2 ln 100: the runner-up is 100x less likely
    initial_variance_x: 0.01      # [m^2] Sigma0
    initial_variance_y: 0.01      # [m^2]
    initial_variance_yaw: 0.01    # [rad^2]
    scan_timing: stamp            # stamp (applied at the scan stamp) | arrival (the seed's)
    buffer_duration: 1.0          # [s] of odometry and scans kept for late scans
    reacquire_after_scans: 3      # lost after 3 scans with >= 2 posts gated out, most of them
    reacquire_std_x: 0.1          # [m] pose std added per further lost scan (0 scans: never)
    reacquire_std_y: 0.1          # [m]
    reacquire_std_yaw: 0.05       # [rad]
    initial_pose_source: tf       # tf: (map -> odom) o first odometry, waits for map -> odom
    #                               | parameter: initial_pose
    initial_pose: [-2.0, 2.0, 1.5707963267948966]   # [m, m, rad] the course scene's start
    map_file: ''                  # YAML list of [x, y] or a world file; used until /posts arrives
    publish_map_to_odom: false    # REP 105: publish map -> odom instead of map -> base_link_ekf
    map_frame: map
    odom_frame: odom
    base_frame: base_link         # frame of the odometry's body and of the landmarks
    ekf_frame: base_link_ekf      # child frame of the estimate
    diagnostics_rate: 1.0         # [Hz] /ekf/diagnostics, node clock
    landmark_timeout: 5.0         # [s] diagnostics WARN when no landmark was accepted for this long
