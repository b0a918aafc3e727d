# ekf_node: the landmark EKF (core.ekf.EkfConfig's defaults, the improved filter; preset: seed
# gives the seed's filter).
# Generated from the node's parameter table (nodelogic): edit the table, then run
#   ./omni exec python -m modelo_omnidireccional.nodelogic
# `ros2 param describe` gives each parameter's range. Keyed /**/<node name>: the node in
# any namespace (a bare name would match it at the root only).
/**/ekf_localizer:
  ros__parameters:
    # 'seed': the seed's filter (EkfConfig.seed(): velocity model, per-step Q, L1 association,
    #   update on arrival, R 0.1 m / 5 deg, three states), overriding the parameters it differs
    #   in; 'default': the parameters as given (one of: default, seed)
    preset: default
    # Prediction increment: the odometry pose increment, or the seed's twist * dt (one of:
    #   pose_increment, velocity)
    motion_model: pose_increment
    # Process noise Q: per_second (noise_density and noise_per_distance, independent of the
    #   odometry rate) or per_step (the seed's step_noise_std per odometry message) (one of:
    #   per_second, per_step)
    process_noise: per_second
    # Per-step Q standard deviation (process_noise per_step), map frame, x [m]
    step_noise_std_x: 0.05
    # Per-step Q standard deviation (process_noise per_step), map frame, y [m]
    step_noise_std_y: 0.05
    # Per-step Q standard deviation (process_noise per_step), map frame, yaw [rad]
    step_noise_std_yaw: 0.03490658503988659
    # Random slip density (process_noise per_second), body frame, x [m/sqrt(s)]
    noise_density_x: 0.01
    # Random slip density (process_noise per_second), body frame, y [m/sqrt(s)]
    noise_density_y: 0.006
    # Random slip density (process_noise per_second), body frame, yaw [rad/sqrt(s)]
    noise_density_yaw: 0.02
    # Noise per distance travelled (process_noise per_second), body frame, x [sqrt(m)]
    noise_per_distance_x: 0.0045
    # Noise per distance travelled (process_noise per_second), body frame, y [sqrt(m)]
    noise_per_distance_y: 0.015
    # Noise per distance travelled (process_noise per_second), body frame, yaw [sqrt(rad)]
    noise_per_distance_yaw: 0.015
    # Estimate the odometry's systematic scale factors (ground truth / odometry, body x, y, yaw)
    #   as three extra states
    estimate_odometry_scale: true
    # Prior std of the odometry scale factor around 1 (estimate_odometry_scale), x [-]
    initial_scale_std_x: 0.1
    # Prior std of the odometry scale factor around 1 (estimate_odometry_scale), y [-]
    initial_scale_std_y: 0.1
    # Prior std of the odometry scale factor around 1 (estimate_odometry_scale), yaw [-]
    initial_scale_std_yaw: 0.1
    # Random walk density of the odometry scale factor (estimate_odometry_scale), x [1/sqrt(s)]
    scale_noise_density_x: 0.001
    # Random walk density of the odometry scale factor (estimate_odometry_scale), y [1/sqrt(s)]
    scale_noise_density_y: 0.001
    # Random walk density of the odometry scale factor (estimate_odometry_scale), yaw
    #   [1/sqrt(s)]
    scale_noise_density_yaw: 0.001
    # After each update, carry the covariance to the corrected pose as the invariant EKF does
    #   (the right-invariant error on SE(2)), so one landmark seen again and again gives no
    #   information about the rotation around it; false: the textbook update
    invariant_update: true
    # Landmark range noise, 1 sigma [m]
    range_std: 0.005
    # Landmark bearing noise, 1 sigma [rad]
    bearing_std: 0.002
    # Data association: chi^2-gated nearest neighbour (mahalanobis) or the seed's ungated min |d
    #   range| + |d bearing| (l1) (one of: joint, mahalanobis, l1)
    association: joint
    # Mahalanobis gate: a detection is accepted inside the chi^2 (2 DoF) quantile of this
    #   probability, in (0, 1)
    gate_probability: 0.99
    # A detection is ambiguous unless the runner-up post's squared Mahalanobis distance exceeds
    #   the best one's by this much [-]
    ambiguity_margin: 9.210340371976184
    # A detection whose probability of being clutter under the filter's prior exceeds this moves
    #   the pose only once corroboration_sightings other scans saw the same object (after a
    #   stretch without landmarks a wide prior puts a post in the gate of any false detection);
    #   it is then applied in its place; 1: never asked [-]
    corroboration_risk: 0.001
    # How far before or after a risky detection its other sightings may be (at most
    #   buffer_duration is kept) [s]
    corroboration_window: 1.0
    # Other scans that must have seen a risky detection's object (the same point in odom, within
    #   the gate) [-]
    corroboration_sightings: 2
    # Initial covariance diagonal (Sigma0), x [m^2]
    initial_variance_x: 0.01
    # Initial covariance diagonal (Sigma0), y [m^2]
    initial_variance_y: 0.01
    # Initial covariance diagonal (Sigma0), yaw [rad^2]
    initial_variance_yaw: 0.01
    # Scans applied at their stamp (rewinding over newer odometry) or, as the seed, to the
    #   latest state on arrival (one of: stamp, arrival)
    scan_timing: stamp
    # Odometry and scans kept for late scans [s]
    buffer_duration: 1.0
    # Q is multiplied by a factor learned from the scans (never below 1, at most this), so
    #   odometry noisier than noise_density / noise_per_distance assume does not make the
    #   covariance too small; 1: Q as configured [-]
    max_process_noise_scale: 100.0
    # The factor on Q used is this quantile of its posterior over the scans: higher errs towards
    #   too much noise (wide ellipses), lower towards accuracy where few scans inform it (a
    #   sparse sensor), in (0, 1) [-]
    process_noise_quantile: 0.9
    # Unknown acceleration inside an odometry gap (1 sigma): a scan stamped there is applied at
    #   the interpolated pose with noise a T^2 f (1 - f) / 2 common to its detections, x [m/s^2]
    interpolation_accel_std_x: 1.0
    # Unknown acceleration inside an odometry gap (1 sigma): a scan stamped there is applied at
    #   the interpolated pose with noise a T^2 f (1 - f) / 2 common to its detections, y [m/s^2]
    interpolation_accel_std_y: 1.0
    # Unknown acceleration inside an odometry gap (1 sigma): a scan stamped there is applied at
    #   the interpolated pose with noise a T^2 f (1 - f) / 2 common to its detections, yaw
    #   [rad/s^2]
    interpolation_accel_std_yaw: 1.0
    # Lost after this many consecutive scans with >= 2 posts outside the gate and more rejected
    #   than accepted: each one widens the pose covariance by reacquire_std^2; 0: never
    reacquire_after_scans: 3
    # Pose standard deviation added per lost scan, x [m]
    reacquire_std_x: 0.1
    # Pose standard deviation added per lost scan, y [m]
    reacquire_std_y: 0.1
    # Pose standard deviation added per lost scan, yaw [rad]
    reacquire_std_yaw: 0.05
    # Sensor position in base_link, x [m]
    sensor_mount_x: 0.2736
    # Sensor position in base_link, y [m]
    sensor_mount_y: 0.0
    # Sensor heading in base_link [rad]
    sensor_mount_yaw: 0.0
    # Field of view of the landmark sensor, first bearing in the sensor frame [rad]
    sensor_angle_min: -2.0943951023931953
    # Field of view of the landmark sensor, last bearing in the sensor frame [rad]
    sensor_angle_max: 2.0943951023931953
    # Nearest range at which the sensor reports a landmark [m]
    sensor_range_min: 0.1
    # Farthest range at which the sensor reports a landmark reliably [m] (the course LiDAR: 5.2
    #   m of its 5.6 m)
    sensor_range_max: 5.2
    # A landmark counts as in view only this far inside the field of view [rad]
    sensor_fov_margin: 0.08726646259971647
    # A landmark is hidden when a nearer one comes within this angle of it [rad]
    sensor_occlusion_margin: 0.01842576336416301
    # Radius of the landmarks, for occlusion [m]
    landmark_radius: 0.05
    # Probability that the sensor reports a landmark in view [-]
    detection_probability: 0.9
    # Expected false detections per scan (clutter, outliers, objects not in the map) over the
    #   field of view and range [-]
    clutter_per_scan: 0.1
    # Consecutive consistent scans before a hypothesis alone is published [-]
    confirm_scans: 3
    # Posts matched in one scan that confirm a pose [-]
    min_posts_to_confirm: 3
    # Or: viewpoints (view_distance / view_angle apart) with posts matched that confirm a pose
    #   while the robot moves [-]; 0: off (not yet safe: it confirmed wrong relocalized poses
    #   with a moved post)
    confirm_views: 0
    # Or: distinct posts matched over a consistent run while the hypothesis is alone, from the
    #   scans it explains whole, one or two a scan while the robot moves [-]; 0: off
    run_posts_to_confirm: 4
    # Distinct posts over confirm_scans consistent scans that confirm again a pose refuted for a
    #   moment while alone (lost_after_scans inconsistent scans: a slip burst, a moved post)
    #   [-]; 0: off, confirmed again only as a new pose
    reconfirm_posts: 2
    # Consecutive inconsistent scans after which a confirmed pose is LOST [-]
    lost_after_scans: 3
    # Scans of the windowed NIS in the diagnostics [-]
    window_scans: 10
    # Upper bound (chi^2 quantile) of the windowed NIS: above it, DEGRADED [-]
    window_nis_probability: 0.99
    # Fewer posts matched over the last window_scans scans: DEGRADED [-]
    degraded_min_posts: 2
    # DEGRADED when the largest position std exceeds this many range_std [-]
    degraded_position_sigmas: 10.0
    # DEGRADED when the yaw std exceeds this many bearing_std [-]
    degraded_yaw_sigmas: 25.0
    # LOST when the largest position std exceeds this [m]; 0: never on the covariance alone,
    #   only on the evidence of the scans
    lost_position_std: 0.0
    # Prior probability that the robot jumped away from a confirmed, tracked pose between two
    #   scans (carried, or its odometry failed): a search candidate outside the tracked pose's
    #   prior starts with these odds against it, so a pose refuted for one scan is not left
    #   AMBIGUOUS against a mirror pose the odometry gives no reason for; a kidnap still
    #   switches within a scan or two [-]; 0: off
    jump_probability: 1.0e-06
    # A tracked pose whose prior is wider than the DEGRADED limits also runs the search on a
    #   scan of two or more detections, and the candidates inside this region of the prior
    #   (chi^2, 3 DoF) join as rivals (all of them while no pose is confirmed), so a wide prior
    #   is not matched to the wrong landmarks unchallenged [-]; 0: off
    wide_prior_probability: 0.999
    # Detections after which the field of view and range learned from them (every detection lies
    #   inside the true ones) replace the configured sensor model where it is wider; until then
    #   no landmark counts as missed against a tracked pose [-]; 0: the configured model only
    sensor_extent_detections: 20
    # The evidence's detection probability is learned from the posts the tracked pose expects
    #   and sees (never above detection_probability), with detection_probability as prior worth
    #   this many posts [-]; 0: detection_probability only
    detection_prior_posts: 50.0
    # The filter's association weighs with a clutter (false detections per scan) learned from
    #   the detections the tracked pose refuses (never below clutter_per_scan; the evidence
    #   keeps clutter_per_scan), with clutter_per_scan as prior worth this many scans, and with
    #   the learned detection probability and sensor window [-]; 0: clutter_per_scan only
    clutter_prior_scans: 50.0
    # Evidence against a pose (Page's CUSUM of the scans' log-likelihood ratios) that makes it
    #   inconsistent [-]
    inconsistency_log_ratio: 13.815510557964274
    # A landmark counts as expected only where in view by this many std of its predicted range
    #   and bearing [-]
    visibility_sigmas: 2.0
    # Posts closer together than this many range_std count as one towards min_posts_to_confirm
    #   (a cluster fixes the pose no better than one landmark); 0: every post counts [-]
    distinct_post_sigmas: 3.0
    # A tracked pose remembers the discrepancies it sees on a consistent scan whose other
    #   detections it matched (a landmark expected and not seen, a detection refused: a post
    #   moved or gone, a landmark the map lacks); the same discrepancy seen again is no new
    #   evidence against it. Places of refused detections remembered at most [-]; 0: off, every
    #   discrepancy counts on every scan
    map_errors_kept: 32
    # Supported scans that must show a discrepancy before it is remembered (a map error comes
    #   back, a false detection or a chance miss rarely does at the same place) [-]
    map_error_sightings: 2
    # A refused detection is at a remembered place within this many std of its position in map
    #   (the pose's position std, range_std and bearing_std) [-]
    map_error_sigmas: 3.0
    # Distance between two viewpoints of the multi-view confirmation [m]
    view_distance: 0.2
    # Turn between two viewpoints of the multi-view confirmation [rad]
    view_angle: 0.2
    # Pose hypotheses kept at most [-]
    hypotheses_capacity: 32
    # Scan scores kept per hypothesis for comparisons [-]
    hypotheses_history_scans: 200
    # Hypotheses closer than this are one [m]
    hypotheses_merge_distance: 0.1
    # Hypotheses closer than this in heading are one [rad]
    hypotheses_merge_angle: 0.05
    # Poses whose log-likelihoods differ by less than this fit equally well: all are kept, the
    #   state AMBIGUOUS [-]
    ambiguity_log_ratio: 13.815510557964274
    # Global search: a detection pair matches a map pair within this many std of its distance
    #   [-]
    search_pair_tolerance_sigmas: 4.0
    # Global search: plus this margin (map error) [m]
    search_pair_tolerance_margin: 0.01
    # Global search: detection pairs closer than this are not used [m]
    search_min_pair_baseline: 0.3
    # Global search: pairing radius of a raw candidate [m]
    search_pairing_radius: 0.05
    # Global search: plus this many std of the detection and the heading lever [-]
    search_pairing_sigmas: 4.0
    # Global search: pairings within this many pairs of the best are refined [-]
    search_inlier_slack: 1
    # Global search: refinements per scan at most [-]
    search_max_refinements: 64
    # Global search: candidate poses per scan at most [-]
    search_max_raw_candidates: 20000
    # Global search: Gauss-Newton iterations per refinement [-]
    search_refine_iterations: 6
    # Global search: individual chi^2 gate probability [-]
    search_individual_probability: 0.999
    # Global search: joint compatibility test probability [-]
    search_joint_probability: 0.999
    # Global search: fewest paired detections of a candidate [-]
    search_min_pairings: 2
    # Global search: candidates closer than this are one [m]
    search_merge_distance: 0.1
    # Global search: candidates closer than this in heading are one [rad]
    search_merge_angle: 0.05
    # Global search: candidates returned at most [-]
    search_max_candidates: 32
    # Global search: the robot is within the posts' bounding box grown by this [m]
    search_region_margin: 1.0
    # Start: 'known' from the initial pose (initial_pose_source), 'global' from the scans alone
    #   against the map of posts (no initial pose needed; nothing is published until a single
    #   pose is confirmed). Ignored with preset seed (one of: global, known)
    initialization: known
    # Initial pose: tf = (map -> odom from TF) o (first odometry pose), waiting for map -> odom;
    #   parameter = initial_pose (one of: tf, parameter)
    initial_pose_source: tf
    # Initial pose [x m, y m, yaw rad] of base_link in map, used with initial_pose_source
    #   parameter (default: the course scene's start)
    initial_pose: [-2.0, 2.0, 1.5707963267948966]
    # YAML map used until /posts arrives: a list of [x, y], or a world file (its
    #   posts.positions); empty: wait for /posts
    map_file: ''
    # REP 105: also publish map -> odom (the correction), beside map -> ekf_frame; off because
    #   the course scene publishes map -> odom
    publish_map_to_odom: false
    # Fixed frame of the posts and of the estimate
    map_frame: map
    # Frame of the odometry pose
    odom_frame: odom
    # Robot body frame of the odometry and the landmarks
    base_frame: base_link
    # Child frame of the published estimate
    ekf_frame: base_link_ekf
    # Prepended to each of this node's frames but map_frame, so that robots share one TF tree
    #   (e.g. 'r2/': r2/odom, r2/base_link); empty: the frames as named
    frame_prefix: ''
    # Rate of /ekf/diagnostics, on the node clock [Hz]
    diagnostics_rate: 1.0
    # Diagnostics turn WARN when no landmark was accepted for this long (node clock) [s]
    landmark_timeout: 5.0
