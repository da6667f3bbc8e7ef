"""The HTML reports (``hyperkin analyze --report``, the fleet's ``report.html``) and their
min/max decimation.

The decimation is checked against a plain loop over buckets; the reports are opened in a real
headless Chromium (Debian's ``/usr/bin/chromium`` driven by playwright, every network request
refused) and checked against the CSV of the same analysis: no console or page errors, the plots
in the DOM with their traces, the table ranked as the CSV says, a screenshot that is not blank.
"""

from __future__ import annotations

import base64
import io
import math
import os
from pathlib import Path
from urllib.parse import unquote, urlparse

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin

from hyperkin_ros import bag as B
from hyperkin_ros.bag.decimate import MinMaxDecimator, decimate
from hyperkin_ros.bag.html_report import seconds_over, write_fleet_report
from hyperkin_ros.cli import main
from hyperkin_ros.kinematics import KinematicModel
from hyperkin_ros.resources import bundled_urdf
from test_bag import multisine, write_bag  # real bags written with rosbags (test/ is on sys.path)

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip
LIMITS = ["--jerk-limit", "2.5", "--link-limit", "iiwa_link_7=18", "--link-limit",
          "iiwa_link_ee=15", "--link-limit", "iiwa_link_1=inf"]  # fmt: skip
N_SAMPLES = 6000  # > 2 * 2000 buckets: the plotted traces are decimated


# --- decimation -----------------------------------------------------------------------------


def reference_minmax(y, block):
    """Per bucket of ``block`` samples: first minimum and last maximum, as sorted indices."""
    keep = set()
    for s in range(0, len(y), block):
        seg = list(y[s : s + block])
        keep.add(s + seg.index(min(seg)))
        keep.add(s + len(seg) - 1 - seg[::-1].index(max(seg)))
    return np.array(sorted(keep), dtype=int)


