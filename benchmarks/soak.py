"""Soak: the real ``hyperkin_node`` (a subprocess) fed JointJet at a fixed rate for minutes.

    scripts/env.sh python benchmarks/soak.py --minutes 10          # the full soak (1 kHz)
    scripts/env.sh python benchmarks/soak.py --seconds 20 --rate 1000

Reports, from one window per ``--window`` seconds:

* node RSS (``/proc/<pid>/status`` VmRSS) at start and end, and its slope (least squares
  over the windows after the first, kB/min);
* backlog (sent − received outputs, lost ones included) and in-flight backlog (sent after the
  newest output received: what is still queued somewhere) per window: must not grow (queue sizes);
* input→output latency p50/p99 per window (send time → ``~/jerk_bounds`` received, matched by
  the header stamp); drift = p99 of the last window − p99 of the first, the least-squares
  slope of the window p99s (ms/min: creep) and their min/max (the noise to read it against);
* loss: samples sent without an output on ``~/motion_fields`` and ``~/jerk_bounds``, and where
  it happened, from the node's own /diagnostics counters (each input carries ``seq`` 1, 2, …, so
  the node counts every input it never received exactly): ``lost_before_node`` (sent, never
  received by the node: its input queue, depth ``qos.input_depth``), ``lost_in_node`` (received,
  not published) and ``lost_after_node`` (published, never received here: the output writers,
  depth ``qos.output_depth``, or this peer).  After the last sample the peer drains until
  everything arrived or the node's published count and the received counts stop changing (two
  /diagnostics periods), at most ``drain`` s; the driver's own lateness (its send loop stalled:
  the machine) is recorded per window.  After such a stall the driver catches up with at most
  ``max_burst`` samples at once and skips the older slots (``driver_skipped``, never sent, not
  loss): a catch-up burst larger than the node's input queue would be lost there whatever the
  node does (a 0.5 s stall of the driver lost 400 samples that way);
* with ``--floor`` (default for the CLI): a no-op echo node (bench_node's) fed the same
  stream at the same time, its p50/p99 per window — the machine's own latency floor at that
  moment — and the node's p99 above it; the node's own processing time p99 per window (from
  its /diagnostics); the machine's CPU use and steal per window (/proc/stat).  A spike that
  the echo shares is the machine's; one the echo does not share is the node's.

Exit code 0 when there is zero loss, the RSS slope is below ``--max-slope`` kB/min and the
backlog does not grow; 1 otherwise.  ``run_soak()`` is used by ``test/test_faults.py``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

PARAMS = """\
hyperkin:
  ros__parameters:
    use_bundled_model: true
    order: 3
    joint_jet_topic: /{ns}/jet
    joint_states_topic: ""
    publish_markers: false
    executor: events
