"""Many bags on Dask: ``hyperkin fleet`` (:func:`run_fleet`), one ``distributed`` task per bag.

The client finds the bags (:mod:`.discover`), checks the options once, and submits
:func:`bag_task` for each bag to a ``LocalCluster`` of worker processes (one Dask thread each;
the link stage's threads: :func:`link_threads`) or to an existing scheduler.  Each task runs
:func:`~hyperkin_ros.bag.analyze.analyze_bag` with the outputs in a private directory under
``DIR/.partial/`` and renames it to ``DIR/<bag name>/`` when done, so a task retried after its
worker died leaves one complete result.  A bag that fails is a summary row with its error.  The
summary (one row per bag and link) goes to ``DIR/summary.csv`` and, when pyarrow is importable,
``DIR/summary.parquet``, ordered by bag path whatever the order of completion.  Dask is imported
only here and only when a fleet runs (the ``fleet`` extra).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import shutil
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from .. import _jit
from .discover import RESERVED, discover_bags
from .options import AnalyzeOptions, robot, validated

INSTALL_HINT = (
    "hyperkin fleet needs Dask: pip install 'hyperkin_ros[fleet]' "
    "(or: pip install dask distributed pyarrow)"
)

FILES = ("bag", "csv", "plot", "report")
"""What each bag may write: the output bag, the per-sample CSV, the PNG plot, the HTML report."""

COLUMNS = (
    "bag",
    "path",
    "robot",
    "link",
    "samples",
    "duration_s",
    "max_jerk",
    "t_max_jerk_s",
    "limit",
    "samples_over_limit",
    "seconds_over_limit",
    "status",
    "error",
)
"""Columns of summary.csv / summary.parquet (times in s since the bag's first sample; jerk in
m/s³; ``limit`` empty: none).  ``status``: ``ok``, ``damaged`` (analysed up to the damage that
``error`` describes) or ``error`` (nothing analysed; one row with ``link`` empty)."""


@dataclass
class FleetResult:
    """What :func:`run_fleet` did: the summary rows, one record per bag, the files written."""

    rows: list = field(default_factory=list)
    bags: list = field(default_factory=list)  # bag_task results, ordered by bag path
    outputs: dict = field(default_factory=dict)
    seconds: float = 0.0
    workers: int = 0

    @property
    def samples(self) -> int:
        return sum(b["samples"] for b in self.bags)

    @property
    def failed(self) -> list:
        return [b for b in self.bags if b["status"] == "error"]


def _stats_rows(name, path, robot_name, summary) -> list[dict]:
    """One row per link of an :class:`~hyperkin_ros.bag.summary.AnalysisSummary`."""
    t0 = summary.first_stamp
    duration = 0.0 if t0 is None else (summary.last_stamp - t0) / 1e9
    n = summary.analysed
    period = duration / (n - 1) if n > 1 else 0.0
    damage = "; ".join(summary.damage)
    rows = []
    for link, s in summary.links.items():
        spans = sum(((b - a) / 1e9 + period for a, b, _, _ in s.violations), 0.0)
        rows.append(
            dict(
                bag=name,
                path=path,
                robot=robot_name,
                link=link,
                samples=n,
                duration_s=duration,
                max_jerk=s.max_jerk,
                t_max_jerk_s=None if s.t_jerk is None else (s.t_jerk - t0) / 1e9,
                limit=summary.limits.get(link, math.inf),
                samples_over_limit=s.exceeded_samples,
                seconds_over_limit=spans,
                status="damaged" if damage else "ok",
                error=damage,
            )
        )
    return rows


def error_row(name, path, robot_name, error: str) -> dict:
    """The one row of a bag that could not be analysed."""
    row = dict.fromkeys(COLUMNS)
    row.update(bag=name, path=path, robot=robot_name, link="", status="error", error=error)
    return row


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, ValueError) else f"{type(exc).__name__}: {text}"


def _finish_dir(tmp: Path, final: Path) -> None:
    """Replace ``final`` (left by an earlier attempt or run) with the completed ``tmp``."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def bag_task(path, name, out_dir, opts, robot_name, files=("bag", "report")) -> dict:
    """Analyse one bag into ``out_dir/<name>/`` (on a worker); never raises for a bad bag.

    ``files``: which of ``bag`` (``fields/``, the output bag), ``csv`` (``bounds.csv``),
    ``plot`` (``jerk.png``) and ``report`` (``report.html``) to write besides ``summary.txt``
    (or ``error.txt``).  Returns the bag's summary rows, samples, status, wall and CPU seconds,
    and the worker's pid and peak RSS (bytes).
    """
    import resource

    from .analyze import analyze_bag

    start, cpu = time.perf_counter(), time.process_time()
    tmp = Path(out_dir) / ".partial" / f"{name}.{os.getpid()}.{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    run = dataclasses.replace(
        opts,
        out=str(tmp / "fields") if "bag" in files else None,
        csv=str(tmp / "bounds.csv") if "csv" in files else None,
        plot=str(tmp / "jerk.png") if "plot" in files else None,
        report=str(tmp / "report.html") if "report" in files else None,
        progress=False,
        overwrite=True,
    )
    try:
        summary = analyze_bag(path, run)
    except Exception as exc:  # a bad bag is a row, never a failed fleet
        error = _one_line(exc)
        (tmp / "error.txt").write_text(error + "\n")
        rows, samples, status = [error_row(name, str(path), robot_name, error)], 0, "error"
    else:
        (tmp / "summary.txt").write_text(summary.table() + "\n")
        rows = _stats_rows(name, str(path), robot_name, summary)
        status = rows[0]["status"] if rows else "ok"
        samples = summary.analysed
    _finish_dir(tmp, Path(out_dir) / name)
    return dict(
        name=name,
        path=str(path),
        status=status,
        rows=rows,
        samples=samples,
        seconds=time.perf_counter() - start,
        cpu_seconds=time.process_time() - cpu,
        pid=os.getpid(),
        peak_rss=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    )


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isinf(v) else repr(v)
    return str(v)


