# One point of a Trajectory, as the course's robmovil_msgs defines it.
geometry_msgs/Transform transform            # the pose to be at
geometry_msgs/Twist velocity                 # the velocity there
geometry_msgs/Twist acceleration             # the acceleration there
builtin_interfaces/Duration time_from_start  # when, from the trajectory's header stamp
