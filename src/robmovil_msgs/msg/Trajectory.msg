# A timed trajectory, as the course's robmovil_msgs defines it.
std_msgs/Header header       # frame_id: the frame the points' transforms are in
TrajectoryPoint[] points     # in time order
