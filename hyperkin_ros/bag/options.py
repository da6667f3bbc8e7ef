"""Options of the bag analysis: :class:`AnalyzeOptions`, their validation, and the robot they
name."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field


@dataclass
class AnalyzeOptions:
    """Options of :func:`analyze_bag` (the CLI's ``hyperkin analyze`` options; limits in m/s³,
    timeout in s)."""

    topic: str | None = None
    order: int = 3
    urdf: str | None = None
    out: str | None = None
    storage: str = "mcap"
    csv: str | None = None
    plot: str | None = None
    report: str | None = None  # self-contained HTML report (bag.html_report)
    causal: bool = False
    window: int | None = None  # None: the self-tuning fit (a number: a fixed window)
    degree: int | None = None
    timeout: float = 0.1
    use_velocity: bool = True
    jerk_limit: float = math.inf
    limit_confidence: float = 0.0  # K: exceeded when max_jerk − K·max_jerk_sigma > limit
    link_jerk: dict = field(default_factory=dict)
    write_fields: bool = True
    links: tuple = ()  # () = every link except the root (the node's default)
    capsule_radius: float = 0.05
    chunk: int = 20000
    progress: bool | None = None  # None: when stderr is a terminal and the bag is long
    overwrite: bool = False


def validated(opts: AnalyzeOptions | None, overrides: dict) -> AnalyzeOptions:
    """A checked copy of ``opts`` with ``overrides`` applied (the caller's object is not
    changed)."""
    opts = opts or AnalyzeOptions()
    unknown = [
        k for k in overrides if k not in {f.name for f in dataclasses.fields(AnalyzeOptions)}
    ]
    if unknown:
        raise TypeError(f"unknown option {unknown[0]}")
    opts = dataclasses.replace(opts, **overrides)
    if not 1 <= int(opts.order) <= 32:
        raise ValueError(f"--order must be between 1 and 32, got {opts.order}")
    if opts.window is not None and opts.window < 2:
        raise ValueError(f"--window must be >= 2, got {opts.window}")
    if opts.storage not in ("mcap", "sqlite3"):
        raise ValueError(f"--storage must be mcap or sqlite3, got {opts.storage!r}")
    if opts.chunk < 1:
        raise ValueError("chunk must be >= 1")
    k = opts.limit_confidence
    if isinstance(k, bool) or not isinstance(k, (int, float)) or not 0 <= k < math.inf:
        raise ValueError(f"--limit-confidence must be a finite number >= 0, got {k}")
    _check_estimator(opts)
    _check_outputs(opts)
    return dataclasses.replace(opts, order=int(opts.order), link_jerk=dict(opts.link_jerk))


def _check_estimator(opts: AnalyzeOptions) -> None:
    if opts.degree is not None and not opts.degree >= 1:
        raise ValueError(f"--degree must be >= 1 (0: the order), got {opts.degree}")
    if not (opts.timeout > 0 and math.isfinite(opts.timeout)):
        raise ValueError(f"--timeout must be a number of seconds > 0, got {opts.timeout}")


def _check_outputs(opts: AnalyzeOptions) -> None:
    """No output file in place of a directory; an existing --out only with --overwrite."""
    from pathlib import Path

    for flag, path in (("--csv", opts.csv), ("--plot", opts.plot), ("--report", opts.report)):
        if path and Path(path).is_dir():
            raise ValueError(f"{flag} {str(path)!r} is a directory; give a file name")
    if opts.out and Path(opts.out).exists() and not opts.overwrite:
        raise ValueError(
            f"--out {str(opts.out)!r} exists; pass --overwrite to replace it, "
            "or choose another --out"
        )


def robot(opts: AnalyzeOptions):
    """(model, selected links, their jerk limits, geometry) of the options."""
    from ..bounds import link_jerk_limits, prepare_geometry
    from ..kinematics import KinematicModel
    from ..resources import bundled_urdf

    model = KinematicModel.from_urdf(opts.urdf or bundled_urdf())
    # the node's default: all but the root
    links = tuple(opts.links) if opts.links else model.link_names[1:]
    unknown = [x for x in links if x not in model.link_names]
    if unknown:
        raise ValueError(
            f"links {unknown} are not in the robot model; known: {', '.join(model.link_names)}"
        )
    per_link = link_jerk_limits(model, opts.jerk_limit, opts.link_jerk)
    limits = per_link[[model.link_names.index(n) for n in links]]
    geometry = prepare_geometry(model, capsule_radius=opts.capsule_radius, missing_mesh="warn")
    return model, links, limits, geometry
