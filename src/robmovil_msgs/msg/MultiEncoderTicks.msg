# Absolute encoder counts of the four wheels, as published by the course's CoppeliaSim scene.
# Order: 0 front-left, 1 front-right, 2 rear-left, 3 rear-right.
# Counts grow when a wheel turns "forward" and are not reset; they wrap as int32.
std_msgs/Header header  # stamp: the instant the counts were read; frame_id: base_link
int32[] ticks           # [ticks] 500 ticks per wheel revolution on the course platform
