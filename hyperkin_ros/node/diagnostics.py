"""The node's /diagnostics status: counters, rates, latency, losses, and a level with a reason."""

from __future__ import annotations

import time

import numpy as np

from .handler import REASONS

__all__ = ["diagnostics_status"]


def diagnostics_status(node):
    """A DiagnosticArray for the period since the last call (resets the period's counters)."""
    from diagnostic_msgs.msg import DiagnosticStatus

    from ..messages import diagnostic_array

    now = time.monotonic()
    dt = max(now - getattr(node, "_period_start", now - 1.0), 1e-9)
    node._period_start = now
    rate = node.inputs_in_period / dt
    node.inputs_in_period = 0
    times = np.array(node.proc_times) * 1e3
    node.proc_times.clear()
    p50, p99 = (np.percentile(times, [50, 99]) if times.size else (0.0, 0.0))
    h = node.handler
    over, node.last_over = node.last_over, []
    values = {"input_rate_hz": f"{rate:.1f}", "processing_p50_ms": f"{p50:.3f}",
              "processing_p99_ms": f"{p99:.3f}", "accepted": h.accepted, "published": node.published,
              "markers_published": node.markers_published, "steady_reader_samples": node.steady_samples, "rejected": sum(h.rejected.values())}
    for reason in REASONS:
        values[f"rejected.{reason}"] = h.rejected.get(reason, 0)
    values["links_over_limit"] = ",".join(over)
    middleware = sum(node.lost.values())
    values["inputs_lost_by_middleware"] = middleware
    # losses before the node saw a sample: exact from JointJet.seq gaps; estimated from stamp gaps
    lost_total = middleware + h.lost_seq
    values["inputs_lost"] = lost_total
    values["inputs_lost.joint_jet_seq"] = h.lost_seq
    values["inputs_suspected_lost.joint_jet"] = h.suspected_lost.get("joint_jet", 0)
    values["inputs_suspected_lost.joint_states"] = h.suspected_lost.get("joint_states", 0)
    values["seq_restarts"] = h.seq_restarts
    values["stream_gaps"] = h.stream_gaps
    suspected = sum(h.suspected_lost.values())
    new_loss = lost_total + suspected - getattr(node, "_lost_reported", 0)
    node._lost_reported = lost_total + suspected
    values["largest_batch"] = max(node.batches) if node.batches else 0
    values["unknown_joints"] = ",".join(f"{k}:{v}" for k, v in sorted(h.unknown_joints.items())[:20])
    values["model"] = h.model_source
    values["models_refused"] = node.models_refused
    values["order"] = h.config.order
    values["estimator_resets"] = h.estimator_resets
    bad = sum(v for k, v in h.rejected.items() if k != "estimator_warmup")
    if h.model is None:
        level, message = DiagnosticStatus.WARN, "no robot model yet"
    elif over:
        level, message = DiagnosticStatus.WARN, f"links over their jerk limit: {', '.join(over)}"
    elif new_loss > 0:
        level, message = DiagnosticStatus.WARN, (f"{new_loss} input samples lost (or suspected lost) in the "
                                                 f"last period; {lost_total} lost, {suspected} suspected in total")
    else:
        level, message = DiagnosticStatus.OK, f"ok ({bad} samples rejected in total)"
    level = int.from_bytes(level, "little") if isinstance(level, bytes) else int(level)
    return diagnostic_array(node.get_clock().now().to_msg(), "hyperkin: motion fields", h.model_source, level,
                            message, values)
