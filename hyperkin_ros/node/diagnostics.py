"""The node's /diagnostics status: counters, rates, latency, losses, and a truthful level.

Level and message, first match wins (each period is the time since the last status):

* ERROR — no robot model; a peer DDS does not connect (incompatible QoS, the policy named);
  every sample of the period rejected (the commonest reason and its detail in words);
* WARN — links over their jerk limit; samples lost (or suspected lost) in the period; more
  than ``diagnostics.warn_reject_ratio`` of the period's samples rejected; input stopped for
  more than ``diagnostics.stale_timeout`` after having arrived; no input yet;
* OK — outputs flow.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from .handler import REASONS

__all__ = ["diagnostics_status", "PeriodCounters", "robot_name"]


class PeriodCounters:
    """What changed since the last status: inputs, outputs and rejections per reason."""

    def __init__(self):
        self.start = time.monotonic()
        self.rejected = Counter()
        self.published = 0
        self.lost_reported = 0
        self.last_input = None  # monotonic time of the last input sample


def robot_name(model) -> str:
    """The robot's name from its URDF (``<robot name=...>``), else the root link's name."""
    urdf = getattr(model, "urdf", None)
    name = getattr(getattr(urdf, "robot", None), "name", None)
    return str(name) if name else model.root


def _level_and_message(
    node, period, inputs, rejected, published, new_loss, lost_total, suspected, over, now
):
    from diagnostic_msgs.msg import DiagnosticStatus as S

    h, p = node.handler, node._cache
    if h.model is None:
        return S.ERROR, "no robot model: " + node.model_wait_reason()
    if node.qos_incompatible:
        topic, policy = next(iter(node.qos_incompatible.items()))
        return S.ERROR, f"incompatible QoS on {topic}: {policy} (DDS does not connect that peer)"
    real = {k: v for k, v in rejected.items() if k != "estimator_warmup"}
    if inputs and not published and real:
        reason, count = max(real.items(), key=lambda kv: kv[1])
        detail = node.last_rejection.get(reason, REASONS.get(reason, ""))
        return S.ERROR, f"all {inputs} samples rejected: {reason} ({detail})"
    if over:
        return S.WARN, f"links over their jerk limit: {', '.join(over)}"
    if new_loss > 0:
        return S.WARN, (
            f"{new_loss} input samples lost (or suspected lost) in the last period; "
            f"{lost_total} lost, "
            f"{suspected} suspected in total"
        )
    n_rej = sum(real.values())
    if inputs and n_rej > p["diagnostics.warn_reject_ratio"] * inputs:
        reason = max(real.items(), key=lambda kv: kv[1])[0]
        return (
            S.WARN,
            f"{n_rej} of {inputs} samples rejected in the last period, most for {reason}",
        )
    if period.last_input is None:
        topics = node.input_topics()
        return S.WARN, (
            "no input yet on " + " or ".join(topics)
        ) if topics else "no input topic (joint_jet_topic and joint_states_topic are both empty)"
    idle = now - period.last_input
    if idle > p["diagnostics.stale_timeout"]:
        return S.WARN, f"no input for {idle:.1f} s (stream stopped?)"
    return (
        S.OK,
        f"ok: {published} outputs in the last period "
        f"({sum(h.rejected.values())} samples rejected in total)",
    )


def diagnostics_status(node):
    """A DiagnosticArray for the period since the last call (starts a new period)."""
    from ..messages import diagnostic_array

    now = time.monotonic()
    period = node.period
    dt = max(now - period.start, 1e-9)
    h = node.handler
    inputs = node.inputs_in_period
    rejected = h.rejected - period.rejected
    published = node.published - period.published
    times = np.array(node.proc_times) * 1e3
    node.proc_times.clear()
    p50, p99 = np.percentile(times, [50, 99]) if times.size else (0.0, 0.0)
    over, node.last_over = node.last_over, []
    values = {
        "input_rate_hz": f"{inputs / dt:.1f}",
        "processing_p50_ms": f"{p50:.3f}",
        "processing_p99_ms": f"{p99:.3f}",
        "accepted": h.accepted,
        "published": node.published,
        "markers_published": node.markers_published,
        "steady_reader_samples": node.steady_samples,
        "rejected": sum(h.rejected.values()),
    }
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
    values["time_jumps"] = h.time_jumps
    suspected = sum(h.suspected_lost.values())
    new_loss = lost_total + suspected - period.lost_reported
    values["largest_batch"] = max(node.batches) if node.batches else 0
    values["unknown_joints"] = ",".join(
        f"{k}:{v}" for k, v in sorted(h.unknown_joints.items())[:20]
    )
    values["model"] = h.model_source
    values["models_refused"] = node.models_refused
    values["model_refused_reason"] = node.model_refusal
    values["order"] = h.config.order
    values["estimator_resets"] = h.estimator_resets
    values["estimator_held"] = h.held  # JointStates waiting for estimator.delay of later data
    values["estimator_flushed"] = h.flushed  # held ones answered one-sided (pause, change, jump)
    values["qos_incompatible"] = ",".join(f"{t}:{pol}" for t, pol in node.qos_incompatible.items())
    level, message = _level_and_message(
        node, period, inputs, rejected, published, new_loss, lost_total, suspected, over, now
    )
    last_input = period.last_input
    node.period = nxt = PeriodCounters()
    nxt.start, nxt.rejected, nxt.published = now, Counter(h.rejected), node.published
    nxt.lost_reported, nxt.last_input = lost_total + suspected, last_input
    node.inputs_in_period = 0
    level = int.from_bytes(level, "little") if isinstance(level, bytes) else int(level)
    hardware = robot_name(h.model) if h.model is not None else "none"
    return diagnostic_array(
        node.get_clock().now().to_msg(),
        f"{node.get_name()}: motion fields",
        hardware,
        level,
        message,
        values,
    )
