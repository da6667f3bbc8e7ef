"""Self-contained HTML reports (plotly.js embedded once; no network needed to open them).

* :func:`write_bag_report` -- one analysis (``hyperkin analyze BAG --report run.html``): per-link
  jerk bound, speed and acceleration against time (the jerk limits drawn, the ranges over a
  limit shaded, each link's peak marked) and the links ranked by peak jerk.
* :func:`write_fleet_report` -- a fleet (``DIR/report.html``): the bags ranked by time over the
  limit, each linking to its own page.

Long runs are plotted min/max-decimated (:mod:`.decimate`): every peak and every range over a
limit stays visible.  Files are written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import html
import math
import os
import tempfile
from pathlib import Path
from urllib.parse import quote

import numpy as np

from .decimate import BUCKETS, MinMaxDecimator

QUANTITIES = (  # (key, y axis title, figure id)
    ("jerk", "jerk bound over link geometry [m/s³]", "fig-jerk"),
    ("speed", "speed bound [m/s]", "fig-speed"),
    ("acceleration", "acceleration bound [m/s²]", "fig-acceleration"),
)
CSS = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f0f0f0; } td.name { text-align: left; }
tr.over td { background: #fde8e8; } .err { color: #a00; }
dl { display: grid; grid-template-columns: max-content auto; gap: 0.1em 1em; }
dt { font-weight: bold; } .fig { margin: 1em 0; }
"""


class ReportTraces:
    """Decimated per-link speed, acceleration and jerk of one analysis (bounded memory)."""

    def __init__(self, links: int, total: int | None = None, buckets: int = BUCKETS):
        self.links = int(links)
        self.dec = MinMaxDecimator(3 * self.links, total, buckets)

    def add(self, r) -> None:
        """One batch of Results (stamps ``r.t``, outputs ``r.out``)."""
        o = r.out
        self.dec.add(r.t, np.hstack([o.max_jerk, o.max_speed, o.max_acceleration]))

    def series(self, quantity: str, link: int):
        """(stamps ns, values) of one link's ``quantity`` (jerk, speed or acceleration)."""
        q = [k for k, _, _ in QUANTITIES].index(quantity)
        return self.dec.series(q * self.links + link)


def report_traces(path, links: int, total: int | None = None) -> ReportTraces:
    """:class:`ReportTraces` for a report to be written at ``path``, checked to be writable
    first (ValueError naming the problem)."""
    p = Path(path)
    folder = p.parent if str(p.parent) else Path(".")
    if p.is_dir():
        raise ValueError(f"cannot write report {str(path)!r}: it is a directory")
    if not folder.is_dir():
        raise ValueError(f"cannot write report {str(path)!r}: no folder {str(folder)!r}")
    if not os.access(folder, os.W_OK):
        raise ValueError(f"cannot write report {str(path)!r}: folder not writable")
    return ReportTraces(links, total)


def seconds_over(stats, period: float) -> float:
    """Time a link spent over its limit (s): each range from its first to its last exceeded
    stamp, plus one sample ``period`` (s), summed."""
    return sum((b - a) * 1e-9 + period for a, b, _, _ in stats.violations)


def _period(summary) -> float:
    if summary.first_stamp is None or summary.analysed < 2:
        return 0.0
    return (summary.last_stamp - summary.first_stamp) * 1e-9 / (summary.analysed - 1)


def write_bag_report(path, summary, traces: ReportTraces, link_names, limits, bag=None) -> None:
    """The HTML report of one analysis: ``summary`` (:class:`AnalysisSummary`, its ranges
    closed), ``traces`` fed every batch, links and jerk limits (m/s³, inf: none) in column
    order, ``bag`` the analysed path (for the title)."""
    link_names = list(link_names)
    limits = [float(x) for x in limits]
    t0 = summary.first_stamp or 0
    title = f"hyperkin analysis of {Path(str(bag)).name}" if bag else "hyperkin analysis"
    figs = [
        _quantity_figure(q, ytitle, summary, traces, link_names, limits, t0)
        for q, ytitle, _ in QUANTITIES
    ]
    body = [f"<h1>{_e(title)}</h1>", _bag_facts(summary, bag)]
    body += _figure_divs(figs, [fid for _, _, fid in QUANTITIES])
    body += ["<h2>Links ranked by peak jerk</h2>", _link_table(summary, limits, link_names)]
    _write_html(path, title, body)


