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
    argv = list(args if args is not None else sys.argv)
    try:
        limits = start_arguments(argv)
    except ValueError as exc:
        print(f"hyperkin_node: refusing to start: {exc}", file=sys.stderr)
        return 1
    try:
        rclpy.init(
            args=argv,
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
            unknown_link_limits(limits, node.handler.model)
            node.requested_link_limits = set(limits)  # checked again by each later model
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
            f"ready: order {node.handler.config.order}, model "
            f"{node.handler.model_source if node.handler.model else node.model_wait_reason()}, "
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


def _ros_args(argv) -> list[str]:
    """The arguments inside ``--ros-args`` ... [``--``] sections."""
    out, inside = [], False
    for a in argv:
        if a == "--ros-args":
            inside = True
        elif a == "--":
            inside = False
        elif inside:
            out.append(a)
    return out


def _flatten(d, prefix="") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _params_file(path: str) -> set[str]:
    """Parameter names set by a params file (any node's ``ros__parameters``)."""
    import yaml

    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        raise ValueError(f"--params-file {path!r} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"--params-file {path!r} is a directory, not a YAML file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read --params-file {path!r}: {exc}") from None
    except yaml.YAMLError as exc:
        raise ValueError(f"--params-file {path!r} is not valid YAML: {_one_line(exc)}") from None
    if data is None:
        return set()
    if not isinstance(data, dict):
        raise ValueError(f"--params-file {path!r} must map node names to ros__parameters")
    names = set()
    for section in data.values():
        if isinstance(section, dict) and isinstance(section.get("ros__parameters"), dict):
            names |= set(_flatten(section["ros__parameters"]))
    return names


def start_arguments(argv) -> set[str]:
    """Check the ``--params-file`` arguments (rcl's own error is several lines with C source
    locations); returns the per-link limit names (``jerk_limits.<link>``) set by them and by
    ``-p``."""
    args = _ros_args(argv)
    names = set()
    for i, a in enumerate(args):
        value = args[i + 1] if i + 1 < len(args) else None
        if a == "--params-file":
            if value is None:
                raise ValueError("--params-file needs a file name")
            names |= _params_file(value)
        elif a in ("-p", "--param") and value is not None:
            names.add(value.partition(":=")[0].rpartition(":")[2])
    return {n for n in names if n.startswith("jerk_limits.")}


def unknown_link_limits(names, model) -> None:
    """``ValueError`` for a ``jerk_limits.<link>`` of a link the loaded model does not have
    (the node declares those of its model only: the value would be ignored)."""
    if model is None:  # no model yet (waiting for robot_description): not checked here
        return
    bad = sorted(n for n in names if n.partition(".")[2] not in model.link_names)
    if bad:
        raise ValueError(
            f"{bad[0]}: the robot model has no link {bad[0].partition('.')[2]!r} "
            f"(links: {', '.join(model.link_names)})"
        )


def _one_line(exc: Exception) -> str:
    """The first line of an exception's message (rcl errors carry file/line context after it)."""
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]
