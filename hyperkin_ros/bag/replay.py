"""``hyperkin replay``: publish a bag's joint topic over ROS 2 at the recorded timing (thin rclpy
adapter).

The raw CDR bytes from the bag are published unchanged (``Publisher.publish``
accepts serialised bytes), paced by the bag receive times scaled by ``rate``
against a monotonic clock.  rclpy is imported here only.
"""

from __future__ import annotations

import time

__all__ = ["replay_bag"]


def _message_class(msgtype: str):
    from importlib import import_module

    pkg, _, name = msgtype.split("/")
    try:
        return getattr(import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        raise ValueError(
            f"message type {msgtype} is not available in this ROS environment"
        ) from None


def _publish_paced(pub, messages, rate: float) -> tuple[int, float]:
    """Publish (bag time ns, CDR bytes) at the bag timing scaled by ``rate``: (messages, wall
    seconds)."""
    n = 0
    start_wall = start_bag = None
    for t, raw in messages:
        if start_wall is None:
            start_wall, start_bag = time.monotonic(), t
        delay = start_wall + (t - start_bag) * 1e-9 / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        pub.publish(bytes(raw))
        n += 1
    return n, 0.0 if start_wall is None else time.monotonic() - start_wall


def replay_bag(
    bag,
    *,
    topic: str | None = None,
    rate: float = 1.0,
    out_topic: str | None = None,
    wait_subscribers: int = 0,
    wait_timeout: float = 10.0,
    depth: int = 1000,
    context=None,
    log=print,
) -> dict:
    """Publish the joint topic of ``bag``; returns {'published', 'duration', 'topic'}.

    ``wait_subscribers``: wait (up to ``wait_timeout`` s) until that many
    subscriptions are matched before the first message.  ``context``: an
    initialised rclpy Context (default: initialise the global one here).
    """
    from .msgtypes import JOINT_TYPES
    from .reading import iter_raw, joint_connection, open_reader

    if not rate > 0:
        raise ValueError(f"--rate must be > 0, got {rate}")
    try:
        import rclpy
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    except ImportError:
        raise ValueError("replay needs rclpy (a ROS 2 environment)") from None
    reader = open_reader(bag)
    own = context is None
    node = None
    try:
        conns = joint_connection(reader, topic, JOINT_TYPES)
        cls = _message_class(conns[0].msgtype)
        name = out_topic or conns[0].topic
        if own:
            rclpy.init()
            ctx = rclpy.get_default_context()
        else:
            ctx = context
        node = rclpy.create_node("hyperkin_replay", context=ctx)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE
        )
        pub = node.create_publisher(cls, name, qos)
        if wait_subscribers:
            end = time.monotonic() + wait_timeout
            while pub.get_subscription_count() < wait_subscribers:
                if time.monotonic() > end:
                    raise ValueError(f"no subscriber on {name} after {wait_timeout} s")
                time.sleep(0.01)
        n, duration = _publish_paced(pub, iter_raw(reader, conns, bag), rate)
        log(f"replayed {n} messages on {name} in {duration:.3f} s (rate {rate})")
        time.sleep(0.2)  # let the middleware flush the last reliable samples
        return {"published": n, "duration": duration, "topic": name}
    finally:
        if node is not None:
            node.destroy_node()
        if own and rclpy.ok():
            rclpy.shutdown()
        reader.close()