def _quantity_figure(q, ytitle, summary, traces, link_names, limits, t0):
    """One quantity against time: per link its trace, jerk limit (dashed) and ranges over the
    limit (shaded), grouped with the link in the legend; each link's peak marked."""
    import plotly.graph_objects as go
    from plotly.colors import qualitative

    fig = go.Figure()
    end = ((summary.last_stamp or t0) - t0) * 1e-9
    peaks = ([], [], [])
    for i, name in enumerate(link_names):
        s = summary.links[name]
        t, v = traces.series(q, i)
        limit = limits[i] if q == "jerk" else math.inf
        colour = qualitative.Plotly[i % len(qualitative.Plotly)]
        for tr in _link_traces(name, colour, (t - t0) * 1e-9, v, limit, s, t0, end):
            fig.add_trace(tr)
        if getattr(s, f"t_{q}") is not None:
            peaks[0].append((getattr(s, f"t_{q}") - t0) * 1e-9)
            peaks[1].append(getattr(s, f"max_{q}"))
            peaks[2].append(name)
    fig.add_trace(
        go.Scatter(
            x=peaks[0],
            y=peaks[1],
            text=peaks[2],
            name=f"peak {q}",
            yaxis="y2",
            mode="markers",
            marker=dict(symbol="x", size=8, color="black"),
            hovertemplate="%{text}: %{y:.4g} at %{x:.4f} s<extra></extra>",
        )
    )
    fig.update_layout(
        title=f"per-link {q} bound against time (shaded: over the jerk limit)",
        xaxis=dict(title="time since first sample [s]", range=[0, end] if end > 0 else None),
        # the shading on the (hidden) base axis, below the lines on the overlaid one
        yaxis=dict(range=[0, 1], visible=False, fixedrange=True),
        yaxis2=dict(title=ytitle, overlaying="y", side="left", tickmode="auto"),
        height=430,
        margin=dict(l=60, r=20, t=50, b=50),
        legend=dict(font=dict(size=10)),
    )
    return fig


def _link_traces(name, colour, x, y, limit, stats, t0, end) -> list:
    """A link's line, its limit (when finite) and its shaded ranges over the limit, one legend
    group."""
    import plotly.graph_objects as go
    from plotly.colors import hex_to_rgb

    line = dict(color=colour, width=1)
    out = [go.Scatter(x=x, y=y, name=name, mode="lines", legendgroup=name, line=line, yaxis="y2")]
    group = dict(legendgroup=name, showlegend=False)
    if math.isfinite(limit):
        out.append(
            go.Scatter(x=[0.0, end], y=[limit] * 2, name=f"{name} limit", mode="lines",
                       line=dict(line, dash="dash"), yaxis="y2", **group)
        )  # fmt: skip
    xs, ys = [], []
    for a, b in _shaded_ranges(stats.violations, t0, end / BUCKETS):
        xs += [a, a, b, b, a, None]
        ys += [0, 1, 1, 0, 0, None]
    if xs:
        fill = "rgba({}, {}, {}, 0.15)".format(*hex_to_rgb(colour))
        out.append(
            go.Scatter(x=xs, y=ys, yaxis="y", fill="toself", fillcolor=fill, mode="none",
                       name=f"{name} over its limit", hoverinfo="skip", **group)
        )  # fmt: skip
    return out


def _shaded_ranges(violations, t0, px) -> list:
    """A link's ranges over its limit (s since ``t0``), merged where closer than a plotting
    bucket ``px`` (s) and at least ``px`` wide, so that each stays visible."""
    out = []
    for a, b, _, _ in violations:
        a, b = (a - t0) * 1e-9, (b - t0) * 1e-9
        if b - a < px:
            c = (a + b) / 2
            a, b = c - px / 2, c + px / 2
        if out and a <= out[-1][1] + px:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return out


def _bag_facts(summary, bag) -> str:
    dur = (
        "-"
        if summary.first_stamp is None
        else f"{(summary.last_stamp - summary.first_stamp) * 1e-9:.3f} s"
    )
    skipped = ", ".join(f"{k}: {v}" for k, v in sorted(summary.skipped.items())) or "0"
    over = sum(1 for s in summary.links.values() if s.violations)
    facts = [
        ("bag", str(bag) if bag else "-"),
        ("topic", f"{summary.topic} [{summary.msgtype}]"),
        ("derivatives", f"order {summary.order}, {summary.estimator}"),
        ("messages", f"{summary.messages}, analysed {summary.analysed}, skipped {skipped}"),
        ("duration", dur),
        ("links over their limit", f"{over} of {len(summary.links)}"),
    ]
    rows = "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in facts)
    return f"<dl>{rows}</dl>"


