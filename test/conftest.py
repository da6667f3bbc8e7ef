"""Fixtures shared by the ROS tests."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def context():
    """An rclpy context of its own per test module (initialised here, shut down after)."""
    import rclpy

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def twin_nodes(context, namespace: str, params=()):
    """Two in-process HyperkinNodes in namespaces ``<namespace>0`` and ``<namespace>1`` on the
    same parameters — the bundled model, markers off, inputs on unused topics (the tests call
    the callbacks with CDR bytes), diagnostics hourly, then ``params`` (rclpy Parameters) — the
    first with the steady steps on, the second with them off (``use_steady_reader``), each
    publishing ("bounds" | "fields", CDR bytes) into a list instead of DDS: ((fast, general),
    (got_fast, got_general)).  The caller destroys them."""
    from rclpy.parameter import Parameter

    from hyperkin_ros.node import HyperkinNode

    base = [
        Parameter("use_bundled_model", value=True),
        Parameter("publish_markers", value=False),
        Parameter("joint_jet_topic", value="unused_in"),
        Parameter("joint_states_topic", value="unused_js"),
        Parameter("diagnostics_period", value=3600.0),
    ]
    nodes, sinks = [], []
    for k, fast in enumerate((True, False)):
        node = HyperkinNode(
            context=context, namespace=f"{namespace}{k}", parameter_overrides=base + list(params)
        )
        node.use_steady_reader = fast
        sink = []
        node.pub_bounds.publish = lambda b, s=sink: s.append(("bounds", b))
        node.pub_fields.publish = lambda b, s=sink: s.append(("fields", b))
        nodes.append(node)
        sinks.append(sink)
    return tuple(nodes), tuple(sinks)
