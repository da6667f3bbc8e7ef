# Jerk bounds of all monitored links for one joint sample.

# stamp: copied from the input sample; frame_id: world frame (URDF root link)
std_msgs/Header header

# one entry per monitored link
JerkBound[] links

# true when any entry of links has exceeded == true
bool any_exceeded
