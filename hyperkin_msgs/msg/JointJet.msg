# Joint-space jet of a robot at one instant: the joint positions and their time
# derivatives up to order n. Units per joint: rad for revolute joints, m for
# prismatic joints, and "/s^k" for the k-th derivative (rad/s^k or m/s^k).
# The jet order n is 3 + len(higher) / len(name) (n >= 1; velocity, acceleration
# and jerk may be empty for n < 1, 2, 3 respectively).

# stamp: time of the sample; frame_id: unused (may be empty)
std_msgs/Header header

# joint names, same order in every array below
string[] name

# q: joint positions [rad or m], len(name) entries
float64[] position

# dq/dt: joint velocities [rad/s or m/s], len(name) entries or empty
float64[] velocity

# d2q/dt2: joint accelerations [rad/s^2 or m/s^2], len(name) entries or empty
float64[] acceleration

# d3q/dt3: joint jerks [rad/s^3 or m/s^3], len(name) entries or empty
float64[] jerk

# derivatives of order 4..n, row-major, shape (n - 3) x len(name):
# higher[(k - 4) * len(name) + i] = d^k q_i / dt^k [rad/s^k or m/s^k].
# Empty for n <= 3.
float64[] higher

# sequence number of this sample in its publisher's stream [count]: 1, 2, 3, ... with no
# gaps, so a receiver can count samples lost in between exactly (the hyperkin node reports
# them in /diagnostics as inputs_lost.joint_jet_seq). 0 = not set (then losses can only be
# estimated from header stamp gaps). A value that does not increase marks a publisher restart.
uint64 seq
