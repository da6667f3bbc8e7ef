# Joint limits of the bundled KUKA LBR iiwa 7 R800 (config/urdf/iiwa7.urdf) for
# `hyperkin envelope`, in the ros2_control / MoveIt joint_limits.yaml format:
#   hyperkin envelope --limits config/iiwa7_joint_limits.yaml --links iiwa_link_ee --time-limit 60
#
# Positions and velocities: the URDF's (KUKA's data sheet: ±170/±120/±170/±120/±170/±120/±175 deg,
# 98/98/100/130/140/180/180 deg/s), repeated here so the file stands alone.
# Accelerations: KUKA publishes none. These are the measured averages of Larsen, "Including a
# Collaborative Robot in Digital Twin Manufacturing Systems" (Chalmers, 2019, Table 4), as
# Drake's iiwa_description uses them: 490.77, 490.80, 500.77, 650.71, 700.73, 900.66,
# 900.69 deg/s² -> 8.57, 8.57, 8.74, 11.36, 12.23, 15.72, 15.72 rad/s² (5/s x the velocity
# limits: full speed in 0.2 s).
# Jerks: KUKA publishes none either; 10/s x the acceleration (full acceleration in 0.1 s),
# a planner's limit for smooth motion, well below what the drives can do.
# (benchmarks/bench_envelope.py uses two other sets: Franka's published Panda limits, and a
# flat 5 rad/s², 50 rad/s³; this file is the iiwa's own measured accelerations.)
joint_limits:
  iiwa_joint_1:
    has_position_limits: true
    min_position: -2.96706
    max_position: 2.96706
    has_velocity_limits: true
    max_velocity: 1.710423
    has_acceleration_limits: true
    max_acceleration: 8.57
    has_jerk_limits: true
    max_jerk: 85.7
  iiwa_joint_2:
    has_position_limits: true
    min_position: -2.094395
    max_position: 2.094395
    has_velocity_limits: true
    max_velocity: 1.710423
    has_acceleration_limits: true
    max_acceleration: 8.57
    has_jerk_limits: true
    max_jerk: 85.7
  iiwa_joint_3:
    has_position_limits: true
    min_position: -2.96706
    max_position: 2.96706
    has_velocity_limits: true
    max_velocity: 1.745329
    has_acceleration_limits: true
    max_acceleration: 8.74
    has_jerk_limits: true
    max_jerk: 87.4
  iiwa_joint_4:
    has_position_limits: true
    min_position: -2.094395
    max_position: 2.094395
    has_velocity_limits: true
    max_velocity: 2.268928
    has_acceleration_limits: true
    max_acceleration: 11.36
    has_jerk_limits: true
    max_jerk: 113.6
  iiwa_joint_5:
    has_position_limits: true
    min_position: -2.96706
    max_position: 2.96706
    has_velocity_limits: true
    max_velocity: 2.443461
    has_acceleration_limits: true
    max_acceleration: 12.23
    has_jerk_limits: true
    max_jerk: 122.3
  iiwa_joint_6:
    has_position_limits: true
    min_position: -2.094395
    max_position: 2.094395
    has_velocity_limits: true
    max_velocity: 3.141593
    has_acceleration_limits: true
    max_acceleration: 15.72
    has_jerk_limits: true
    max_jerk: 157.2
  iiwa_joint_7:
    has_position_limits: true
    min_position: -3.054326
    max_position: 3.054326
    has_velocity_limits: true
    max_velocity: 3.141593
    has_acceleration_limits: true
    max_acceleration: 15.72
    has_jerk_limits: true
    max_jerk: 157.2
