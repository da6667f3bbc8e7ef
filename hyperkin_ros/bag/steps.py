"""The steps of one analysis, built once from validated options (:class:`Analysis`).

Read (:mod:`.reading`, :mod:`.decoding`), screen and derivatives (:mod:`.estimation`),
the per-link outputs (:mod:`.compute`), the outputs (:mod:`.writing`, :mod:`.report`)
and the summary (:mod:`.summary`); :func:`hyperkin_ros.bag.analyze.analyze_bag` runs them.
"""

from __future__ import annotations

import sys

from .compute import LinkStep
from .decoding import read_joint_samples
from .encoding import OutputEncoder
from .estimation import Screen, derivative_step
from .html_report import report_traces, write_bag_report
from .msgtypes import JOINT_JET
from .options import AnalyzeOptions, robot
from .reading import joint_connection, open_reader
from .report import JerkEnvelope, Progress, StageTimer, write_plot
from .summary import AnalysisSummary, LinkStats
from .writing import open_csv, open_output, prepare_path, write_staged


class Analysis:
    """The steps of one analysis, built once: reader, screen, derivatives, link step, outputs,
    summary."""

    def __init__(self, bag, opts: AnalyzeOptions):
        self.bag, self.opts = bag, opts
        model, links, limits, geometry = robot(opts)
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
            self.link_step = LinkStep(
                model, opts.order, links, limits, geometry, opts.limit_confidence
            )
            total = sum(c.msgcount for c in self.conns)
            self.progress = Progress(
                total,
                (sys.stderr.isatty() and total > 50000)
                if opts.progress is None
                else bool(opts.progress),
            )
            if out_path is not None:
                encoder = OutputEncoder(links, opts.order, model.root, not jet, opts.write_fields)
                self.sinks.append(open_output(out_path, encoder, opts.storage))
                self.summary.outputs["bag"] = str(out_path)
            if opts.csv:
                self.sinks.append(open_csv(opts.csv, links, limits))
                self.summary.outputs["csv"] = opts.csv
            self.envelope = JerkEnvelope(total) if opts.plot else None
            self.traces = report_traces(opts.report, len(links), total) if opts.report else None
        except BaseException:
            self.close(ok=False)
            raise

    @property
    def threaded(self) -> bool:
        """Whether batches may go to the stage thread (sqlite3 connections stay on their
        thread)."""
        return not (self.opts.out and self.opts.storage == "sqlite3")

    def chunks(self):
        """Decoded chunks of the joint topic, the read time counted."""
        it = read_joint_samples(
            self.reader,
            self.conns,
            self.model.joint_names,
            order=self.opts.order,
            chunk=self.opts.chunk,
            path=self.bag,
        )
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

    def link_results(self, batch) -> list:
        """The link step of one batch (on the link stage's thread): its Results, valid until the
        link step's call after the next (:class:`~hyperkin_ros.bag.compute.LinkStep`)."""
        if not len(batch.t):
            return []
        with self.timer("links"):
            results, dropped = self.link_step(
                batch.t, batch.log_times, batch.q, batch.derivs, batch.sigma
            )
        self.summary.skip("non_finite_output", dropped)
        return results

    def outputs(self, results) -> None:
        """The outputs and the summary of one batch's Results (on the output stage's thread)."""
        for r in results:
            with self.timer("write"):
                for sink in self.sinks:
                    sink.write(r)
            with self.timer("summary"):
                self.summary.add_results(r)
                if self.envelope is not None:
                    self.envelope.add(r.t, r.out.max_jerk)
                if self.traces is not None:
                    self.traces.add(r)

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
                write_staged(
                    self.opts.plot,
                    lambda p: write_plot(p, self.envelope, self.summary, self.links, self.limits),
                )
            self.summary.outputs["plot"] = self.opts.plot
        if self.opts.report:
            with self.timer("report"):
                write_bag_report(
                    self.opts.report, self.summary, self.traces, self.links, self.limits, self.bag
                )
            self.summary.outputs["report"] = self.opts.report
