"""The no-op echo node of the benchmarks (bench_node.py, soak.py): the latency floor any node
sits on.

Run as ``python -c ECHO [input_topic] [output_topic]``: subscribes to JointJet on the input topic
(default /joint_jet) and republishes each message unchanged on the output topic (default
/echo/jerk_bounds), with rclpy's EventsExecutor; SIGINT/SIGTERM stop it.  Importing this module has
no side effects (bench_node.py, by contrast, picks a private ROS_DOMAIN_ID when imported).
"""

ECHO_INPUT = "/echo/joint_jet"
ECHO = r"""
import signal, sys, threading
import rclpy
from rclpy.experimental import EventsExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from hyperkin_msgs.msg import JointJet
rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *a: stop.set())
signal.signal(signal.SIGTERM, lambda *a: stop.set())
node = rclpy.create_node('echo')
qi = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
qo = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
pub = node.create_publisher(
    JointJet, sys.argv[2] if len(sys.argv) > 2 else '/echo/jerk_bounds', qo)
node.create_subscription(
    JointJet, sys.argv[1] if len(sys.argv) > 1 else '/joint_jet', pub.publish, qi)
ex = EventsExecutor(); ex.add_node(node)
while not stop.is_set():
    ex.spin_once(timeout_sec=0.1)
node.destroy_node(); rclpy.try_shutdown()
"""
