# A landmark (post) seen by the robot, in polar coordinates of the frame named by the
# enclosing LandmarkArray's header (base_link).
float32 range    # [m] distance from the frame origin to the landmark's centre
float32 bearing  # [rad] angle from the frame's +x axis, counter-clockwise positive