def _link_table(summary, limits, link_names) -> str:
    t0, period = summary.first_stamp or 0, _period(summary)
    lim = dict(zip(link_names, limits))
    order = sorted(link_names, key=lambda n: (-summary.links[n].max_jerk, n))
    head = (
        "rank", "link", "max jerk [m/s³]", "at [s]", "limit [m/s³]", "ranges over",
        "samples over", "time over [s]", "max speed [m/s]", "at [s]", "max acc. [m/s²]", "at [s]",
    )  # fmt: skip
    rows = []
    for k, n in enumerate(order, 1):
        s = summary.links[n]

        def at(t):
            return "-" if t is None else f"{(t - t0) * 1e-9:.4f}"

        cells = [
            str(k), _e(n), f"{s.max_jerk:.6g}", at(s.t_jerk),
            f"{lim[n]:.6g}" if math.isfinite(lim[n]) else "none", str(len(s.violations)),
            str(s.exceeded_samples), f"{seconds_over(s, period):.4f}", f"{s.max_speed:.6g}",
            at(s.t_speed), f"{s.max_acceleration:.6g}", at(s.t_acceleration),
        ]  # fmt: skip
        rows.append(_row(cells, over=bool(s.violations), name_col=1))
    return _table("links", head, rows)


def write_fleet_report(path, rows, reports=None, title="hyperkin fleet report") -> None:
    """The HTML report of a fleet: the bags ranked by time over the limit, linking to their
    pages.

    ``rows``: one mapping per bag and link with the keys of the fleet summary -- ``bag``,
    ``robot``, ``link``, ``samples``, ``duration`` (s), ``max_jerk`` (m/s³), ``t_max`` (s since
    the bag's first sample), ``samples_over``, ``seconds_over`` (s), ``status``, ``error`` --
    and optionally ``report``: the path of that bag's own report (e.g.
    ``DIR/<bag>/report.html``); a failed bag may be one row with ``link`` and the numbers None.
    ``reports``: ``{bag: report path}``, for rows without ``report``.  Links are relative to
    ``path``'s folder.  A bag ranks by its worst link's ``seconds_over``, then ``max_jerk``.
    """
    bags = _fleet_bags(rows, reports or {})
    ranked = sorted(bags.values(), key=lambda b: (-b["over"], -b["jerk"], b["bag"]))
    base = Path(path).resolve().parent
    figs = _fleet_figures(ranked)
    body = [f"<h1>{_e(title)}</h1>", _fleet_facts(ranked)]
    body += _figure_divs(figs, ["fig-fleet-over", "fig-fleet-jerk"])
    body += ["<h2>Bags ranked by time over the limit</h2>", _bag_table(ranked, base)]
    body += ["<h2>Every bag and link</h2>", _fleet_link_table(rows)]
    _write_html(path, title, body)


def _num(x, default=math.nan) -> float:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return default
    return x if math.isfinite(x) else default


def _fleet_bags(rows, reports) -> dict:
    bags = {}
    for r in rows:
        name = str(r.get("bag"))
        b = bags.setdefault(
            name,
            dict(bag=name, robot=r.get("robot"), status=set(), errors=[], links=0, samples=0,
                 duration=math.nan, over=0.0, samples_over=0, jerk=-math.inf, link=None,
                 t_max=math.nan, report=reports.get(r.get("bag"), reports.get(name))),
        )  # fmt: skip
        if r.get("status"):
            b["status"].add(str(r["status"]))
        if r.get("error") and str(r["error"]) not in b["errors"]:
            b["errors"].append(str(r["error"]))
        if r.get("report"):
            b["report"] = r["report"]
        b["samples"] = max(b["samples"], int(_num(r.get("samples"), 0)))
        if math.isfinite(_num(r.get("duration"))):
            b["duration"] = _num(r.get("duration"))
        b["over"] = max(b["over"], _num(r.get("seconds_over"), 0.0))
        b["samples_over"] += int(_num(r.get("samples_over"), 0))
        if r.get("link") is not None:
            b["links"] += 1
            j = _num(r.get("max_jerk"), -math.inf)
            if j > b["jerk"]:
                b["jerk"], b["link"], b["t_max"] = j, r.get("link"), _num(r.get("t_max"))
    return bags


