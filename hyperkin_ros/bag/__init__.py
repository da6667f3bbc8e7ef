"""Recorded robot runs: motion fields and jerk bounds from ROS 2 bags, without a ROS install.

Reads ``sensor_msgs/msg/JointState`` or ``hyperkin_msgs/msg/JointJet`` from a
rosbag2 bag (MCAP or sqlite3 storage) or bare MCAP files (truncated ones up to the
damage), estimates the missing joint derivatives
(offline centred fit by default, or the node's causal estimator), evaluates the
per-link outputs in chunks (memory stays bounded however long the bag is) and writes

* a rosbag2 bag (MCAP by default) with ``MotionFieldArray`` and
  ``JerkBoundArray`` topics, stamped like the input (header stamp copied,
  bag time = the input message's bag time);
* optionally a CSV (one row per sample and link) and a PNG plot;
* a summary (:class:`AnalysisSummary`, printed by the CLI).

The steps, one module each: :mod:`.reading` (open a bag, find the joint
topic, iterate messages; :mod:`.mcap_reader` reads whole MCAP chunks, :mod:`.mcap_files`
bare, split and damaged MCAP files),
:mod:`.decoding` (CDR -> arrays), :mod:`.estimation` (screening and
derivatives), :mod:`.compute` (the per-link outputs), :mod:`.encoding`
(outputs -> CDR), :mod:`.writing` (the output bag; :mod:`.mcap_writer`),
:mod:`.summary` and :mod:`.report` (table, CSV, plot), :mod:`.options`,
:mod:`.steps` (the steps built once), :mod:`.analyze` (the orchestration),
:mod:`.replay`, :mod:`.check` (check-trajectory) and :mod:`.cli` (the
command-line verbs).  Nothing here imports rclpy except replay.
"""

from .analyze import analyze_bag
from .options import AnalyzeOptions
from .steps import Analysis
from .decoding import (
    STATUS_REASON,
    Decoder,
    JointChunk,
    make_layout,
    parse_layout,
    read_joint_samples,
)
from .encoding import DBL_MAX
from .msgtypes import (
    BOUNDS_TOPIC,
    BOUNDS_TYPE,
    FIELDS_TOPIC,
    FIELDS_TYPE,
    JOINT_JET,
    JOINT_STATE,
    JOINT_TYPES,
    encode_joint_jet,
    encode_joint_state,
    msg_dir,
    typestore,
)
from .reading import iter_raw, joint_connection, message_batches, open_reader
from .summary import REASON_TEXT, AnalysisSummary, LinkStats, limits_vector

__all__ = [
    "JOINT_STATE",
    "JOINT_JET",
    "JOINT_TYPES",
    "FIELDS_TOPIC",
    "BOUNDS_TOPIC",
    "FIELDS_TYPE",
    "BOUNDS_TYPE",
    "typestore",
    "msg_dir",
    "open_reader",
    "joint_connection",
    "iter_raw",
    "message_batches",
    "read_joint_samples",
    "analyze_bag",
    "Analysis",
    "AnalysisSummary",
    "AnalyzeOptions",
    "LinkStats",
    "JointChunk",
    "Decoder",
    "make_layout",
    "parse_layout",
    "encode_joint_jet",
    "encode_joint_state",
    "limits_vector",
    "REASON_TEXT",
    "STATUS_REASON",
    "DBL_MAX",
]