def write_summary_csv(rows, path) -> None:
    """``summary.csv``: :data:`COLUMNS`, floats as Python writes them (round-trip exact)."""
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(COLUMNS)
        for r in rows:
            w.writerow([_cell(r[c]) for c in COLUMNS])


def write_summary_parquet(rows, path) -> bool:
    """``summary.parquet`` with typed columns (None/inf limit: null); False without pyarrow."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return False
    ints = {"samples", "samples_over_limit"}
    floats = {"duration_s", "max_jerk", "t_max_jerk_s", "limit", "seconds_over_limit"}

    def col(c):
        vals = [r[c] for r in rows]
        if c in ints:
            return pa.array(vals, pa.int64())
        if c in floats:
            return pa.array(
                [None if v is None or math.isinf(v) else v for v in vals], pa.float64()
            )
        return pa.array(vals, pa.string())

    pq.write_table(pa.table({c: col(c) for c in COLUMNS}), path)
    return True


class FleetProgress:
    """Bags done / total and samples/s on stderr: one rewritten line on a terminal, else a line
    per bag."""

    def __init__(self, total: int, enabled: bool, stream=None):
        self.total, self.enabled, self.done, self.samples = total, enabled, 0, 0
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.start = time.perf_counter()

    def bag_done(self, rec: dict) -> None:
        self.done += 1
        self.samples += rec["samples"]
        if not self.enabled:
            return
        rate = self.samples / max(time.perf_counter() - self.start, 1e-9)
        what = (
            rec["status"]
            if rec["status"] == "ok"
            else f"{rec['status']}: {rec['rows'][0]['error']}"
        )
        line = (
            f"fleet: {self.done}/{self.total} bags, {self.samples:,} samples, "
            f"{rate:,.0f} samples/s; {rec['name']} {what}"
        )
        if self.tty:
            self.stream.write("\r\x1b[K" + line[:200] + ("\n" if self.done == self.total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _distributed():
    try:
        import distributed
    except ImportError:
        raise ValueError(INSTALL_HINT) from None
    return distributed


def link_threads(workers: int) -> int:
    """Link-stage threads of each of ``workers`` local worker processes (``HYPERKIN_THREADS``
    when set, else the CPUs shared out, at least 2: the analysis's two-half split), so the
    threads do not grow as workers × CPUs on a large host."""
    if os.environ.get("HYPERKIN_THREADS", "").strip():
        return _jit.worker_threads()
    return max(2, _jit.worker_threads() // max(1, workers))


@contextmanager
def open_client(scheduler=None, workers=None):
    """A ``distributed.Client`` of the scheduler at ``scheduler``, or of a new ``LocalCluster``
    with ``workers`` processes (default: one per CPU) of one Dask thread, each analysis
    splitting its link stage over :func:`link_threads` threads; closed afterwards."""
    distributed = _distributed()
    if scheduler:
        try:
            client = distributed.Client(scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError, TypeError) as exc:
            raise ValueError(
                f"cannot connect to the Dask scheduler {scheduler!r}: {exc}"
            ) from None
        with client:
            yield client
        return
    n = (os.cpu_count() or 1) if workers is None else int(workers)
    if n < 1:
        raise ValueError(f"--workers must be >= 1, got {n}")
    try:
        cluster = distributed.LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
            env={"HYPERKIN_THREADS": str(link_threads(n))},
        )
    except (RuntimeError, OSError, TimeoutError) as exc:
        raise ValueError(f"cannot start a local Dask cluster of {n} workers: {exc}") from None
    with cluster, distributed.Client(cluster) as client:
        yield client


def _prepare_out(out: Path, names, overwrite: bool) -> None:
    """Create ``out``; results of an earlier fleet there are an error, or removed with
    ``overwrite``."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create --out {str(out)!r}: {exc.strerror}") from None
    ours = [out / n for n in sorted(RESERVED)] + [out / ".partial"] + [out / n for n in names]
    existing = [p for p in ours if p.exists()]
    if existing and not overwrite:
        raise ValueError(
            f"--out {str(out)!r} already holds fleet results ({existing[0].name}); "
            "use --overwrite or another directory"
        )
    for p in existing:
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def _checked(opts, files):
    """Validated options with an absolute URDF path (workers open it), and the robot's name."""
    from ..resources import bundled_urdf
    from ..urdf import load_urdf

    opts = validated(opts, {})
    _jit.worker_threads()  # a bad HYPERKIN_THREADS: one error before any task
    bad = sorted(set(files) - set(FILES))
    if bad:
        raise ValueError(f"unknown fleet output {bad[0]!r} ({', '.join(FILES)})")
    if opts.urdf and Path(opts.urdf).is_file():
        opts = dataclasses.replace(opts, urdf=str(Path(opts.urdf).resolve()))
    robot(opts)  # a broken URDF, unknown links or bad limits: one error before any task
    return opts, load_urdf(opts.urdf or bundled_urdf()).robot.name