def _fleet_figures(ranked):
    import plotly.graph_objects as go

    names = [b["bag"] for b in ranked]
    over = go.Figure(
        go.Bar(x=names, y=[b["over"] for b in ranked], name="seconds over the limit",
               marker_color="#d62728")
    )  # fmt: skip
    over.update_layout(title="time over the limit (worst link) per bag", yaxis_title="s")
    jerk = go.Figure(
        go.Bar(x=names, y=[b["jerk"] if b["link"] else None for b in ranked], name="max jerk",
               text=[b["link"] or "" for b in ranked], marker_color="#1f77b4")
    )  # fmt: skip
    jerk.update_layout(title="peak jerk bound per bag (its link)", yaxis_title="m/s³")
    for f in (over, jerk):
        f.update_layout(height=380, showlegend=True, margin=dict(l=60, r=20, t=50, b=80))
    return [over, jerk]


def _fleet_facts(ranked) -> str:
    failed = sum(1 for b in ranked if b["errors"] or b["status"] - {"ok", "truncated"})
    facts = [
        ("bags", str(len(ranked))),
        ("bags over the limit", str(sum(1 for b in ranked if b["over"] > 0))),
        ("bags with an error", str(failed)),
        ("samples", str(sum(b["samples"] for b in ranked))),
    ]
    return "<dl>" + "".join(f"<dt>{_e(k)}</dt><dd>{_e(v)}</dd>" for k, v in facts) + "</dl>"


def _bag_table(ranked, base: Path) -> str:
    head = ("rank", "bag", "robot", "status", "samples", "duration [s]", "time over [s]",
            "samples over (all links)", "worst link", "max jerk [m/s³]", "at [s]",
            "error")  # fmt: skip
    rows = []
    for k, b in enumerate(ranked, 1):
        name = _e(b["bag"])
        if b["report"]:
            href = quote(Path(os.path.relpath(Path(b["report"]).resolve(), base)).as_posix())
            name = f'<a href="{_e(href)}">{name}</a>'
        cells = [
            str(k), name, _e(b["robot"] or "-"), _e(", ".join(sorted(b["status"])) or "-"),
            str(b["samples"]), _f(b["duration"], ".3f"),
            f"{b['over']:.4f}" if b["links"] else "-",
            str(b["samples_over"]) if b["links"] else "-", _e(b["link"] or "-"),
            _f(b["jerk"] if b["link"] else math.nan, ".6g"), _f(b["t_max"], ".4f"),
            f'<span class="err">{_e("; ".join(b["errors"]))}</span>' if b["errors"] else "",
        ]  # fmt: skip
        rows.append(_row(cells, over=b["over"] > 0, name_col=1))
    return _table("bags", head, rows)


def _fleet_link_table(rows) -> str:
    keys = ("bag", "robot", "link", "samples", "duration", "max_jerk", "t_max",
            "samples_over", "seconds_over", "status", "error")  # fmt: skip
    out = []
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k)
            cells.append(_e("-" if v is None else f"{v:.6g}" if isinstance(v, float) else v))
        out.append(_row(cells, over=_num(r.get("seconds_over"), 0) > 0, name_col=0))
    return "<details><summary>table</summary>" + _table("fleet-links", keys, out) + "</details>"


def _f(x, fmt) -> str:
    return format(x, fmt) if math.isfinite(_num(x)) else "-"


def _e(x) -> str:
    return html.escape(str(x))


def _row(cells, over: bool, name_col: int) -> str:
    tds = "".join(
        f'<td class="name">{c}</td>' if i == name_col else f"<td>{c}</td>"
        for i, c in enumerate(cells)
    )
    return f'<tr class="over">{tds}</tr>' if over else f"<tr>{tds}</tr>"


def _table(tid, head, rows) -> str:
    th = "".join(f"<th>{_e(h)}</th>" for h in head)
    return f'<table id="{tid}"><thead><tr>{th}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def _figure_divs(figs, ids) -> list[str]:
    """Each figure as a div; plotly.js embedded once, with the first."""
    import plotly.io as pio

    config = {"displaylogo": False, "responsive": True}
    return [
        '<div class="fig">'
        + pio.to_html(f, config=config, include_plotlyjs=(k == 0), full_html=False, div_id=i)
        + "</div>"
        for k, (f, i) in enumerate(zip(figs, ids))
    ]


def _write_html(path, title, body) -> None:
    """``body`` (HTML fragments) as a page at ``path``, via a temporary name in its folder."""
    path = Path(path)
    page = (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{CSS}</style></head><body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise ValueError(f"cannot write report {str(path)!r}: {exc.strerror}") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(page)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException as exc:
        os.unlink(tmp)
        if isinstance(exc, OSError):
            raise ValueError(f"cannot write report {str(path)!r}: {exc.strerror}") from None
        raise
