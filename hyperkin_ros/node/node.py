"""The ``hyperkin`` node: rclpy plumbing around :class:`~hyperkin_ros.node.handler.InputHandler`.

Subscriptions (JointJet raw, JointState raw, robot_description), parameters (declared and
validated by :mod:`hyperkin_ros.node.params`), publishers of the two outputs (CDR bytes from
:mod:`hyperkin_ros.node.outputs`), the lazy ~/markers and /diagnostics
(:mod:`hyperkin_ros.node.diagnostics`).  Every sample's outputs come from the one pipeline.

(Longer than the ~500-line guide: it is the one class that owns the node's state — endpoints,
parameter callbacks, the steady JointJet and JointState paths, markers — and splitting it would
scatter that state over several objects that all need the node.)
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from dataclasses import replace

import numpy as np
import rclpy  # noqa: F401  (the node needs an rclpy install)
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..geometry import mesh_limits
from ..kinematics import KinematicModel
from . import params as P
from ..resources import bundled_urdf
from .diagnostics import PeriodCounters, robot_name, diagnostics_status
from .handler import HandlerConfig, InputHandler, Output, Rejection
from .jet_input import JointJetDecoder, JointStateDecoder, SteadyJetReader
from .outputs import OutputWriter

__all__ = ["HyperkinNode"]

_RUN_TIME_CONFIG = {  # run-time parameter -> HandlerConfig field (besides links and limits)
    "jerk_limit": "jerk_limit",
    "limit_confidence": "limit_confidence",
    "estimator.window": "estimator_window",
    "estimator.degree": "estimator_degree",
    "estimator.timeout": "estimator_timeout",
    "estimator.use_velocity": "estimator_use_velocity",
    "estimator.delay": "estimator_delay",
    "estimator.time_base": "estimator_time_base",
}

_CACHED = (
    "publish_markers",
    "marker_max_rate",
    "marker_time_scale",
    "warn_throttle",
    "diagnostics.warn_reject_ratio",
    "diagnostics.stale_timeout",
)


def _qos(reliability: str, depth: int) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(depth),
        reliability=ReliabilityPolicy.RELIABLE
        if reliability == "reliable"
        else ReliabilityPolicy.BEST_EFFORT,
    )


def _missing_mesh(message) -> str:
    """``link (uri)`` from a missing-mesh warning of :func:`hyperkin_ros.geometry.link_shapes`."""
    import re

    m = re.match(r"link '([^']*)' \S+ \(mesh\): file '([^']*)'", str(message))
    return f"{m.group(1)} ({m.group(2)})" if m else str(message)


class HyperkinNode(Node):
    """The ``hyperkin`` node (see the package docstring and config/hyperkin.yaml)."""

    def __init__(self, node_name: str = "hyperkin", **kwargs):
        super().__init__(node_name, **kwargs)
        P.declare(self)
        P.declare_links(self)
        p = self._p
        self._warn_last: dict[str, float] = {}
        self.proc_times = deque(maxlen=20_000)
        self.inputs_in_period = 0
        self.published = 0
        self.models_refused = 0
        self.markers_published = 0
        self.batches = Counter()  # how many callbacks processed k samples at once
        self.last_over: list[str] = []
        # jerk_limits.<link> names given at start-up (-p, --params-file; set by main.py): a
        # model without such a link is named in a WARN when it loads
        self.requested_link_limits: set[str] = set()
        self._writer: OutputWriter | None = None
        self._markers = None
        self._last_marker = -math.inf
        self._decoder = JointJetDecoder()
        self._state_decoder = JointStateDecoder()
        self._reader: SteadyJetReader | None = None
        self._state_step = None  # node.steady_states.SteadyStateStep of the JointState layout
        self.use_steady_reader = (
            True  # False: every JointJet through the handler's general checks (A/B tests)
        )
        self.steady_samples = 0  # JointJets read by the steady-stream reader
        self.steady_state_samples = 0  # JointStates read by the steady JointState step
        self.fused_state_samples = 0  # ... of them in its one compiled call (steady estimator)
        self._jet_sub = None
        # a batch is published as a burst: keep it within the output history
        self._max_batch = max(1, min(p("max_batch"), p("qos.output_depth")))
        cfg = HandlerConfig(
            order=p("order"),
            links=tuple(p("links")),
            jerk_limit=p("jerk_limit"),
            jerk_limits={},
            estimator_window=p("estimator.window"),
            estimator_degree=p("estimator.degree"),
            estimator_timeout=p("estimator.timeout"),
            estimator_use_velocity=p("estimator.use_velocity"),
            estimator_delay=p("estimator.delay"),
            estimator_time_base=p("estimator.time_base"),
            limit_confidence=p("limit_confidence"),
            capsule_radius=p("bounds.capsule_radius"),
            point_radius=p("bounds.point_radius"),
            frame_prefix=p("frame_prefix"),
            time_jump_reset=p("time_jump_reset"),
            joint_states_max_age=p("joint_states.max_age"),
        )
        self.qos_incompatible: dict[str, str] = {}  # topic -> the QoS policy that does not match
        self.period = PeriodCounters()  # what /diagnostics reports per period
        self.last_rejection: dict[str, str] = {}  # reason -> detail of its last rejection
        self._time_jumps_logged = 0
        self.handler = InputHandler(None, cfg)  # validates cfg (ValueError → refuse to start)
        self._diag_period = p("diagnostics_period")
        self._diag_last, self._diag_late = -math.inf, time.monotonic() + 1.5 * self._diag_period
        self._description_topic = ""  # resolved name of the robot_description topic followed
        self._description_wait = None  # the fallback timer while waiting for it
        self._last_description = None  # the last URDF string taken from the topic
        self.model_refusal = ""  # why the last model offered on the topic was refused
        self._start_model_source()
        self._cache = {k: self._p(k) for k in _CACHED}  # read per sample: no get_parameter() then
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.create_timer(self._diag_period, self._on_diagnostics_timer)
        self._flush_timer = None
        self._start_flush_timer()
        if p(
            "use_sim_time"
        ):  # /clock going back (a bag loop, a simulation reset) is a time jump too
            from rclpy.clock import JumpThreshold
            from rclpy.duration import Duration

            self._jump_handle = self.get_clock().create_jump_callback(
                JumpThreshold(
                    min_forward=None,
                    min_backward=Duration(seconds=-p("time_jump_reset")),
                    on_clock_change=True,
                ),
                post_callback=self._on_clock_jump,
            )

    def _start_model_source(self) -> None:
        """The model source rule: the robot_description parameter, else urdf_path, else the
        bundled iiwa when use_bundled_model, else follow robot_description_topic (the bundled
        iiwa with a WARN after robot_description_timeout s without a description)."""
        p = self._p
        desc, path, topic = p("robot_description"), p("urdf_path"), p("robot_description_topic")
        follow = ""
        if desc.strip():
            self._load_model(desc, "robot_description parameter")
        elif path.strip():
            self._load_model(path, f"urdf_path {path}")
        elif p("use_bundled_model"):
            self._load_model(str(bundled_urdf()), "bundled iiwa7")
        elif topic.strip():
            follow = topic
        else:
            self.get_logger().warn(
                "no robot model: robot_description, urdf_path and robot_description_topic are "
                "empty and use_bundled_model is false; every sample is rejected (no_model)"
            )
        self._create_endpoints(follow)
        timeout = p("robot_description_timeout")
        if follow and timeout > 0:
            from rclpy.clock import Clock, ClockType

            steady = Clock(clock_type=ClockType.STEADY_TIME)  # (use_sim_time: /clock may be off)
            self._description_wait = self.create_timer(
                timeout, self._on_description_timeout, clock=steady
            )

    def _on_description_timeout(self) -> None:
        """No robot_description within robot_description_timeout: the bundled iiwa, said loudly."""
        self.destroy_timer(self._description_wait)
        self._description_wait = None
        if self.handler.model is not None:
            return
        timeout = self._p("robot_description_timeout")
        label = f"bundled iiwa7 (fallback: no robot_description within {timeout:g} s)"
        self.get_logger().warn(
            f"no robot_description on {self._description_topic} within {timeout:g} s "
            "(robot_description_timeout): using the bundled iiwa7 model instead; a description "
            "published later replaces it (use_bundled_model: true to ask for it, "
            "robot_description_timeout: 0 to wait forever)"
        )
        try:
            self._load_model(str(bundled_urdf()), label)
        except Exception as exc:  # (the bundled file is missing from the install)
            self.model_refusal = f"the bundled model could not be loaded: {exc}"
            self.get_logger().error(self.model_refusal)

    def _create_endpoints(self, description_topic: str) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from hyperkin_msgs.msg import JerkBoundArray, JointJet, MotionFieldArray
        from sensor_msgs.msg import JointState
        from std_msgs.msg import String
        from visualization_msgs.msg import MarkerArray

        from rclpy.qos_overriding_options import QoSOverridingOptions

        p = self._p
        overridable = (
            QoSOverridingOptions.with_default_policies()
        )  # qos_overrides.<topic>.<pub|sub>.*
        out_qos = _qos(p("qos.output_reliability"), p("qos.output_depth"))
        self.pub_fields = self._publisher(
            MotionFieldArray, "~/motion_fields", out_qos, overridable
        )
        self.pub_bounds = self._publisher(JerkBoundArray, "~/jerk_bounds", out_qos, overridable)
        self.pub_markers = self._publisher(MarkerArray, "~/markers", out_qos, overridable)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.subs = []
        self.lost = (
            Counter()
        )  # samples the middleware dropped before we saw them (message_lost events)
        # JointJet: reliable by default; JointState: best effort (the sensor-data profile, as
        # robot_state_publisher), which connects to reliable and best-effort publishers alike
        inputs = (
            (
                p("joint_jet_topic"),
                JointJet,
                self._on_joint_jet,
                "joint_jet",
                p("qos.input_reliability"),
            ),
            (
                p("joint_states_topic"),
                JointState,
                self._on_joint_state,
                "joint_states",
                "best_effort",
            ),
        )
        for in_topic, mtype, cb, key, reliability in inputs:
            if in_topic:  # JointJet raw: CDR bytes read with numpy, not rclpy's conversion
                self.subs.append(
                    self.create_subscription(
                        mtype,
                        in_topic,
                        cb,
                        _qos(reliability, p("qos.input_depth")),
                        raw=True,  # CDR bytes, read with numpy (jet_input)
                        event_callbacks=self._input_events(key),
                        qos_overriding_options=overridable,
                    )
                )
                if key == "joint_jet":
                    self._jet_sub = self.subs[-1]
        if description_topic:
            latched = QoSProfile(
                history=HistoryPolicy.KEEP_LAST,
                depth=1,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.TRANSIENT_LOCAL,
            )
            self.subs.append(
                self.create_subscription(
                    String, description_topic, self._on_robot_description, latched
                )
            )
            self._description_topic = self.subs[-1].topic_name
            timeout = p("robot_description_timeout")
            self.get_logger().info(
                f"robot model: following {self._description_topic} (std_msgs/String, transient "
                "local); "
                + (
                    f"the bundled iiwa7 if nothing arrives within {timeout:g} s"
                    if timeout > 0
                    else "waiting for it without a fallback (robot_description_timeout 0)"
                )
            )

    # ------------------------------------------------------------------ parameters
    def _p(self, name):
        return self.get_parameter(name).value

    def _publisher(self, mtype, topic, qos, overridable):
        from rclpy.event_handler import PublisherEventCallbacks

        name = self.resolve_topic_name(topic)
        return self.create_publisher(
            mtype,
            topic,
            qos,
            qos_overriding_options=overridable,
            event_callbacks=PublisherEventCallbacks(
                incompatible_qos=lambda info: self._incompatible(name, info)
            ),
        )

    def _input_events(self, key):
        from rclpy.event_handler import SubscriptionEventCallbacks

        def on_lost(info):
            self.lost[key] += int(info.total_count_change)

        return SubscriptionEventCallbacks(
            message_lost=on_lost, incompatible_qos=lambda info: self._incompatible(key, info)
        )

    def _incompatible(self, topic: str, info) -> None:
        """A peer on ``topic`` that DDS will not connect: remembered for /diagnostics (ERROR)."""
        from rclpy.qos import QoSPolicyKind

        try:
            policy = QoSPolicyKind(info.last_policy_kind).name
        except ValueError:
            policy = str(info.last_policy_kind)
        if self.qos_incompatible.get(topic) != policy:
            self.get_logger().error(
                f"incompatible QoS on {topic}: {policy} (a peer that DDS does not connect; "
                f"see qos_overrides.<topic>.*)"
            )
        self.qos_incompatible[topic] = policy

    def _on_clock_jump(self, jump) -> None:
        self.handler.time_jump(f"the ROS clock jumped by {jump.delta.nanoseconds * 1e-9:.3f} s")
        self._log_time_jump()
        self._publish_flushed()

    def _log_time_jump(self) -> None:
        h = self.handler
        if h.time_jumps != self._time_jumps_logged:
            self._time_jumps_logged = h.time_jumps
            self.get_logger().warn(
                f"time jump ({h.last_time_jump}): stream state reset, "
                f"{h.time_jumps} time jump(s) so far"
            )

    def _load_model(self, source: str, label: str, config: HandlerConfig | None = None) -> None:
        """Load a URDF (path or XML) and swap it in; ValueError if refused (old model kept).
        Meshes are read under the ``bounds.max_mesh_*`` caps; meshes that cannot be found are
        replaced by the fallback capsule, and the log says for which links."""
        import warnings

        model = KinematicModel.from_urdf(source)
        if model.dof == 0:
            raise ValueError("the URDF has no movable joints")
        cfg = config or self.handler.config
        self.handler.validate_config(replace(cfg, jerk_limits={}), model)
        P.declare_link_limits(self, model)
        caps = mesh_limits(self._p("bounds.max_mesh_bytes"), self._p("bounds.max_mesh_vertices"))
        with caps, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            self.handler.set_model(
                model, label, replace(cfg, jerk_limits=P.link_limits(self, model))
            )
        self._reader = self._state_step = None
        self._warm_up()
        self._publish_flushed()  # held samples of the previous model, answered with it
        self.get_logger().info(
            f"robot model from {label}: robot {robot_name(model)!r}, "
            f"{len(model.link_names)} links, {model.dof} joints, root {model.root!r}"
        )
        unknown = sorted(  # -p / params-file limits of links this model lacks (main.py's)
            n for n in self.requested_link_limits if n.partition(".")[2] not in model.link_names
        )
        if unknown:
            self.get_logger().warn(
                f"{', '.join(unknown)}: the robot model from {label} has no such link "
                f"(ignored; links: {', '.join(model.link_names)})"
            )
        missing = [_missing_mesh(w.message) for w in caught if w.category is RuntimeWarning]
        if missing:
            self.get_logger().warn(
                f"{len(missing)} mesh(es) not found, bounded with the fallback capsule "
                "(bounds.capsule_radius) instead: "
                + ", ".join(missing)[:1500]
                + " (package:// is looked up in the AMENT_PREFIX_PATH share directories and "
                "ROS_PACKAGE_PATH)"
            )

    def _warm_up(self):
        """The pipeline and the output writer once on a zero sample (not published, not counted),
        so that the first real samples pay for no first-call set-up (compilation, templates)."""
        h = self.handler
        accepted = h.accepted
        n, dof = h.config.order, h.model.dof
        outs = h.compute(np.zeros((2, dof)), np.zeros((2, n, dof)), [(0, 0), (0, 1)], False)
        h.compute(  # (σ: its kernel compiled too)
            np.zeros((1, dof)), np.zeros((1, n, dof)), [(0, 0)], True, sigma=np.zeros((1, n, dof))
        )
        h.accepted = accepted
        if outs and isinstance(outs[0], Output):
            self._writer_for(outs[0])
        try:  # a throwaway JointState estimator through warm-up, a tuning and a flush
            from .handler import stream_estimator

            est = stream_estimator(h.config, dof)
            rng = np.random.default_rng(0)
            for i in range(80):
                est.push(i * 1_000_000, rng.normal(0, 1e-3, dof), rng.normal(0, 1e-3, dof))
            est.flush()
        except Exception:  # (an optimisation only)
            pass

    def _on_robot_description(self, msg):
        """A URDF on the robot_description topic: swapped in between samples (a repeat of the
        current one is ignored); a bad one is refused and counted, the old model kept."""
        if msg.data == self._last_description and self.handler.model is not None:
            return
        try:
            self._load_model(msg.data, f"robot_description topic {self._description_topic}")
            self._last_description = msg.data
        except Exception as exc:  # never let a published string take the node down
            self.models_refused += 1
            self.model_refusal = str(exc)[:300]
            kept = "keeping the previous model" if self.handler.model else "no model yet"
            self.get_logger().error(f"robot_description refused, {kept}: {exc}")

    def _after_set_parameters(self, params):
        for p in params:
            if p.name in _CACHED:
                self._cache[p.name] = p.value
            if p.name == "publish_markers" and not p.value and self._markers is not None:
                self.delete_markers()

    def _on_set_parameters(self, params):
        changes = {p.name: p.value for p in params}
        cfg = self.handler.config
        try:
            for name, v in changes.items():
                P.validate(name, v)
            if "links" in changes:
                cfg = replace(cfg, links=tuple(changes["links"] or ()))
            for name, field in _RUN_TIME_CONFIG.items():
                if name in changes:
                    cfg = replace(cfg, **{field: changes[name]})
            if (
                any(n.startswith("jerk_limits.") for n in changes)
                and self.handler.model is not None
            ):
                cfg = replace(cfg, jerk_limits=P.link_limits(self, self.handler.model, changes))
            if "robot_description" in changes or "urdf_path" in changes:
                desc = changes.get("robot_description", self._p("robot_description"))
                path = changes.get("urdf_path", self._p("urdf_path"))
                src, label = (
                    (desc, "robot_description parameter")
                    if desc.strip()
                    else (path, f"urdf_path {path}")
                )
                if src.strip():
                    self._load_model(src, label, cfg)
                    return SetParametersResult(successful=True)
            if cfg is not self.handler.config:
                timeout = self.handler.config.estimator_timeout
                self.handler.set_config(cfg)  # (held JointStates answered: published below)
                self._reader = self._state_step = None
                if cfg.estimator_timeout != timeout:
                    self._start_flush_timer()
        except Exception as exc:
            return SetParametersResult(successful=False, reason=str(exc)[:500])
        finally:
            self._publish_flushed()
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ held JointStates
    def _start_flush_timer(self) -> None:
        """The timer that answers held JointState samples (estimator.delay) once the stream has
        paused for estimator.timeout: a quarter of it, on the steady clock (not /clock)."""
        from rclpy.clock import Clock, ClockType

        if self._flush_timer is not None:
            self.destroy_timer(self._flush_timer)
        period = 0.25 * self.handler.config.estimator_timeout
        self._flush_timer = self.create_timer(
            period, self._on_flush_timer, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    def _on_flush_timer(self) -> None:
        h = self.handler
        if h.held and time.monotonic() - h.last_state_arrival > h.config.estimator_timeout:
            self._guarded(
                lambda _: self._finish(h.flush_joint_states(), 0, time.perf_counter()), None
            )

    def _publish_flushed(self) -> None:
        """Publish the results of held samples answered by a parameter / model change or a
        clock jump (the handler keeps them until taken)."""
        outs = self.handler.take_flushed()
        if outs:
            self._finish(outs, 0, time.perf_counter())

    # ------------------------------------------------------------------ inputs
    def _warn(self, rej: Rejection):
        self.last_rejection[rej.reason] = rej.detail
        now = time.monotonic()
        if now - self._warn_last.get(rej.reason, -math.inf) >= self._cache["warn_throttle"]:
            self._warn_last[rej.reason] = now
            count = self.handler.rejected[rej.reason]
            text = f"rejected sample ({rej.reason}, {count} so far): {rej.detail}"
            if rej.reason == "estimator_warmup":  # (one call site per severity: rclpy requires it)
                self.get_logger().info(text)
            else:
                self.get_logger().warn(text)

    def _take_jet(self):
        """The next JointJet waiting in the subscription's queue (CDR bytes), or None."""
        sub = self._jet_sub
        try:
            with sub.handle:
                taken = sub.handle.take_message(sub.msg_type, sub.raw)
        except Exception:  # (taking what queued up is an optimisation only)
            return None
        return None if taken is None else taken[0]

    def _on_joint_jet(self, raw):
        """One JointJet (CDR bytes, or a message object) and whatever queued up behind it, up to
        max_batch: under a backlog the executor's per-callback cost is shared."""
        msgs = [raw]
        while len(msgs) < self._max_batch:
            taken = self._take_jet()
            if taken is None:
                break
            msgs.append(taken)
        self._guarded(self._jets, msgs)

    def _jets(self, msgs):
        t0 = time.perf_counter()
        h, reader = self.handler, self._reader
        if reader is not None and reader.state is h._state:
            done = self._steady(reader, msgs, t0)
            if done == len(msgs):
                return
            msgs = msgs[done:]
        elif reader is not None:
            self._reader = None
        outs = self._general_jets(msgs)  # (a time jump answers the held JointStates: first)
        self._finish(self.handler.take_flushed() + outs, len(msgs), t0)

    def _steady(self, reader, msgs, t0: float) -> int:
        """The leading JointJets of ``msgs`` that the steady step takes (their layout accepted
        before; ``node.steady``: one compiled call each), one after the other: the handler's
        bookkeeping and both outputs' bytes straight from the step (no Outputs).  Returns how
        many it took; the rest take the general path."""
        h, step, ws = self.handler, reader.step, self.handler.workspace
        if step is None or step.writer is not self._writer or step.ws is not ws:
            from .steady import SteadyStep

            writer = self._writer
            if writer is None or not writer.matches(ws.link_names, h.frame_id, ws.order):
                writer = self._writer = OutputWriter(ws.link_names, h.frame_id, ws.order)
            try:
                step = reader.step = SteadyStep(reader, ws, writer)
            except Exception as exc:  # an optimisation only: the general path from now on
                return self._steady_off(exc)
        last, done, published = h.last_jet_stamp, 0, 0
        markers = self._cache["publish_markers"]
        for raw in msgs:
            try:
                r = step.step(raw, last) if type(raw) is bytes else None
            except Exception as exc:  # (as above; this message then takes the general path)
                self._steady_off(exc)
                r = None
            if r is None:
                break
            done += 1
            stamp, seq, code = r
            h.steady_jets((stamp,), (seq,), reader.unknown, step.result.finite)
            if code == step.NOT_FINITE:
                self._warn(
                    Rejection(
                        "non_finite_output", "fields or bounds are not finite (inputs too large)"
                    )
                )
                continue
            last = stamp
            self.pub_bounds.publish(step.bview.tobytes())  # the safety signal first
            self.pub_fields.publish(step.fview.tobytes())
            published += 1
            if code == step.OVER:
                self.last_over = step.exceeded_names()
            if markers and self.markers_due(time.monotonic()):
                out = Output(step.result, 0, stamp, h.frame_id, False, None, None, None)
                self._publish_markers(out, checked=True)
        if done:
            self.steady_samples += done
            self.inputs_in_period += done
            self.batches[min(done, 64)] += 1
            self.period.last_input = time.monotonic()
            self.published += published
        if published:
            self.proc_times.extend([(time.perf_counter() - t0) / published] * published)
        return done

    def _steady_off(self, exc) -> int:
        """A steady step failed (not expected): warn once, the general path from now on."""
        self.use_steady_reader, self._reader, self._state_step = False, None, None
        self.get_logger().warn(f"steady step disabled (the general path from now on): {exc!r}")
        return 0

    def _general_jets(self, msgs) -> list:
        decoded, outs = [], []
        for m in msgs:
            d = self._decoder.decode(m) if isinstance(m, (bytes, bytearray, memoryview)) else m
            if d is None:
                outs.append(
                    self.handler.reject(
                        "malformed",
                        f"{len(m)} bytes that do not deserialise as a hyperkin_msgs/JointJet",
                    )
                )
            else:
                decoded.append(d)
        res = self.handler.handle_joint_jets(decoded) if decoded else []
        if res and isinstance(res[-1], Output) and self.use_steady_reader:
            self._reader = SteadyJetReader.for_message(self.handler, decoded[-1])
        return outs + res

    def _on_joint_state(self, raw):
        """One JointState (CDR bytes, read through the cached layout; or a message object)."""
        t0 = time.perf_counter()
        self._guarded(self._state, (raw, t0))

    def _state(self, arg):
        raw, t0 = arg
        h, step = self.handler, self._state_step
        if step is not None and type(raw) is bytes:
            if step.state is h._state and step.ws is h.workspace and step.writer is self._writer:
                if self._steady_state(step, raw, t0):
                    return
            else:
                self._state_step = None
        msg = raw
        if isinstance(raw, (bytes, bytearray, memoryview)):
            msg = self._state_decoder.decode(raw)
            if msg is None:
                rej = h.reject(
                    "malformed", f"{len(raw)} bytes that do not deserialise as a JointState"
                )
                self._finish([rej], 1, t0)
                return
        self._finish(h.handle_joint_state_merged(msg), 1, t0)  # 0, 1 or more (split joints)
        if self.use_steady_reader and getattr(msg, "layout", None) is not None:
            st = msg.header.stamp
            if h._last_stamp["joint_states"] == (st.sec, st.nanosec):  # taken: the steady step
                self._state_step = self._new_state_step(msg)

    def _new_state_step(self, msg):
        """The steady JointState step for the layout of ``msg`` (just taken by the general
        path), or None (``node.steady_states``: compiled code only)."""
        from .steady_states import SteadyStateStep

        h, ws = self.handler, self.handler.workspace
        writer = self._writer
        if writer is None or not writer.matches(ws.link_names, h.frame_id, ws.order):
            writer = self._writer = OutputWriter(ws.link_names, h.frame_id, ws.order)
        try:
            return SteadyStateStep.for_message(h, writer, msg)
        except Exception as exc:  # an optimisation only: the general path from now on
            self._steady_off(exc)
            return None

    def _steady_state(self, step, raw, t0: float) -> bool:
        """One JointState of the steady step's layout (``node.steady_states``): decoded in one
        compiled call, through the handler's estimator, its answer (usually one sample: with
        estimator.delay the one ``delay`` earlier, stamped with its own stamp) computed and
        encoded in another, both messages published.  False (nothing done) when the message
        must take the general path; answers the step does not take (several: a gap's flush)
        go through the handler's general compute.  In the estimator's steady state all of it
        is one compiled call (``SteadyStateStep.fused``) and one handler call."""
        h = self.handler
        try:
            r = step.fused(raw, h)
        except Exception as exc:  # (not expected: the general path from now on)
            self._steady_off(exc)
            return False
        if r is not None:
            self._fused_state(step, r, t0)
            return True
        stamp = step.read(raw)
        if stamp is None:
            return False
        res, a = h.estimate_joint_state(
            stamp[0] * 1_000_000_000 + stamp[1], step.q, step.dq_or_none, step.unknown
        )
        self._finish(res, 1, t0)  # (warm-up rejections, a gap's or a jump's flushed outputs)
        self.steady_state_samples += 1
        if a is None:
            return True
        if len(a.stamps) == 1:
            try:
                code = step.answer(int(a.stamps[0]), a.q, a.derivs, a.sigma)
            except Exception as exc:  # (not expected: the general path from now on)
                self._steady_off(exc)
                code = 0
            if code:
                h.joint_states_computed((code != step.NOT_FINITE,))
                self._steady_publish(step, code, int(a.stamps[0]), t0)
                return True
        self._finish(h._computed([], a), 0, t0)
        return True

    def _fused_state(self, step, r, t0: float) -> None:
        """The handler's bookkeeping and the publishing of a JointState that the steady step
        took in its one compiled call (``r``: ``SteadyStateStep.fused``'s result)."""
        h = self.handler
        stamp, t, k, code = r
        finite = (code != step.NOT_FINITE) if code else None
        taken = h.steady_state_pushed(stamp, t, step.unknown, k, finite)
        self.steady_state_samples += 1
        self.fused_state_samples += 1
        if type(taken) is int:  # the one answer, encoded: its stamp
            self._finish((), 1, t0)
            self._steady_publish(step, code, taken, t0)
            return
        res, a = taken
        self._finish(res, 1, t0)  # (warm-up rejections)
        if a is not None:
            self._finish(h._computed([], a), 0, t0)

    def _steady_publish(self, step, code: int, stamp_ns: int, t0: float) -> None:
        """The publishing of one answer of the steady JointState step (counted by the
        handler)."""
        h = self.handler
        if code == step.NOT_FINITE:
            self._warn(
                Rejection(
                    "non_finite_output", "fields or bounds are not finite (inputs too large)"
                )
            )
            return
        self.pub_bounds.publish(step.bview.tobytes())  # the safety signal first
        self.pub_fields.publish(step.fview.tobytes())
        self.published += 1
        if code == step.OVER:
            self.last_over = step.exceeded_names()
        if self._cache["publish_markers"] and self.markers_due(time.monotonic()):
            stamp = divmod(stamp_ns, 1_000_000_000)
            out = Output(step.result, 0, stamp, h.frame_id, True, None, None, None)
            self._publish_markers(out, checked=True)
        self.proc_times.append(time.perf_counter() - t0)

    def _guarded(self, fn, arg):
        try:
            fn(arg)
        except Exception as exc:  # never let one sample take the node down
            self.handler.rejected["compute_error"] += 1
            self.get_logger().error(
                f"internal error on a sample (counted as compute_error): {exc!r}"
            )
        if time.monotonic() >= self._diag_late:  # the timer is starved: see publish_diagnostics
            self.publish_diagnostics()

    def _finish(self, outs, count: int, t0: float) -> None:
        """Warn about the rejections, publish the outputs, count and time them."""
        if self.handler.time_jumps != self._time_jumps_logged:
            self._log_time_jump()
        if count:  # (0: held JointStates answered by a flush, counted when they arrived)
            self.inputs_in_period += count
            self.period.last_input = time.monotonic()
            self.batches[min(count, 64)] += 1
        good = []
        for out in outs:
            if isinstance(out, Rejection):
                self._warn(out)
            else:
                good.append(out)
        if not good:
            return
        writer = self._writer_for(good[0])
        self.published += writer.write(good, self.pub_bounds, self.pub_fields)
        if self._cache["publish_markers"]:
            for out in good:  # (at most one per marker period: markers_due)
                self._publish_markers(out)
        over = [o for o in good if o.any_exceeded]
        if over:
            self.last_over = [
                n for n, e in zip(over[-1].link_names, over[-1].exceeded.tolist()) if e
            ]
        per = (time.perf_counter() - t0) / len(good)
        self.proc_times.extend([per] * len(good))

    def _writer_for(self, out) -> OutputWriter:
        w = self._writer
        if w is None or not w.matches(out.link_names, out.frame_id, out.order):
            w = self._writer = OutputWriter(out.link_names, out.frame_id, out.order)
            if self.use_steady_reader and self.handler.workspace is not None:
                from .steady import SteadyStep
                from .steady_states import SteadyStateStep

                SteadyStep.warm(self.handler.workspace, w)  # (compiled before the stream)
                SteadyStateStep.warm(self.handler.workspace, w)
        return w

    # ------------------------------------------------------------------ markers
    def _publish_markers(self, out, checked: bool = False) -> None:
        now = time.monotonic()
        if not checked and not self.markers_due(now):
            return
        self._last_marker = now
        from ..messages import OutputBuilder, RawMarkerBuilder

        lifetime = self.marker_lifetime()
        rm = self._markers
        if rm is not None and rm.link_names != out.link_names:
            self.delete_markers()  # the arrows of links no longer published
        if rm is None or not rm.matches(out.link_names, out.frame_id, out.order, lifetime):
            rm = self._markers = RawMarkerBuilder(
                out.link_names, out.frame_id, out.order, lifetime=lifetime
            )
        scale = self._cache["marker_time_scale"]
        if rm.ok:  # CDR bytes: rclpy's conversion of a MarkerArray costs ~1 ms, this ~30 us
            self.pub_markers.publish(rm.markers(out, scale))
        else:
            self.pub_markers.publish(
                OutputBuilder(out.link_names, out.frame_id).markers(out, scale, lifetime=lifetime)
            )
        self.markers_published += 1

    def marker_lifetime(self) -> float:
        """Seconds an arrow stays in RViz unless refreshed: three marker periods (1 s for markers
        every sample), so that a stopped node's arrows vanish."""
        rate = self._cache["marker_max_rate"]
        return 3.0 / rate if rate > 0 else 1.0

    def delete_markers(self) -> None:
        """One DELETEALL on ~/markers (links changed, markers switched off, the node stops)."""
        from ..messages import delete_all_markers

        frame = (
            self._markers.frame_id
            if self._markers is not None
            else self.handler.config.frame_prefix
        )
        self.pub_markers.publish(delete_all_markers(frame))
        self._markers = None

    def destroy_node(self):
        try:
            if self._markers is not None:
                self.delete_markers()
        except Exception:  # (shutting down: the context may be gone already)
            pass
        return super().destroy_node()

    def markers_due(self, now: float) -> bool:
        """A MarkerArray is due (marker_max_rate) and someone subscribes to ~/markers.  Lazily, as
        image_transport does: nothing is built while no one subscribes; the subscriber count is
        asked at most once per marker period (a check finding no one counts as that period's)."""
        rate = self._cache["marker_max_rate"]
        if rate > 0 and now - self._last_marker < 1.0 / rate:
            return False
        if self.pub_markers.get_subscription_count():
            return True
        self._last_marker = now
        return False

    # ------------------------------------------------------------------ diagnostics
    def input_topics(self) -> list[str]:
        """The resolved names of the input topics subscribed to."""
        return [
            s.topic_name for s in self.subs if s.msg_type.__name__ in ("JointJet", "JointState")
        ]

    def model_wait_reason(self) -> str:
        """Why there is no model yet, in words (for /diagnostics)."""
        if not self._description_topic:
            return "none configured (robot_description, urdf_path, use_bundled_model)"
        text = f"waiting for robot_description on {self._description_topic}"
        if self.model_refusal:
            text += f" (the last one was refused: {self.model_refusal})"
        elif self._p("robot_description_timeout") == 0:
            text += " (robot_description_timeout 0: no fallback)"
        return text

    def _on_diagnostics_timer(self):
        # (skipped when the input path published one less than half a period ago)
        if time.monotonic() - self._diag_last >= 0.5 * self._diag_period:
            self.publish_diagnostics()

    def publish_diagnostics(self):
        """One /diagnostics message for the period since the last one.

        Called by the timer and, when the timer is 1.5 periods late, by the input callbacks:
        under an input flood the EventsExecutor queues one event per arriving message and runs
        them in order, the timer's events behind every message event queued before them, so a
        backlog that grows faster than it drains starves the timer for as long as it lasts."""
        now = time.monotonic()
        self._diag_last, self._diag_late = now, now + 1.5 * self._diag_period
        self.pub_diag.publish(diagnostics_status(self))
