"""``analyze_bag``: the orchestration of the named steps of
:class:`~hyperkin_ros.bag.steps.Analysis`.

Three stages overlap, each on its own thread with one batch in flight, in order: the main
thread reads and estimates batch i + 2 while the link stage computes batch i + 1, piece by
piece (``LinkStep.pieces``: its reused arrays hold one piece), and the output stage writes the
CSV of each piece of batch i and adds it to the summary (the compiled kernels and numpy's
copies release the GIL, so the stages share both cores).  With an output bag the
outputs run on the link stage's thread after each batch's link step (the MCAP writer has its
own fill and I/O threads).  Into sqlite3 everything runs on the main thread (one thread per
connection).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

from .options import AnalyzeOptions, validated
from .reading import DamagedBag, damage_lines
from .steps import Analysis
from .summary import AnalysisSummary


class Stage:
    """Runs ``fn`` on batches in order, on one worker thread with one batch in flight (or
    inline)."""

    def __init__(self, fn, threaded: bool):
        self.fn = fn
        self.pool = (
            ThreadPoolExecutor(1, thread_name_prefix="hyperkin-bag-stage") if threaded else None
        )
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
            # after an error: the batch in flight ends before the files close
            self.pool.shutdown(wait=True)


def _not_the_input(bag, out) -> None:
    """An ``--out`` that is the input bag (or a directory holding it) would replace the
    recording with the analysis."""
    from pathlib import Path

    if out:
        b, o = Path(bag).resolve(), Path(out).resolve()
        if o == b or o in b.parents:
            raise ValueError(
                f"--out {str(out)!r} would replace the input bag {str(bag)!r}; "
                "choose another --out"
            )


def analyze_bag(bag, opts: AnalyzeOptions | None = None, **overrides) -> AnalysisSummary:
    """Analyse the joint topic of ``bag`` (see :mod:`hyperkin_ros.bag`).  User mistakes raise
    ``ValueError``."""
    opts = validated(opts, overrides)
    _not_the_input(bag, opts.out)
    an = Analysis(bag, opts)
    # with an output bag the outputs stay on the link stage's thread: overlapped with the link
    # pass, the writer's fill threads cost more CPU than they saved (bench_bag_ab: 0.75x per
    # CPU-second, 0.81x wall, 60 000-sample JointJet bag, 3 rounds)
    out_stage = Stage(an.outputs, an.threaded and not an.opts.out)

    def links(batch):  # (on the link stage's thread: the main thread estimates meanwhile)
        for piece in an.link_step.pieces(batch):
            out_stage.submit(an.link_results(piece))

    stage = Stage(links, an.threaded)
    ok = False
    try:
        for ch in an.chunks():
            for batch in an.estimate(ch):
                stage.submit(batch)
            an.progress.update(len(ch.stamps))
        for batch in an.estimate(None):
            stage.submit(batch)
        stage.wait()
        out_stage.wait()
        an.summary.damage = damage_lines(an.reader, an.summary.messages)
        if an.summary.damage and not an.summary.analysed:
            raise DamagedBag(f"{an.summary.damage[0]}; nothing could be analysed")
        ok = True
    finally:
        stage.close()
        out_stage.close()
        an.close(ok)
    an.finish()
    return an.summary
