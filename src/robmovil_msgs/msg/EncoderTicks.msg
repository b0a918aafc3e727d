# Encoder counts of a two-wheel robot, as the course's robmovil_msgs defines them (the course
# workspace ships this message; the four-wheel platform here publishes MultiEncoderTicks).
std_msgs/Header header       # stamp: the instant the counts were read
std_msgs/Int32 ticks_left    # [ticks] absolute count of the left wheel
std_msgs/Int32 ticks_right   # [ticks] absolute count of the right wheel
