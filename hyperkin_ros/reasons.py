"""Why a joint sample is not turned into outputs: the one table of reasons, for the node's
rejections (:mod:`hyperkin_ros.node`), the bag analysis' skipped samples
(:mod:`hyperkin_ros.bag`) and the docs.  Plain Python, no dependencies."""

__all__ = ["MAX_JOINT_NAMES", "REASONS", "BAG_REASONS"]

MAX_JOINT_NAMES = 10_000
"""Messages with more names than this are rejected outright (bounded work per message)."""


REASONS = {
    "empty": "message has no joint names",
    "no_model": "no robot model loaded yet (waiting for robot_description_topic)",
    "too_many_joints": f"more than {MAX_JOINT_NAMES} joint names",
    "length_mismatch": "array lengths do not match the joint names",
    "missing_derivatives": "the JointJet carries fewer derivatives than the configured order",
    "non_finite": "NaN or infinite value in the input",
    "missing_joint": "a model joint is missing from the message",
    "stale_joint": "a model joint's latest JointState is older than joint_states.max_age",
    "duplicate_joint": "a joint name appears more than once",
    "bad_stamp": "header stamp is invalid (nanosec >= 1e9)",
    "stamp_backwards": "header stamp goes backwards (or does not increase, for JointState)",
    "estimator_warmup": "JointState estimator window not filled yet (not an error)",
    "non_finite_output": "the fields or bounds overflowed (inputs too large)",
    "compute_error": "the kinematics or bounds computation raised",
    "malformed": "the message bytes are not a valid JointJet (CDR)",
}
"""Every reason the node can reject a sample for, with its meaning."""

BAG_REASONS = {
    **REASONS,
    "segment_too_short": "too few samples between stamp gaps for the centred fit",
}
"""The reasons of :data:`REASONS` and the bag analysis' own (the offline centred fit)."""
