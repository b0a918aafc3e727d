# Landmarks detected in one scan.
std_msgs/Header header  # stamp: the scan's stamp; frame_id: the frame range/bearing refer to
Landmark[] landmarks
