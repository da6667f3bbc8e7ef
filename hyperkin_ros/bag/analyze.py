"""``analyze_bag``: the orchestration of the named steps (read, decode, screen, derivatives, links, outputs).

:class:`Analysis` builds the steps once from validated options; :func:`analyze_bag`
runs them over the bag's chunks.  Batches go through the link step and the
outputs on a stage thread while the main thread reads and estimates the next
(one batch in flight, in order), except into sqlite3 (one thread per connection).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from .compute import LinkStep
from .decoding import read_joint_samples
from .encoding import OutputEncoder
from .estimation import Screen, derivative_step
from .msgtypes import JOINT_JET
from .reading import joint_connection, open_reader
from .report import CsvOutput, JerkEnvelope, Progress, StageTimer, write_plot
from .summary import AnalysisSummary, LinkStats, limits_vector
from .writing import open_output, prepare_path


@dataclass
class AnalyzeOptions:
    """Options of :func:`analyze_bag` (the CLI's ``hyperkin analyze`` options; limits in m/s³, timeout in s)."""

    topic: str | None = None
    order: int = 3
    urdf: str | None = None
    out: str | None = None
    storage: str = "mcap"
    csv: str | None = None
    plot: str | None = None
    causal: bool = False
    window: int = 15
    degree: int | None = None
    timeout: float = 0.1
    use_velocity: bool = True
    jerk_limit: float = math.inf
    link_jerk: dict = field(default_factory=dict)
    write_fields: bool = True
    links: tuple = ()  # () = every link except the root (the node's default)
    capsule_radius: float = 0.05
    chunk: int = 20000
    progress: bool | None = None  # None: when stderr is a terminal and the bag is long
    overwrite: bool = False


def validated(opts: AnalyzeOptions | None, overrides: dict) -> AnalyzeOptions:
    """A checked copy of ``opts`` with ``overrides`` applied (the caller's object is not changed)."""
    opts = opts or AnalyzeOptions()
    unknown = [k for k in overrides if k not in {f.name for f in dataclasses.fields(AnalyzeOptions)}]
    if unknown:
        raise TypeError(f"unknown option {unknown[0]}")
    opts = dataclasses.replace(opts, **overrides)
    if not 1 <= int(opts.order) <= 32:
        raise ValueError(f"--order must be between 1 and 32, got {opts.order}")
    if opts.window < 2:
        raise ValueError(f"--window must be >= 2, got {opts.window}")
    if opts.storage not in ("mcap", "sqlite3"):
        raise ValueError(f"--storage must be mcap or sqlite3, got {opts.storage!r}")
    if opts.chunk < 1:
        raise ValueError("chunk must be >= 1")
    return dataclasses.replace(opts, order=int(opts.order), link_jerk=dict(opts.link_jerk))


def _robot(opts: AnalyzeOptions):
    """(model, selected links, their jerk limits, geometry) of the options."""
    from ..bounds import prepare_geometry
    from ..kinematics import KinematicModel
    from ..resources import bundled_urdf

    model = KinematicModel.from_urdf(opts.urdf or bundled_urdf())
    links = tuple(opts.links) if opts.links else model.link_names[1:]  # the node's default: all but the root
    unknown = [x for x in links if x not in model.link_names]
    if unknown:
        raise ValueError(f"links {unknown} are not in the robot model; known: {', '.join(model.link_names)}")
    unknown = sorted(set(opts.link_jerk) - set(model.link_names))
    if unknown:
        raise ValueError(f"jerk limits for links {unknown} not in the robot model")
    limits = limits_vector(links, opts.jerk_limit, opts.link_jerk)
    geometry = prepare_geometry(model, capsule_radius=opts.capsule_radius, missing_mesh="warn")
    return model, links, limits, geometry


class Analysis:
    """The steps of one analysis, built once: reader, screen, derivatives, link step, outputs, summary."""

    def __init__(self, bag, opts: AnalyzeOptions):
        self.bag, self.opts = bag, opts
        model, links, limits, geometry = _robot(opts)
        self.model, self.links, self.limits = model, links, limits
        out_path = prepare_path(opts.out, opts.overwrite) if opts.out else None
        self.summary = AnalysisSummary(order=opts.order, limits=dict(zip(links, limits.tolist())))
        self.summary.links = {n: LinkStats(geometry=n not in geometry.no_geometry) for n in links}
        self.timer = StageTimer(self.summary.timings)
        self.sinks, self.link_step = [], None
        self.reader = open_reader(bag)
        try:
            self.conns = joint_connection(self.reader, opts.topic)
            jet = self.conns[0].msgtype == JOINT_JET
            self.summary.topic, self.summary.msgtype = self.conns[0].topic, self.conns[0].msgtype
            self.screen = Screen(jet)
            self.derivatives = derivative_step(jet, model.dof, opts)
            self.summary.estimator = self.derivatives.description
            self.link_step = LinkStep(model, opts.order, links, limits, geometry)
            total = sum(c.msgcount for c in self.conns)
            self.progress = Progress(total, (sys.stderr.isatty() and total > 50000) if opts.progress is None
                                     else bool(opts.progress))
            if out_path is not None:
                encoder = OutputEncoder(links, opts.order, model.root, not jet, opts.write_fields)
                self.sinks.append(open_output(out_path, encoder, opts.storage))
                self.summary.outputs["bag"] = str(out_path)
            if opts.csv:
                self.sinks.append(CsvOutput(opts.csv, links, limits))
                self.summary.outputs["csv"] = opts.csv
            self.envelope = JerkEnvelope(total) if opts.plot else None
        except BaseException:
            self.close(ok=False)
            raise

    @property
    def threaded(self) -> bool:
        """Whether batches may go to the stage thread (sqlite3 connections stay on their thread)."""
        return not (self.opts.out and self.opts.storage == "sqlite3")

    def chunks(self):
        """Decoded chunks of the joint topic, the read time counted."""
        it = read_joint_samples(self.reader, self.conns, self.model.joint_names, order=self.opts.order,
                                chunk=self.opts.chunk, path=self.bag)
        while True:
            with self.timer("read"):
                ch = next(it, None)
            if ch is None:
                return
            yield ch

    def estimate(self, ch) -> list:
        """Batches with derivatives of one decoded chunk (None: the end of the bag)."""
        with self.timer("estimate"):
            skip = self.summary.skip
            if ch is None:
                return self.derivatives.finish(skip)
            self.summary.add_messages(ch)
            return self.derivatives.feed(self.screen(ch, skip), skip)

    def process(self, batch) -> None:
        """The link step and the outputs of one batch (on the stage thread)."""
        if not len(batch.t):
            return
        with self.timer("links"):
            r, dropped = self.link_step(batch.t, batch.log_times, batch.q, batch.derivs)
        self.summary.skip("non_finite_output", dropped)
        if r is None:
            return
        with self.timer("write"):
            for sink in self.sinks:
                sink.write(r)
        with self.timer("summary"):
            self.summary.add_results(r)
            if self.envelope is not None:
                self.envelope.add(r.t, r.out.max_jerk)

    def close(self, ok: bool) -> None:
        """Close the outputs (complete when ``ok``) and the reader."""
        with self.timer("write"):
            for sink in self.sinks:
                sink.close(ok)
        if self.link_step is not None:
            self.link_step.close()
        self.reader.close()

    def finish(self) -> None:
        """Open limit ranges closed, the plot written."""
        for s in self.summary.links.values():
            s.close()
        self.progress.close()
        if self.opts.plot:
            with self.timer("plot"):
                write_plot(self.opts.plot, self.envelope, self.summary, self.links, self.limits)
            self.summary.outputs["plot"] = self.opts.plot


class Stage:
    """Runs ``fn`` on batches in order, on one worker thread with one batch in flight (or inline)."""

    def __init__(self, fn, threaded: bool):
        self.fn = fn
        self.pool = ThreadPoolExecutor(1, thread_name_prefix="hyperkin-bag-stage") if threaded else None
        self.inflight = None

    def submit(self, batch) -> None:
        self.wait()
        if self.pool is None:
            self.fn(batch)
        else:
            self.inflight = self.pool.submit(self.fn, batch)

    def wait(self) -> None:
        if self.inflight is not None:
            fut, self.inflight = self.inflight, None
            fut.result()

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True)  # after an error: the batch in flight ends before the files close


def analyze_bag(bag, opts: AnalyzeOptions | None = None, **overrides) -> AnalysisSummary:
    """Analyse the joint topic of ``bag`` (see :mod:`hyperkin_ros.bag`).  User mistakes raise ``ValueError``."""
    an = Analysis(bag, validated(opts, overrides))
    stage = Stage(an.process, an.threaded)
    ok = False
    try:
        for ch in an.chunks():
            for batch in an.estimate(ch):
                stage.submit(batch)
            an.progress.update(len(ch.stamps))
        for batch in an.estimate(None):
            stage.submit(batch)
        stage.wait()
        ok = True
    finally:
        stage.close()
        an.close(ok)
    an.finish()
    return an.summary
