# Motion fields of all links of a robot for one joint sample.

# stamp: copied from the input sample (JointState / JointJet);
# frame_id: world frame = the URDF root link, in which every field is expressed
std_msgs/Header header

# derivative order n of every field in links (1 = velocity, 2 = + acceleration,
# 3 = + jerk, ...)
uint8 order

# true when some joint derivatives were estimated (e.g. finite differences over a
# sensor_msgs/JointState stream) rather than given exactly (JointJet input)
bool estimated

# one entry per link (URDF links in kinematic-tree order)
LinkMotionField[] links