def test_short_series_come_back_unchanged():
    rng = np.random.default_rng(1)
    for n in (0, 1, 2, 3, 10, 1999, 2000, 2001, 3999, 4000):
        t = np.cumsum(rng.uniform(0.5, 1.5, n))
        y = rng.standard_normal(n)
        y[n // 3 : n // 2] = 0.25  # a flat stretch (ties)
        td, yd = decimate(t, y, buckets=2000)
        assert np.array_equal(td, t) and np.array_equal(yd, y), n
    td, yd = decimate(np.arange(4001.0), np.zeros(4001), buckets=2000)
    assert len(td) < 4001  # just past the bound it decimates


def test_decimation_equals_a_loop_over_buckets_and_is_bounded():
    rng = np.random.default_rng(2)
    for n, buckets in ((4001, 2000), (12345, 100), (100_000, 2000), (7, 2)):
        y = np.round(rng.standard_normal(n), 1)  # many ties
        t = np.arange(n) * 10
        d = MinMaxDecimator(1, n, buckets)
        d.add(t, y[:, None])
        idx = reference_minmax(y, -(-n // buckets))
        td, yd = d.series(0)
        assert len(td) <= 2 * buckets
        np.testing.assert_array_equal(td, t[idx])
        np.testing.assert_array_equal(yd, y[idx])
        td2, yd2 = decimate(t.astype(float) / 10, y, buckets)
        np.testing.assert_array_equal(td2, idx)


def test_streaming_in_any_batches_keeps_peaks_exceedances_and_the_bound():
    rng = np.random.default_rng(3)
    n, buckets, limit = 250_000, 2000, 3.0
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 1_000_000
    y = np.abs(rng.standard_normal((n, 2))) * [1.0, 0.5]
    y[rng.integers(0, n, 300), 0] += 4.0  # short, isolated exceedances
    y[90_000:90_050, 1] = 7.5  # one longer one
    for total in (n, None, n // 10):  # known, unknown, underestimated sample count
        d = MinMaxDecimator(2, total, buckets)
        cuts = np.sort(rng.integers(0, n, 40))
        for a, b in zip(np.r_[0, cuts], np.r_[cuts, n]):
            d.add(t[a:b], y[a:b])
        for c in range(2):
            td, yd = d.series(c)
            assert 0 < len(td) <= 2 * buckets and np.all(np.diff(td) > 0)
            k = (td - t[0]) // 1_000_000  # the kept samples' indices
            np.testing.assert_array_equal(yd, y[k, c])  # real samples, unchanged
            assert yd.max() == y[:, c].max() and yd.min() == y[:, c].min()
            last_max = np.flatnonzero(y[:, c] == y[:, c].max())[-1]
            assert td[np.flatnonzero(yd == yd.max())[-1]] == t[last_max]  # ties: the latest
            # every exceedance interval keeps a point over the limit in its buckets
            ex = np.flatnonzero(np.diff(np.r_[0, (y[:, c] > limit).astype(int), 0]))
            assert len(ex) >= 2
            for a, b in zip(ex[::2], ex[1::2]):
                near = (k > a - d.block) & (k < b - 1 + d.block)
                assert (yd[near] > limit).any(), (total, c, a, b)


def test_bad_bucket_count_is_one_clear_error():
    with pytest.raises(ValueError, match="buckets must be >= 1"):
        MinMaxDecimator(1, 10, 0)


# --- a real browser -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def browser():
    if not os.access(CHROMIUM, os.X_OK):
        pytest.fail(
            f"{CHROMIUM} not found: the report tests need Debian's chromium "
            "(apt-get install chromium; .ci/run installs it)"
        )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield b
        b.close()


def open_page(browser, path):
    """(context, page, problems, refused requests) of ``path`` opened with the network off."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 900})
    refused = []

    def route(r):
        if r.request.url.startswith("file:"):
            r.continue_()
        else:
            refused.append(r.request.url)
            r.abort()

    ctx.route("**/*", route)
    page = ctx.new_page()
    problems = []
    page.on("console", lambda m: problems.append(m.text) if m.type in ("error", "warning") else 0)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(Path(path).resolve().as_uri())
    page.wait_for_selector(".js-plotly-plot .main-svg")
    return ctx, page, problems, refused


def figures(page):
    """{div id: [{name, x, y, n}]} of every plotly figure in the page (the figures' own data;
    arrays plotly sent as typed-array specs decoded)."""
    figs = page.eval_on_selector_all(
        ".js-plotly-plot",
        "els => Object.fromEntries(els.map(e => [e.id, e.data.map(d => "
        "({name: d.name, x: d.x === undefined ? [] : d.x, y: d.y === undefined ? [] : d.y}))]))",
    )
    for fig in figs.values():
        for tr in fig:
            tr["x"], tr["y"] = typed(tr["x"]), typed(tr["y"])
            tr["n"] = len(tr["y"])
    return figs


def typed(a):
    """A plotly data array: a list, or the {dtype, bdata} spec of a typed array."""
    if isinstance(a, dict):
        return np.frombuffer(base64.b64decode(a["bdata"]), dtype=np.dtype(a["dtype"])).tolist()
    return list(a)


def table(page, tid):
    return page.eval_on_selector_all(
        f"#{tid} tbody tr", "rows => rows.map(r => Array.from(r.cells, c => c.innerText))"
    )


def not_blank(png: bytes) -> tuple[int, float]:
    """(distinct colours, pixel standard deviation) of a PNG screenshot."""
    from matplotlib.image import imread

    img = imread(io.BytesIO(png))[..., :3]
    colours = np.unique((img * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    return len(colours), float(img.std())


def read_csv(path):
    """{link: (stamps ns, max jerk, exceeded)} of an analysis CSV."""
    import csv

    out = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            sec, ns = r["stamp"].split(".")
            v = out.setdefault(r["link"], ([], [], []))
            v[0].append(int(sec) * 10**9 + int(ns))
            v[1].append(float(r["max_jerk"]))
            v[2].append(int(r["exceeded"]))
    return {k: tuple(np.array(x) for x in v) for k, v in out.items()}


def csv_speed_acc_maxima(path):
    """{link: (max speed, max acceleration)} over an analysis CSV."""
    import csv

    out = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            sp, ac = out.get(r["link"], (0.0, 0.0))
            out[r["link"]] = (
                max(sp, float(r["max_speed"])),
                max(ac, float(r["max_acceleration"])),
            )
    return out


def runs(ex):
    """[(first, last)] sample indices of the runs of exceeded samples."""
    d = np.diff(np.r_[0, ex.astype(int), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1))


def make_bag(path, n, phase=0.0):
    names = list(KinematicModel.from_urdf(bundled_urdf()).joint_names)
    t, q, dq = multisine(n=n)
    q = q + phase
    rows = ((t[i] + 5, B.encode_joint_jet(int(t[i]), names, q[i], dq[i])) for i in range(n))
    return write_bag(path, StoragePlugin.MCAP, B.JOINT_JET, rows)


@pytest.fixture(scope="module")
def analysed(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    bag = make_bag(d / "run 1", N_SAMPLES)  # a space in the name
    csv, report = d / "run.csv", d / "run.html"
    rc = main(["analyze", str(bag), *LIMITS, "--csv", str(csv), "--report", str(report)])
    assert rc == 0
    return dict(dir=d, bag=bag, csv=read_csv(csv), maxima=csv_speed_acc_maxima(csv), report=report)


def test_bag_report_is_one_self_contained_file(analysed):
    text = analysed["report"].read_text(encoding="utf-8")
    assert text.count("* plotly.js v") == 1  # the library embedded once
    assert "<script src" not in text and "<link " not in text
    assert not [p for p in analysed["dir"].iterdir() if p.name.endswith(".tmp")]


def test_bag_report_renders_in_chromium_as_the_csv_says(analysed, browser):
    csv = analysed["csv"]
    links = list(csv)
    t0 = min(v[0][0] for v in csv.values())
    ctx, page, problems, refused = open_page(browser, analysed["report"])
    try:
        figs = figures(page)
        rows = table(page, "links")
        png = page.screenshot(full_page=True)
        blank = page.context.new_page()
        blank.set_content("<html><body></body></html>")
        blank_png = blank.screenshot()
    finally:
        ctx.close()
    assert problems == [] and refused == []
    assert list(figs) == ["fig-jerk", "fig-speed", "fig-acceleration"]
    for fid, fig in figs.items():
        names = [tr["name"] for tr in fig]
        q = fid.split("-")[1]
        assert [n for n in names if n in links] == links and f"peak {q}" in names
    jerk = {tr["name"]: tr for tr in figs["fig-jerk"]}
    for link, (t, j, ex) in csv.items():
        tr = jerk[link]
        assert tr["n"] <= 4000 < len(t)  # decimated, bounded
        assert max(tr["y"]) == j.max()  # the peak survives, exactly
        assert np.isin(tr["y"], j).all()  # only real samples
        assert (f"{link} limit" in jerk) == (link != "iiwa_link_1")
        assert (f"{link} over its limit" in jerk) == bool(ex.any())
    peaks = jerk["peak jerk"]
    for x, name in zip(peaks["x"], links):
        t, j, _ = csv[name]
        assert x == pytest.approx((t[np.argmax(j)] - t0) * 1e-9, abs=1e-9)
    # the table: ranked by peak jerk as the CSV says, with the peak's time and samples over
    order = sorted(links, key=lambda k: -csv[k][1].max())
    assert [r[1] for r in rows] == order and [r[0] for r in rows] == [
        str(i) for i in range(1, len(links) + 1)
    ]
    top, (t, j, ex) = rows[0], csv[order[0]]
    assert float(top[2]) == pytest.approx(j.max(), rel=1e-5)
    assert float(top[3]) == pytest.approx((t[np.argmax(j)] - t0) * 1e-9, abs=1e-4)
    assert [int(r[6]) for r in rows] == [int(csv[k][2].sum()) for k in order]
    for r, k in zip(rows, order):  # ranges and time over (each run + one mean period), maxima
        t, _, ex = csv[k]
        period = (t[-1] - t[0]) * 1e-9 / (len(t) - 1)
        over = sum((t[b] - t[a]) * 1e-9 + period for a, b in runs(ex))
        assert int(r[5]) == len(runs(ex)) and float(r[7]) == pytest.approx(over, abs=1e-4)
        assert [float(r[8]), float(r[10])] == pytest.approx(analysed["maxima"][k], rel=1e-5)
    assert sum(int(r[5]) > 0 for r in rows) >= 3 and any(int(r[5]) > 1 for r in rows)
    speed_peaks = {tr["name"]: tr for tr in figs["fig-speed"]}["peak speed"]["y"]
    assert speed_peaks == [analysed["maxima"][k][0] for k in links]
    colours, std = not_blank(png)
    assert colours > 200 and std > 0.05, (colours, std)
    assert not_blank(blank_png)[0] == 1  # the check can fail: a blank page has one colour


def test_seconds_over_adds_each_range_and_one_period():
    from hyperkin_ros.bag.summary import LinkStats

    s = LinkStats(violations=[(0, 2_000_000, 3, 5.0), (10_000_000, 10_000_000, 1, 4.0)])
    assert seconds_over(s, 1e-3) == pytest.approx(0.002 + 0.001 + 0.001, abs=1e-15)


def test_report_path_mistakes_are_one_line(analysed, tmp_path, capsys):
    cases = (
        (tmp_path / "no" / "r.html", "cannot write report", "no folder"),
        (tmp_path, f"--report {str(tmp_path)!r}", "is a directory; give a file name"),
    )
    for target, what, why in cases:
        rc = main(["analyze", str(analysed["bag"]), "--report", str(target)])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and what in err[0] and why in err[0], err


def test_a_failed_write_keeps_the_old_report_and_leaves_no_temporary(tmp_path, monkeypatch):
    from hyperkin_ros.bag import html_report

    path = tmp_path / "report.html"
    path.write_text("old")
    rows = [dict(bag="a", link="l", max_jerk=1.0, seconds_over=0.0, status="ok")]

    def refuse(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(html_report.os, "replace", refuse)
    with pytest.raises(ValueError, match=r"cannot write report .*: No space left on device$"):
        write_fleet_report(path, rows)
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["report.html"]
    monkeypatch.undo()
    write_fleet_report(path, rows)
    assert '<table id="bags">' in path.read_text() and len(list(tmp_path.iterdir())) == 1


# --- the fleet report -----------------------------------------------------------------------


def fleet_rows(out, bag, name):
    """The fleet summary's rows of one bag (as hyperkin fleet writes them), from analyze."""
    report = out / name / "report.html"
    report.parent.mkdir(parents=True)
    limits = {"jerk_limit": 2.5, "link_jerk": {"iiwa_link_7": 18.0, "iiwa_link_ee": 15.0}}
    s = B.analyze_bag(bag, report=str(report), **limits)
    t0, dur = s.first_stamp, (s.last_stamp - s.first_stamp) * 1e-9
    period = dur / (s.analysed - 1)
    return [
        dict(bag=name, robot="iiwa7", link=k, samples=s.analysed, duration=dur,
             max_jerk=v.max_jerk, t_max=(v.t_jerk - t0) * 1e-9,
             samples_over=v.exceeded_samples, seconds_over=seconds_over(v, period),
             status="ok", error=None, report=str(report))
        for k, v in s.links.items()
    ]  # fmt: skip


def test_fleet_report_ranks_bags_and_links_to_their_pages(tmp_path, browser):
    out = tmp_path / "fleet"
    rows = []
    for i, (n, phase) in enumerate(((400, 0.0), (900, 0.4), (650, -0.3))):
        rows += fleet_rows(out, make_bag(tmp_path / f"b{i}", n, phase), f"bag {i}")
    broken = dict(bag="broken", robot=None, link=None, samples=0, duration=None, max_jerk=None,
                  t_max=None, samples_over=0, seconds_over=None, status="error",
                  error="cannot read bag: File end magic is invalid")  # fmt: skip
    rows.append(broken)
    write_fleet_report(out / "report.html", rows)
    over = {}
    for r in rows:
        over[r["bag"]] = max(over.get(r["bag"], 0.0), r["seconds_over"] or 0.0)
    expected = sorted(over, key=lambda b: -over[b])
    assert len(set(over.values())) == 4  # a strict ranking
    ctx, page, problems, refused = open_page(browser, out / "report.html")
    try:
        figs = figures(page)
        ranked = table(page, "bags")
        hrefs = page.eval_on_selector_all("#bags a", "as => as.map(a => [a.innerText, a.href])")
        raw = page.eval_on_selector_all("#bags a", "as => as.map(a => a.getAttribute('href'))")
        png = page.screenshot(full_page=True)
        page.click("#bags a >> nth=0")
        page.wait_for_selector(".js-plotly-plot .main-svg")
        landed, landed_figs = page.title(), len(page.query_selector_all(".js-plotly-plot"))
    finally:
        ctx.close()
    assert problems == [] and refused == []
    assert list(figs) == ["fig-fleet-over", "fig-fleet-jerk"]
    assert figs["fig-fleet-over"][0]["x"] == expected
    assert figs["fig-fleet-over"][0]["y"][:3] == pytest.approx([over[b] for b in expected[:3]])
    assert [r[1] for r in ranked] == expected and "File end magic" in ranked[-1][-1]
    assert ranked[-1][6] == ranked[-1][7] == "-"  # the failed bag has no numbers
    summed = {b: sum(r["samples_over"] for r in rows if r["bag"] == b) for b in expected[:3]}
    assert [int(r[7]) for r in ranked[:3]] == [summed[b] for b in expected[:3]]
    assert [float(r[6]) for r in ranked[:3]] == pytest.approx(
        [over[b] for b in expected[:3]], abs=1e-4
    )
    assert [h[0] for h in hrefs] == [b for b in expected if b != "broken"]
    assert all(not h.startswith(("/", "file:")) for h in raw)  # relative links
    for name, href in hrefs:
        target = Path(unquote(urlparse(href).path))
        assert target == (out / name / "report.html").resolve() and target.is_file()
    assert landed == f"hyperkin analysis of b{expected[0].split()[-1]}" and landed_figs == 3
    colours, std = not_blank(png)
    assert colours > 50 and std > 0.05, (colours, std)
    assert not math.isnan(std)