def _failed(bag, out: Path, robot_name, error) -> dict:
    """The record of a task the cluster could not run (its worker died too often, ...)."""
    d = out / bag.name
    d.mkdir(exist_ok=True)
    (d / "error.txt").write_text(error + "\n")
    row = error_row(bag.name, str(bag.path), robot_name, error)
    return dict(name=bag.name, path=str(bag.path), status="error", rows=[row], samples=0)


def _collect(client, bags, out: Path, opts, robot_name, files, progress) -> list[dict]:
    """Submit one task per bag, gather the records as they complete (bag order returned)."""
    distributed = _distributed()
    token = uuid.uuid4().hex[:8]
    futures = {
        client.submit(
            bag_task,
            str(b.path),
            b.name,
            str(out),
            opts,
            robot_name,
            tuple(files),
            key=f"hyperkin-bag-{token}-{b.name}",
            pure=False,
        ): b
        for b in bags
    }
    records = {}
    for fut in distributed.as_completed(futures):
        b = futures[fut]
        try:
            rec = fut.result()
        except Exception as exc:  # KilledWorker, a lost scheduler, ...
            rec = _failed(b, out, robot_name, f"task failed on the cluster: {_one_line(exc)}")
        records[b.name] = rec
        progress.bag_done(rec)
        fut.release()
    return [records[b.name] for b in bags]


def run_fleet(
    paths,
    out,
    opts: AnalyzeOptions | None = None,
    *,
    scheduler=None,
    workers=None,
    files=("bag", "report"),
    overwrite=False,
    progress=True,
    stream=None,
) -> FleetResult:
    """Analyse every bag under ``paths`` into ``out`` on Dask (see the module docstring).

    ``opts``: the analysis options (their out/csv/plot are set per bag from ``files``);
    ``scheduler``: the address of an existing scheduler (else a LocalCluster of ``workers``).
    User mistakes raise ``ValueError`` before any task runs.
    """
    _distributed()  # not installed: the one line saying how to install it, before anything else
    opts, robot_name = _checked(opts, files)
    out = Path(out).resolve()
    bags = discover_bags(paths, exclude=out)
    _prepare_out(out, [b.name for b in bags], overwrite)
    start = time.perf_counter()
    prog = FleetProgress(len(bags), progress, stream)
    with open_client(scheduler, workers) as client:
        records = _collect(client, bags, out, opts, robot_name, files, prog)
        nworkers = len(client.scheduler_info()["workers"])
    shutil.rmtree(out / ".partial", ignore_errors=True)  # attempts of workers that died
    result = FleetResult(bags=records, seconds=time.perf_counter() - start, workers=nworkers)
    result.rows = [r for rec in records for r in rec["rows"]]
    write_summary_csv(result.rows, out / "summary.csv")
    result.outputs["csv"] = str(out / "summary.csv")
    if write_summary_parquet(result.rows, out / "summary.parquet"):
        result.outputs["parquet"] = str(out / "summary.parquet")
    if "report" in files:
        write_report(out / "report.html", records)
        result.outputs["report"] = str(out / "report.html")
    return result


def write_report(path: Path, records) -> None:
    """``DIR/report.html``: the bags ranked by time over the limit, linking to their reports."""
    from .html_report import write_fleet_report

    names = dict(
        duration_s="duration",
        t_max_jerk_s="t_max",
        samples_over_limit="samples_over",
        seconds_over_limit="seconds_over",
    )
    rows = [
        {names.get(k, k): (None if k == "link" and v == "" else v) for k, v in r.items()}
        for rec in records
        for r in rec["rows"]
    ]
    reports = {
        rec["name"]: str(path.parent / rec["name"] / "report.html")
        for rec in records
        if (path.parent / rec["name"] / "report.html").is_file()
    }
    write_fleet_report(path, rows, reports)
