# Motion field of one rigid link up to derivative order n (n = len(phi) / 9).
# The velocity-like field of order j of the link is affine in the world point p:
#   d^j p / dt^j = Phi_j * p + a_j        (p a point fixed to the link, in the world frame)
# Everything is expressed in the world frame (the URDF root link, see
# MotionFieldArray.header.frame_id).

# link name (URDF link)
string link

# Phi_1..Phi_n, each a 3x3 matrix stored row-major, concatenated: n x 9 entries.
# phi[(j - 1) * 9 + 3 * r + c] = Phi_j[r, c], in 1/s^j.
# (Phi_1 is the skew-symmetric matrix of the angular velocity.)
float64[] phi

# a_1..a_n, each a 3-vector, concatenated: n x 3 entries.
# a[(j - 1) * 3 + r] = a_j[r], in m/s^j.
float64[] a

# Convenience: derivatives of the link-frame origin o (world frame),
# i.e. Phi_j * o + a_j for j = 1, 2, 3 (zero where j > n).
# linear velocity of the link origin [m/s]
geometry_msgs/Vector3 linear_velocity
# linear acceleration of the link origin [m/s^2]
geometry_msgs/Vector3 linear_acceleration
# linear jerk of the link origin [m/s^3]
geometry_msgs/Vector3 linear_jerk

# angular velocity of the link, world frame [rad/s]
geometry_msgs/Vector3 angular_velocity
# angular acceleration of the link, world frame [rad/s^2] (zero when n < 2)
geometry_msgs/Vector3 angular_acceleration
