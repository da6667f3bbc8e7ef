"""What the node's handler returns and is configured with: :class:`Output`, :class:`Rejection`
with a reason of :data:`REASONS`, :class:`HandlerConfig` and its validation, the input limits."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


from ..kinematics import MAX_ORDER, KinematicModel
from ..pipeline import LinkOutputs
from ..reasons import MAX_JOINT_NAMES, REASONS

__all__ = ["HandlerConfig", "Output", "Rejection", "REASONS", "MAX_JOINT_NAMES", "validate_config"]

MAX_UNKNOWN_NAMES = 256
"""Distinct unknown joint names counted by name (more under ``<other>``): bounded memory."""

TIME_BASES = ("auto", "stamps", "uniform")
"""estimator.time_base: detected, true sample times, or a periodic clock with jittered stamps."""

_MATCH_CACHE_CHARS = 4096
"""Name lists longer than this (total characters) are matched without caching (bounded memory)."""


@dataclass(frozen=True)
class HandlerConfig:
    """Settings of :class:`InputHandler` (mirrors the node parameters)."""

    order: int = 3
    links: tuple[str, ...] = ()  # () = every link except the root
    jerk_limit: float = 0.0  # global, m/s^3; <= 0 or inf: none
    jerk_limits: dict = field(default_factory=dict)  # link -> m/s^3; 0: use jerk_limit; inf: none
    estimator_window: int = 0  # samples of a fixed causal fit; 0: self-tuned
    estimator_degree: int = 0  # 0: same as order (a fixed window only)
    estimator_timeout: float = 0.1  # s: a longer gap restarts the fit, a pause flushes
    estimator_use_velocity: bool = True
    estimator_delay: float = 0.05  # s: outputs wait for this much later data (self-tuned only)
    estimator_time_base: str = "auto"  # auto | stamps | uniform
    limit_confidence: float = 0.0  # exceeded: max_jerk - this * max_jerk_sigma > limit
    capsule_radius: float = (
        0.05  # m, fallback capsule of links without geometry but with child joints
    )
    point_radius: float = (
        0.0  # m, ball about the origin of links with neither (0: the origin point)
    )
    frame_prefix: str = ""  # prefix of the published frame id (the root link's name)
    time_jump_reset: float = 1.0  # s: a stamp further back than this restarts the stream state
    joint_states_max_age: float = 0.1  # s: oldest joint of a split JointState stream merged


_ROW_VIEWS = {  # Output attribute -> its value from (LinkOutputs, row), computed on first access
    "phi": lambda lo, b: lo.phi[b],  # (L, n, 3, 3)
    "a": lambda lo, b: lo.a[b],  # (L, n, 3)
    "origin": lambda lo, b: lo.origin[b],  # (L, n, 3) fields at the link-frame origins
    "pose_origin": lambda lo, b: lo.position[b],  # (L, 3) link-frame origins (world)
    "angular_velocity": lambda lo, b: lo.angular[b, :, 0],  # (L, 3)
    "angular_acceleration": lambda lo, b: (
        lo.angular[b, :, 1] if lo.order >= 2 else None
    ),  # (L, 3) | None
    "max_jerk": lambda lo, b: lo.max_jerk[b],  # (L,) 0 for n < 3
    "max_jerk_sigma": lambda lo, b: lo.max_jerk_sigma[b],  # (L,) 1σ of max_jerk, 0: exact
    "point": lambda lo, b: lo.jerk_point[b],  # (L, 3) the link origin for n < 3
    "exceeded": lambda lo, b: lo.exceeded[b],  # (L,) bool
    "margin": lambda lo, b: lo.margin[b],  # (L,) inf without a limit (published as DBL_MAX)
    "max_speed": lambda lo, b: lo.max_speed[b],  # (L,)
    "max_acceleration": lambda lo, b: lo.max_acceleration[b],  # (L,) 0 for n < 2
}


class Output:
    """Everything published for one accepted sample (numpy, selected links, world frame, SI):
    row ``row`` of the pipeline result ``batch``, with the message semantics: ``limit`` 0 and
    ``margin`` inf where there is no limit, ``max_jerk`` 0 and ``point`` the link origin for
    n < 3, ``angular_acceleration`` None for n < 2.  The per-link arrays (``phi``, ``a``,
    ``origin``, ``pose_origin``, ``angular_velocity``, ``angular_acceleration``, ``max_jerk``,
    ``max_jerk_sigma``, ``point``, ``exceeded``, ``margin``, ``max_speed``,
    ``max_acceleration``) are views of the batch, made on first access; ``q``/``derivatives``
    (model order) are the inputs."""

    def __init__(
        self,
        batch: LinkOutputs,
        row: int,
        stamp,
        frame_id: str,
        estimated: bool,
        q,
        derivatives,
        limit,
    ):
        self.batch, self.row = batch, row
        self.stamp_sec, self.stamp_nanosec = stamp
        self.frame_id, self.order, self.estimated = frame_id, batch.order, estimated
        self.link_names = batch.link_names
        self.limit = limit  # (L,) m/s³, 0: no limit
        self.any_exceeded = bool(batch.exceeded[row].any())
        self.q, self.derivatives = q, derivatives

    def __getattr__(self, name):  # only for attributes not set yet: the lazy row views
        view = _ROW_VIEWS.get(name)
        if view is None:
            raise AttributeError(f"Output has no attribute {name!r}")
        value = view(self.batch, self.row)
        setattr(self, name, value)
        return value


def _output(
    lo: LinkOutputs, b: int, stamp, frame_id: str, estimated: bool, q, d, limit_pub
) -> Output:
    return Output(lo, b, stamp, frame_id, estimated, q, d, limit_pub)


@dataclass(frozen=True)
class Rejection:
    reason: str  # a key of REASONS
    detail: str

    def __str__(self) -> str:
        return f"{self.reason}: {self.detail}"


def validate_config(config: HandlerConfig, model: KinematicModel | None) -> None:
    """``ValueError`` with a reason if ``config`` is invalid (for ``model``, if given)."""
    if not 1 <= int(config.order) <= MAX_ORDER:
        raise ValueError(f"order must be between 1 and {MAX_ORDER}, got {config.order}")
    jl = float(config.jerk_limit)
    if math.isnan(jl) or jl < 0:
        raise ValueError(f"jerk_limit must be >= 0 (0 or inf: no limit), got {jl}")
    for link, v in config.jerk_limits.items():
        v = float(v)
        if math.isnan(v) or v < 0:
            raise ValueError(
                f"jerk_limits.{link} must be >= 0 (0: use jerk_limit; inf: none), got {v}"
            )
    if len(set(config.links)) != len(config.links):
        raise ValueError(f"links has duplicates: {list(config.links)}")
    if any(not isinstance(x, str) or not x for x in config.links):
        raise ValueError("links entries must be non-empty link names")
    window, degree = config.estimator_window, config.estimator_degree
    if isinstance(window, bool) or not isinstance(window, int) or window < 0:
        raise ValueError(
            f"estimator.window must be an integer >= 0 (0: self-tuned), got {window!r}"
        )
    if isinstance(degree, bool) or not isinstance(degree, int) or degree < 0:
        raise ValueError(f"estimator.degree must be >= 0 (0: same as order), got {degree!r}")
    if window == 0 and degree:
        raise ValueError(
            f"estimator.degree {degree} needs a fixed estimator.window "
            "(0, the default, tunes the degree too)"
        )
    if window and window < (degree or config.order) + 1:
        raise ValueError(
            f"estimator.window ({window}) must be 0 (self-tuned) or >= degree + 1 "
            f"({(degree or config.order) + 1})"
        )
    t = float(config.estimator_timeout)
    if not (math.isfinite(t) and t > 0):
        raise ValueError(f"estimator.timeout must be finite and > 0 s, got {t}")
    d = float(config.estimator_delay)
    if not (math.isfinite(d) and d >= 0):
        raise ValueError(f"estimator.delay must be finite and >= 0 s, got {d}")
    if config.estimator_time_base not in TIME_BASES:
        raise ValueError(
            f"estimator.time_base must be one of {', '.join(TIME_BASES)}, "
            f"got {config.estimator_time_base!r}"
        )
    c = float(config.limit_confidence)
    if not (math.isfinite(c) and c >= 0):
        raise ValueError(f"limit_confidence must be finite and >= 0 (sigma), got {c}")
    if not config.capsule_radius > 0:
        raise ValueError(f"capsule radius must be > 0, got {config.capsule_radius}")
    if not (math.isfinite(config.point_radius) and config.point_radius >= 0):
        raise ValueError(f"point radius must be >= 0, got {config.point_radius}")
    if not config.time_jump_reset > 0:
        raise ValueError(f"time_jump_reset must be > 0 s, got {config.time_jump_reset}")
    age = float(config.joint_states_max_age)
    if not (math.isfinite(age) and age > 0):
        raise ValueError(f"joint_states.max_age must be > 0 s, got {config.joint_states_max_age}")
    if model is not None:
        known = set(model.link_names)
        unknown = [x for x in config.links if x not in known]
        if unknown:
            raise ValueError(
                f"links {unknown} are not in the robot model; known: {', '.join(model.link_names)}"
            )
        unknown = [x for x in config.jerk_limits if x not in known]
        if unknown:
            raise ValueError(f"jerk_limits for links {unknown} not in the robot model")
