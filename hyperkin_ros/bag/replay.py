"""``hyperkin replay``: publish a bag's joint topic over ROS 2 at the recorded timing (thin rclpy
adapter).

The raw CDR bytes from the bag are published unchanged (``Publisher.publish``
accepts serialised bytes), paced by the bag receive times scaled by ``rate``
against a monotonic clock.  ``clock`` (Hz) also publishes the playback time on
``/clock`` (rosgraph_msgs/Clock, as ``ros2 bag play --clock``): the bag time of
the loop's first message plus the elapsed wall time × ``rate``, so nodes with
``use_sim_time`` follow the bag.  ``loop`` plays the bag again and again; each
loop starts over at the bag's first time (the clock and the message stamps jump
back).  rclpy is imported here only.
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


class _Clock:
    """Publishes the playback time on /clock every ``1/hz`` wall seconds."""

    def __init__(self, pub, hz: float):
        from rosgraph_msgs.msg import Clock

        self.pub, self.period, self.msg = pub, 1.0 / hz, Clock()
        self.due = 0.0  # monotonic time of the next tick
        self.published = 0

    def publish(self, bag_ns: int, now: float) -> None:
        self.msg.clock.sec, self.msg.clock.nanosec = divmod(int(bag_ns), 10**9)
        self.pub.publish(self.msg)
        self.published += 1
        self.due = max(self.due + self.period, now)


def _play_once(pub, messages, rate: float, clock: _Clock | None, stats: dict) -> int:
    """Publish (bag time ns, CDR bytes) at the bag timing scaled by ``rate`` (and ticks of
    ``clock`` while waiting); counts into ``stats`` ('published', 'duration' wall s) as it goes
    (an interrupted loop is counted too).  Returns the messages of this loop."""
    n = 0
    start_wall = start_bag = None
    done = stats["duration"]
    for t, raw in messages:
        if start_wall is None:
            start_wall, start_bag = time.monotonic(), t
            if clock is not None:  # the loop's start time first: a jump back is seen at once
                clock.publish(t, start_wall)
        due = start_wall + (t - start_bag) * 1e-9 / rate
        while True:
            now = time.monotonic()
            if clock is not None and now >= clock.due:
                clock.publish(start_bag + int((now - start_wall) * rate * 1e9), now)
            if now >= due:
                break
            time.sleep(max(0.0, min(due, clock.due if clock else due) - now))
        pub.publish(bytes(raw))
        n += 1
        stats["published"] += 1
        stats["duration"] = done + (now - start_wall)
        stats["span"] = t - start_bag  # bag ns of this loop so far
    return n


def _check(rate, clock, wait_subscribers, wait_timeout) -> None:
    import math

    if not (rate > 0 and math.isfinite(rate)):
        raise ValueError(f"--rate must be a number > 0, got {rate}")
    if not (clock >= 0 and math.isfinite(clock)):
        raise ValueError(f"--clock must be a frequency > 0 Hz, got {clock}")
    if wait_subscribers < 0:
        raise ValueError(f"--wait-subscribers must be >= 0, got {wait_subscribers}")
    if not wait_timeout >= 0:
        raise ValueError(f"wait_timeout must be >= 0 s, got {wait_timeout}")


def _wait_for(pub, count: int, timeout: float, name: str) -> None:
    end = time.monotonic() + timeout
    while pub.get_subscription_count() < count:
        if time.monotonic() > end:
            raise ValueError(f"no subscriber on {name} after {timeout} s")
        time.sleep(0.01)


def replay_bag(
    bag,
    *,
    topic: str | None = None,
    rate: float = 1.0,
    out_topic: str | None = None,
    wait_subscribers: int = 0,
    wait_timeout: float = 10.0,
    depth: int = 1000,
    clock: float = 0.0,
    loop: bool = False,
    context=None,
    log=print,
) -> dict:
    """Publish the joint topic of ``bag``; returns {'published', 'duration', 'topic', 'loops',
    'clock_messages'}.

    ``wait_subscribers``: wait (up to ``wait_timeout`` s) until that many
    subscriptions are matched before the first message.  ``clock``: publish
    /clock at this rate, Hz (0: not).  ``loop``: play again and again until
    interrupted (KeyboardInterrupt ends the replay normally).  ``context``: an
    initialised rclpy Context (default: initialise the global one here).
    """
    from .msgtypes import JOINT_TYPES
    from .reading import damage_lines, iter_raw, joint_connection, open_reader

    _check(rate, clock, wait_subscribers, wait_timeout)
    try:
        import rclpy
        import rclpy.exceptions
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
    except ImportError:
        raise ValueError("replay needs rclpy (a ROS 2 environment)") from None
    reader = open_reader(bag)
    own = context is None
    node = None
    stats = {"published": 0, "duration": 0.0, "loops": 0, "span": 0}
    try:
        conns = joint_connection(reader, topic, JOINT_TYPES)
        cls = _message_class(conns[0].msgtype)
        name = out_topic or conns[0].topic
        if own:  # our own SIGINT handling: Ctrl-C ends a --loop replay with its summary
            rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
        node = rclpy.create_node("hyperkin_replay", context=context)
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE
        )
        try:
            pub = node.create_publisher(cls, name, qos)
        except rclpy.exceptions.InvalidTopicNameException as exc:
            raise ValueError(f"cannot publish on {name!r}: {str(exc).splitlines()[0]}") from None
        tick = None
        if clock:
            from rosgraph_msgs.msg import Clock

            tick = _Clock(node.create_publisher(Clock, "/clock", 10), clock)
        if wait_subscribers:
            _wait_for(pub, wait_subscribers, wait_timeout, name)
        try:
            while True:
                if not _play_once(pub, iter_raw(reader, conns, bag), rate, tick, stats):
                    raise ValueError(f"topic {conns[0].topic} has no messages")
                if loop and stats["span"] <= 0:  # else an endless loop without any pause
                    raise ValueError(
                        f"--loop needs messages at different times; {conns[0].topic} has "
                        f"{stats['published']} at one time"
                    )
                stats["loops"] += 1
                if not loop:
                    break
        except KeyboardInterrupt:  # the end of a --loop replay (Ctrl-C, SIGTERM)
            pass
        log(
            f"replayed {stats['published']} messages on {name} in {stats['duration']:.3f} s "
            f"(rate {rate}"
            + (f", {stats['loops']} loops" if loop else "")
            + (f", /clock at {clock:g} Hz" if clock else "")
            + ")"
        )
        for line in damage_lines(reader, reader.read.count, "replayed"):
            log(f"warning: {line}")
        time.sleep(0.2)  # let the middleware flush the last reliable samples
        return dict(stats, topic=name, clock_messages=tick.published if tick else 0)
    finally:
        if node is not None:
            node.destroy_node()
        if own and rclpy.ok():
            rclpy.shutdown()
        reader.close()
