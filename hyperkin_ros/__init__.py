"""hyperkin_ros: higher-order motion fields (velocity, acceleration, jerk, …) of robot links.

The math (``multidual``, ``kinematics``, ``bounds``) imports numpy only; the ROS
node and bag tools are thin adapters on top.
"""

__version__ = "0.1.0"