"""


# builtin_interfaces/Time in little-endian CDR: int32 sec, uint32 nanosec
_STAMP = struct.Struct("<iI")


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def _cpu_ticks() -> tuple[int, int, int]:
    """(busy, steal, total) jiffies of all CPUs since boot (/proc/stat)."""
    with open("/proc/stat") as fh:
        v = [int(x) for x in fh.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    steal = v[7] if len(v) > 7 else 0
    total = sum(v[:8])
    return total - idle - steal, steal, total


def _p(values, q):
    return float(np.percentile(values, q) * 1e3) if len(values) else None


def _int(values: dict, key: str):
    try:
        return int(values[key])
    except (KeyError, ValueError):
        return None


def run_soak(
    seconds: float = 20.0,
    rate: float = 1000.0,
    window: float = 5.0,
    warmup: float = 2.0,
    verbose: bool = True,
    floor: bool = False,
    drain: float = 60.0,
    max_burst: int = 50,
) -> dict:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray

    from hyperkin_ros.demo import node_command, stop_process
    from hyperkin_ros.kinematics import KinematicModel
    from hyperkin_ros.messages import joint_jet
    from hyperkin_ros.node import make_executor
    from hyperkin_ros.resources import bundled_urdf

    ns = f"soak{os.getpid()}_{int(time.time() * 1000) % 100000}"
    tmp = tempfile.mkdtemp(prefix="hyperkin_soak_")
    params = os.path.join(tmp, "params.yaml")
    with open(params, "w") as fh:
        fh.write(PARAMS.format(ns=ns))
    cmd = node_command()
    # (outputs on /hyperkin/...: run it in its own ROS_DOMAIN_ID, as `make` and the tests do)
    proc = echo = node = ctx = None  # (cleaned up in the finally below, whatever fails first)
    result: dict = {}
    try:
        proc = subprocess.Popen(
            cmd + ["--ros-args", "--params-file", params],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        if floor:
            from _echo import ECHO  # (not from bench_node: importing that one sets ROS_DOMAIN_ID)

            echo = subprocess.Popen(
                [sys.executable, "-c", ECHO, f"/{ns}/jet", f"/{ns}/echo"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        node = rclpy.create_node("soak_peer", namespace=f"/{ns}", context=ctx)
        sent_at: dict[int, float] = {}
        lat: list[tuple[float, float]] = []  # (send time, latency s)
        echo_sent: dict[int, float] = {}
        echo_lat: list[float] = []
        proc_p99: list[float] = []  # the node's processing p99 (ms) of each diagnostics period
        proc_p50: list[float] = []  # and its p50
        node_diag: dict = {"values": {}, "count": 0}  # the node's latest /diagnostics values
        # newest: index of the newest sample with an output
        got = {"f": 0, "b": 0, "newest": -1, "primer_f": 0, "primer_b": 0}

        # outputs are taken raw (CDR bytes; the stamp read at its fixed offset after the 4-byte
        # encapsulation header): the peer stays light, so that it does not become the bottleneck
        # both the node's and the echo's latencies would share
        def stamp_of(raw: bytes) -> int:
            sec, nsec = _STAMP.unpack_from(raw, 4)
            return sec * 10**9 + nsec

        def on_echo(raw):
            t = echo_sent.pop(stamp_of(raw), None)
            if t is not None:
                echo_lat.append(time.perf_counter() - t)

        def on_diag(msg):
            for st in msg.status:
                if st.name.startswith("hyperkin"):
                    node_diag["values"] = {kv.key: kv.value for kv in st.values}
                    node_diag["count"] += 1
                    for kv in st.values:
                        for key, into in (
                            ("processing_p99_ms", proc_p99),
                            ("processing_p50_ms", proc_p50),
                        ):
                            if kv.key == key:
                                try:
                                    into.append(float(kv.value))
                                except ValueError:
                                    pass

        def on_bounds(raw):
            stamp = stamp_of(raw)
            if stamp < 10**9:  # a primer (below)
                got["primer_b"] += 1
                return
            got["newest"] = max(got["newest"], (stamp - 10**9) // 1000)
            t = sent_at.pop(stamp, None)
            if t is not None:
                lat.append((t, time.perf_counter() - t))
            got["b"] += 1

        def on_fields(raw):
            if stamp_of(raw) < 10**9:
                got["primer_f"] += 1
                return
            got["f"] += 1

        node.create_subscription(
            MotionFieldArray, "/hyperkin/motion_fields", on_fields, 1000, raw=True
        )
        node.create_subscription(
            JerkBoundArray, "/hyperkin/jerk_bounds", on_bounds, 1000, raw=True
        )
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
        if echo is not None:
            node.create_subscription(JointJet, "echo", on_echo, 1000, raw=True)
        pub = node.create_publisher(JointJet, "jet", 1000)
        ex = make_executor("events", context=ctx)
        ex.add_node(node)
        model = KinematicModel.from_urdf(str(bundled_urdf()))
        rng = np.random.default_rng(0)
        from rclpy.serialization import serialize_message

        # pre-serialised inputs, the stamp patched in place (as bench_node's driver)
        sentinel = struct.pack("<Q", 0x0123456789ABCDEF)
        msgs = [
            bytearray(
                serialize_message(
                    joint_jet(
                        model.joint_names,
                        0,
                        rng.uniform(-1, 1, 7),
                        rng.normal(size=(3, 7)),
                        seq=0x0123456789ABCDEF,
                    )
                )
            )
            for _ in range(64)
        ]
        seq_at = msgs[0].find(sentinel)  # seq: 1, 2, ... (the node counts the gaps exactly)
        assert seq_at > 0 and all(m.find(sentinel) == seq_at for m in msgs)
        end = time.monotonic() + 300  # (a cold numba cache: the node compiles its kernels first)
        while time.monotonic() < end and not (
            pub.get_subscription_count() >= (2 if echo else 1)
            and len(node.get_publishers_info_by_topic("/hyperkin/jerk_bounds"))
            and (echo is None or node.get_publishers_info_by_topic(f"/{ns}/echo"))
        ):
            ex.spin_once(timeout_sec=0.05)
            if proc.poll() is not None:
                raise RuntimeError(f"node exited: {proc.stderr.read()}")
            if echo is not None and echo.poll() is not None:
                raise RuntimeError(f"echo exited: {echo.stderr.read()}")
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.01)
        # primer: samples 20 ms apart (stamps before the stream's) until the node answers one, so
        # that the stream starts at a node that is processing and has a seq to count gaps from (a
        # node starved at start-up loses the stream's first samples before it has seen any seq:
        # uncountable); then the node's counters are read once they settle, and the stream's
        # figures are the final counters minus these
        primers, end = 0, time.monotonic() + 60
        while time.monotonic() < end and not (got["primer_b"] and got["primer_f"]):
            m = msgs[primers % len(msgs)]
            _STAMP.pack_into(m, 4, *divmod(5 * 10**8 + primers * 10**6, 10**9))
            struct.pack_into("<Q", m, seq_at, primers + 1)
            pub.publish(bytes(m))
            primers += 1
            t_next = time.monotonic() + 0.02
            while time.monotonic() < t_next:
                ex.spin_once(timeout_sec=0.005)
        if not got["primer_b"]:
            raise RuntimeError("the node answered no primer sample in 60 s")
        base, n_diag, end = None, node_diag["count"], time.monotonic() + 30
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
            v = node_diag["values"]
            if (
                node_diag["count"] >= n_diag + 2
                and _int(v, "published") == got["primer_b"] == got["primer_f"]
                and _int(v, "accepted") is not None
            ):
                base = {
                    k: _int(v, k)
                    for k in (
                        "published",
                        "accepted",
                        "rejected",
                        "inputs_lost",
                        "inputs_lost.joint_jet_seq",
                        "inputs_lost_by_middleware",
                    )
                }
                break
        if base is None:
            raise RuntimeError(
                f"the node's counters did not settle after the primer: {node_diag['values']}"
            )
        period = 1.0 / rate
        windows = []
        t0 = time.perf_counter()
        next_t = t0
        i = 0
        win_start, win_lat_from, win_echo_from, win_proc_from = t0, 0, 0, 0
        skipped = 0  # schedule slots the driver skipped after a stall of its own (never sent)
        win_late, win_burst = 0.0, 0  # the driver's own stalls in this window: max lateness, burst
        ticks = _cpu_ticks()
        total = warmup + seconds
        while True:
            now = time.perf_counter()
            if now - t0 >= total:
                break
            if now >= next_t:
                win_late = max(win_late, now - next_t)
            burst = 0
            late_slots = int((now - next_t) / period) + 1 if now >= next_t else 0
            if late_slots > max_burst:  # skip the oldest slots: send at most max_burst now
                skipped += late_slots - max_burst
                next_t += (late_slots - max_burst) * period
            while now >= next_t:  # catch up if the loop was late (keeps the average rate)
                m = msgs[i % len(msgs)]
                stamp = 10**9 + i * 1000
                _STAMP.pack_into(m, 4, *divmod(stamp, 10**9))
                struct.pack_into("<Q", m, seq_at, primers + i + 1)
                burst += 1
                sent_at[stamp] = time.perf_counter()
                if echo is not None:
                    echo_sent[stamp] = sent_at[stamp]
                pub.publish(bytes(m))
                i += 1
                next_t += period
            win_burst = max(win_burst, burst)
            ex.spin_once(timeout_sec=max(0.0, min(period, next_t - time.perf_counter())))
            if now - win_start >= window:
                in_window = [x[1] for x in lat[win_lat_from:]]
                win_lat_from = len(lat)
                e_window, win_echo_from = echo_lat[win_echo_from:], len(echo_lat)
                pp, pp50, win_proc_from = (
                    proc_p99[win_proc_from:],
                    proc_p50[win_proc_from:],
                    len(proc_p99),
                )
                t_now = _cpu_ticks()
                dt = max(t_now[2] - ticks[2], 1)
                w = {
                    "t": round(now - t0, 2),
                    "rss_kb": _rss_kb(proc.pid),
                    "sent": i,
                    "received": got["b"],
                    "backlog": i - got["b"],
                    "in_flight": i - 1 - got["newest"],
                    "p50_ms": _p(in_window, 50),
                    "p99_ms": _p(in_window, 99),
                    "cpu_busy": (t_now[0] - ticks[0]) / dt,
                    "cpu_steal": (t_now[1] - ticks[1]) / dt,
                    "node_processing_p99_ms": max(pp) if pp else None,
                    "node_processing_p50_ms": float(np.median(pp50)) if pp50 else None,
                    "driver_late_max_ms": win_late * 1e3,
                    "driver_burst_max": win_burst,
                    # the node's counters as of its last /diagnostics (up to a period old)
                    "node_published": _int(node_diag["values"], "published"),
                    "node_inputs_lost": _int(node_diag["values"], "inputs_lost"),
                    "warmup": now - t0 < warmup + 1e-9,
                }
                ticks, win_late, win_burst = t_now, 0.0, 0
                if echo is not None:
                    w.update(echo_p50_ms=_p(e_window, 50), echo_p99_ms=_p(e_window, 99))
                    w["above_floor_p99_ms"] = (
                        w["p99_ms"] - w["echo_p99_ms"]
                        if w["p99_ms"] is not None and w["echo_p99_ms"] is not None
                        else None
                    )
                windows.append(w)
                win_start = now
                if verbose:
                    extra = (
                        f" | echo p50={w['echo_p50_ms'] or 0:.3f} "
                        f"p99={w['echo_p99_ms'] or 0:.3f} ms"
                        if echo is not None
                        else ""
                    )
                    print(
                        f"t={w['t']:7.1f}s rss={w['rss_kb'] / 1024:7.1f} MB sent={w['sent']} "
                        f"backlog={w['backlog']} p50={w['p50_ms'] or 0:.3f} ms "
                        f"p99={w['p99_ms'] or 0:.3f} ms"
                        f"{extra} | node processing "
                        f"p99={w['node_processing_p99_ms'] or 0:.3f} ms | "
                        f"cpu {100 * w['cpu_busy']:.0f}% steal {100 * w['cpu_steal']:.1f}% | "
                        f"driver late "
                        f"{w['driver_late_max_ms']:.1f} ms (burst {w['driver_burst_max']})",
                        flush=True,
                    )
        # drain: until every output arrived, or nothing moves any more (the node's published and
        # received counts, this peer's counts) for two of the node's /diagnostics periods
        t_drain = time.monotonic()
        state, changed_at, diag_at_change = None, t_drain, node_diag["count"]
        while time.monotonic() - t_drain < drain and (got["b"] < i or got["f"] < i):
            ex.spin_once(timeout_sec=0.01)
            v = node_diag["values"]
            now_state = (
                got["b"],
                got["f"],
                v.get("published"),
                v.get("accepted"),
                v.get("inputs_lost"),
            )
            if now_state != state:
                state, changed_at, diag_at_change = now_state, time.monotonic(), node_diag["count"]
            elif node_diag["count"] >= diag_at_change + 2 and time.monotonic() - changed_at > 1.0:
                break
        drain_s = time.monotonic() - t_drain
        if got["b"] >= i and got["f"] >= i:  # the node's final counters: one more /diagnostics
            n0, end = node_diag["count"], time.monotonic() + 5
            while time.monotonic() < end and node_diag["count"] < n0 + 2:
                ex.spin_once(timeout_sec=0.05)
        steady = [w for w in windows if not w["warmup"]] or windows
        ts = np.array([w["t"] for w in steady]) / 60.0
        rss = np.array([w["rss_kb"] for w in steady], float)
        slope = float(np.polyfit(ts, rss, 1)[0]) if len(steady) >= 2 else 0.0
        backlog = [w["backlog"] for w in steady]
        p99 = [w["p99_ms"] for w in steady if w["p99_ms"] is not None]
        result = {
            "seconds": seconds,
            "rate_hz": rate,
            "sent": i,
            "received_fields": got["f"],
            "received_bounds": got["b"],
            "lost": i - min(got["f"], got["b"]),
            "rss_start_kb": int(rss[0]),
            "rss_end_kb": int(rss[-1]),
            "rss_slope_kb_per_min": slope,
            "backlog_first": backlog[0],
            "backlog_max": max(backlog),
            "backlog_last": backlog[-1],
            "in_flight_first": steady[0]["in_flight"],
            "in_flight_last": steady[-1]["in_flight"],
            "in_flight_max": max(w["in_flight"] for w in steady),
            "driver_skipped": skipped,
            "p99_first_ms": p99[0] if p99 else None,
            "p99_last_ms": p99[-1] if p99 else None,
            "p99_drift_ms": (p99[-1] - p99[0]) if p99 else None,
            # creep shows as a slope; the window-to-window spread is the noise to read it against
            "p99_slope_ms_per_min": (
                float(
                    np.polyfit([w["t"] / 60.0 for w in steady if w["p99_ms"] is not None], p99, 1)[
                        0
                    ]
                )
                if len(p99) >= 2
                else None
            ),
            "p99_min_ms": min(p99) if p99 else None,
            "p99_max_ms": max(p99) if p99 else None,
            "p50_ms": float(
                np.median([w["p50_ms"] for w in steady if w["p50_ms"] is not None] or [0])
            ),
            "windows": windows,
            "node_alive": proc.poll() is None,
            "drain_s": round(drain_s, 2),
            "driver_late_max_ms": max(w["driver_late_max_ms"] for w in windows)
            if windows
            else None,
            "driver_burst_max": max(w["driver_burst_max"] for w in windows) if windows else None,
        }
        # the stream's counters: the node's final ones minus those after the primer
        v = {k: (_int(node_diag["values"], k), b) for k, b in base.items()}
        if all(x is not None for x, _ in v.values()):
            d = {k: x - b for k, (x, b) in v.items()}
            # every stream sample the node took from its queue
            received = d["accepted"] + d["rejected"]
            result.update(
                node_counters=True,
                primers=primers,
                node_published=d["published"],
                node_accepted=d["accepted"],
                node_rejected=d["rejected"],
                node_inputs_lost=d["inputs_lost"],
                node_inputs_lost_seq=d["inputs_lost.joint_jet_seq"],
                node_inputs_lost_by_middleware=d["inputs_lost_by_middleware"],
                node_largest_batch=_int(node_diag["values"], "largest_batch"),
                lost_before_node=i - received,
                lost_in_node=received - d["published"],
                lost_after_node=d["published"] - min(got["f"], got["b"]),
                in_flight_after_drain=i - 1 - got["newest"],
            )
        else:
            result["node_counters"] = False
        proc_w = [
            w["node_processing_p99_ms"] for w in steady if w["node_processing_p99_ms"] is not None
        ]
        if proc_w:
            result.update(
                node_processing_p99_first_ms=proc_w[0],
                node_processing_p99_last_ms=proc_w[-1],
                node_processing_p99_max_ms=max(proc_w),
            )
        proc_w = [
            w["node_processing_p50_ms"] for w in steady if w["node_processing_p50_ms"] is not None
        ]
        if proc_w:
            result.update(
                node_processing_p50_first_ms=proc_w[0], node_processing_p50_last_ms=proc_w[-1]
            )
        if echo is not None:
            above = [
                w["above_floor_p99_ms"] for w in steady if w.get("above_floor_p99_ms") is not None
            ]
            ep99 = [w["echo_p99_ms"] for w in steady if w.get("echo_p99_ms") is not None]
            if above:
                result.update(
                    above_floor_p99_first_ms=above[0],
                    above_floor_p99_last_ms=above[-1],
                    above_floor_p99_drift_ms=above[-1] - above[0],
                    above_floor_p99_median_ms=float(np.median(above)),
                    echo_p99_first_ms=ep99[0],
                    echo_p99_last_ms=ep99[-1],
                    echo_p99_max_ms=max(ep99),
                )
            # how much of the node's p99 swing the machine (the echo, same instants) shares
            pair = [
                (w["p99_ms"], w["echo_p99_ms"])
                for w in steady
                if w.get("echo_p99_ms") is not None and w["p99_ms"] is not None
            ]
            if len(pair) >= 3:
                x = np.log(np.array(pair))
                result["p99_log_correlation_node_echo"] = float(
                    np.corrcoef(x[:, 0], x[:, 1])[0, 1]
                )
    finally:
        for child in (proc, echo):
            if child is not None:
                stop_process(child)
        if node is not None:
            node.destroy_node()
        if ctx is not None:
            rclpy.try_shutdown(context=ctx)
        shutil.rmtree(tmp, ignore_errors=True)
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--minutes", type=float, default=None, help="soak length in minutes (default: --seconds)"
    )
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=1000.0, help="JointJet rate in Hz")
    ap.add_argument(
        "--window",
        type=float,
        default=None,
        help="report window in s (default 5 s, 60 s for --minutes)",
    )
    ap.add_argument("--max-slope", type=float, default=1024.0, help="allowed RSS slope in kB/min")
    ap.add_argument("--json", default=None, help="write the result as JSON here")
    ap.add_argument(
        "--no-floor",
        dest="floor",
        action="store_false",
        help="no echo node alongside (the latency floor of the machine per window)",
    )
    ap.add_argument(
        "--max-burst",
        type=int,
        default=50,
        help="after a stall of its own the driver sends at most this many samples at once",
    )
    args = ap.parse_args(argv)
    seconds = args.minutes * 60 if args.minutes else args.seconds
    window = args.window or (60.0 if args.minutes and args.minutes >= 2 else 5.0)
    r = run_soak(seconds, args.rate, window, floor=args.floor, max_burst=args.max_burst)
    summary = {k: v for k, v in r.items() if k != "windows"}
    print(json.dumps(summary, indent=1))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(r, fh, indent=1)
    ok = (
        r["lost"] == 0
        and r["rss_slope_kb_per_min"] < args.max_slope
        and r["node_alive"]
        and r["in_flight_last"] <= max(r["in_flight_first"], 0) + 200
    )
    print("soak: " + ("OK" if ok else "FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
