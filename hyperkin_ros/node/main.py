"""``hyperkin_node``: start the node, spin it, stop cleanly on SIGINT/SIGTERM."""

from __future__ import annotations

import gc
import signal
import sys
import threading

__all__ = ["main", "make_executor", "spin_until"]


def make_executor(kind: str, context=None):
    """``events`` → rclpy.experimental.EventsExecutor, ``single`` → SingleThreadedExecutor."""
    if kind == "events":
        from rclpy.experimental import EventsExecutor

        return EventsExecutor(context=context)
    if kind == "single":
        from rclpy.executors import SingleThreadedExecutor

        return SingleThreadedExecutor(context=context)
    raise ValueError(f"executor must be 'events' or 'single', got {kind!r}")


def spin_until(executor, stop: threading.Event, timeout: float = 0.1) -> None:
    """``spin_once`` loop (EventsExecutor's ``spin()`` runs no callbacks in these wheels)."""
    while not stop.is_set():
        executor.spin_once(timeout_sec=timeout)


def single_threaded_blas() -> bool:
    """Limit numpy's OpenBLAS to one thread (best effort; True if done).  The node's matrices are
    tiny: extra BLAS threads only spin beside the executor and double its CPU on 2 cores."""
    import ctypes
    import glob
    import os

    import numpy as np

    for lib in glob.glob(
        os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs", "*openblas*")
    ):
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in (
            "scipy_openblas_set_num_threads64_",
            "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_",
            "openblas_set_num_threads",
        ):
            fn = getattr(handle, name, None)
            if fn is not None:
                fn(1)
                return True
    return False


def main(args=None) -> int:
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from .node import HyperkinNode

    single_threaded_blas()
    try:
        rclpy.init(
            args=args if args is not None else sys.argv,
            signal_handler_options=SignalHandlerOptions.NO,
        )
    except Exception as exc:  # e.g. a --params-file that does not exist or does not parse
        print(f"hyperkin_node: refusing to start: {_one_line(exc)}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def on_signal(signum, frame):  # our own handler: the EventsExecutor ignores SIGINT/SIGTERM
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    node = None
    try:
        try:
            node = HyperkinNode()
            executor = make_executor(node.get_parameter("executor").value)
        except Exception as exc:
            print(f"hyperkin_node: refusing to start: {_one_line(exc)}", file=sys.stderr)
            return 1
        executor.add_node(node)
        # everything allocated so far (modules, model, templates) is long-lived: frozen, a full
        # collection no longer walks it (a multi-ms pause otherwise)
        gc.collect()
        gc.freeze()
        node.get_logger().info(
            f"ready: order {node.handler.config.order}, model {node.handler.model_source}, "
            f"executor {node.get_parameter('executor').value}"
        )
        spin_until(executor, stop)
        executor.shutdown(timeout_sec=0.5)
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.try_shutdown()
    return 0


def _one_line(exc: Exception) -> str:
    """The first line of an exception's message (rcl errors carry file/line context after it)."""
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]
