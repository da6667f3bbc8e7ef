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
