# Worst-case jerk of one link over its geometry (collision/visual points or its
# bounding hull), for one joint sample. All vectors in the world frame.

# link name (URDF link)
string link

# max over the link geometry of |d^3 p / dt^3| [m/s^3]
float64 max_jerk

# 1-sigma uncertainty of max_jerk from the derivative estimate (JointState input) [m/s^3];
# 0 for exact JointJet input
float64 max_jerk_sigma

# world point where max_jerk is reached [m]
geometry_msgs/Point point

# configured jerk limit for this link [m/s^3] (<= 0 or inf: no limit)
float64 limit

# true when max_jerk > limit
bool exceeded

# limit - max_jerk [m/s^3]; negative when exceeded (inf when there is no limit)
float64 margin

# max over the link geometry of the speed |dp/dt| [m/s]
float64 max_speed

# max over the link geometry of the acceleration magnitude |d^2 p / dt^2| [m/s^2]
float64 max_acceleration
