"""Outputs for people: the CSV (one row per sample and link), the PNG plot, the progress bar, stage
timers."""

from __future__ import annotations

import math
import sys
import time
from contextlib import contextmanager

import numpy as np

CSV_HEADER = "stamp,link,max_speed,max_acceleration,max_jerk,max_jerk_sigma,limit,exceeded\n"


class StageTimer:
    """Wall time per named stage, added up into ``timings`` (s)."""

    def __init__(self, timings: dict):
        self.timings = timings

    @contextmanager
    def __call__(self, name: str):
        s = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - s


class Progress:
    """A progress bar on stderr (only when ``enabled``), at most 5 updates per second."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled, self.last, self.done = max(total, 1), enabled, 0.0, 0

    def update(self, messages: int, force=False) -> None:
        self.done += messages
        if not self.enabled:
            return
        now = time.monotonic()
        if not force and now - self.last < 0.2:
            return
        self.last = now
        frac = min(self.done / self.total, 1.0)
        sys.stderr.write(
            f"\ranalyze [{'#' * int(30 * frac):<30}] {100 * frac:5.1f}% {self.done}/{self.total}"
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            self.update(0, force=True)
            sys.stderr.write("\n")
            sys.stderr.flush()


class CsvOutput:
    """The CSV file: stamp (s), link, max speed (m/s), acceleration (m/s²), jerk (m/s³), the jerk's
    1σ ``max_jerk_sigma`` (m/s³; 0 for exact JointJet input and fits without σ), limit (empty:
    none), exceeded (0/1, at the analysis's limit confidence)."""

    def __init__(self, path: str, links, limits):
        try:
            self.f = open(path, "w", newline="")
        except OSError as exc:
            raise ValueError(f"cannot write CSV {path!r}: {exc.strerror}") from None
        self.f.write(CSV_HEADER)
        self.links = links
        self.lim = [
            "" if not math.isfinite(x) else repr(float(x)) for x in np.asarray(limits).tolist()
        ]

    def write(self, r) -> None:
        stamps = [
            f"{a}.{b:09d}"
            for a, b in zip((r.t // 1_000_000_000).tolist(), (r.t % 1_000_000_000).tolist())
        ]
        o = r.out
        sp, ac, je, sg, exc = (
            o.max_speed.tolist(),
            o.max_acceleration.tolist(),
            o.max_jerk.tolist(),
            o.max_jerk_sigma.tolist(),
            o.exceeded.tolist(),
        )
        rows = []
        for k, st in enumerate(stamps):
            s_k, a_k, j_k, g_k, e_k = sp[k], ac[k], je[k], sg[k], exc[k]
            for i, name in enumerate(self.links):
                rows.append(
                    f"{st},{name},{s_k[i]!r},{a_k[i]!r},{j_k[i]!r},{g_k[i]!r},{self.lim[i]},"
                    f"{int(e_k[i])}\n"
                )
        self.f.writelines(rows)

    def close(self, ok: bool = True) -> None:
        self.f.close()


class JerkEnvelope:
    """Bounded-memory per-link jerk envelope for the plot: the max per block of samples."""

    def __init__(self, total: int, bins: int = 4000):
        self.block = max(1, -(-total // bins))
        self.t, self.v = [], []
        self.acc_t, self.acc_v, self.acc_n = None, None, 0

    def add(self, t, jerk) -> None:
        i, m = 0, len(t)
        while i < m:
            if self.acc_n == 0:
                self.acc_t, self.acc_v = t[i], np.full(jerk.shape[1], -np.inf)
            take = min(self.block - self.acc_n, m - i)
            self.acc_v = np.maximum(self.acc_v, jerk[i : i + take].max(axis=0))
            self.acc_n += take
            i += take
            if self.acc_n == self.block:
                self.flush()

    def flush(self) -> None:
        if self.acc_n:
            self.t.append(self.acc_t)
            self.v.append(self.acc_v)
            self.acc_n = 0


def write_plot(path, env: JerkEnvelope, summary, link_names, limits) -> None:
    """PNG of the per-link jerk bound against time, limits dashed, ranges over them shaded."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    env.flush()
    fig, ax = plt.subplots(figsize=(11, 5.5), dpi=100)
    t0 = summary.first_stamp or 0
    if env.t:
        t = (np.asarray(env.t) - t0) * 1e-9
        v = np.asarray(env.v)
        for i, name in enumerate(link_names):
            (line,) = ax.plot(t, v[:, i], lw=1.0, label=name)
            if math.isfinite(limits[i]):
                ax.axhline(limits[i], color=line.get_color(), ls="--", lw=0.8)
    drawn = False
    for s in summary.links.values():
        for a, b, k, peak in s.violations:
            ax.axvspan(
                (a - t0) * 1e-9,
                max((b - t0) * 1e-9, (a - t0) * 1e-9 + 1e-3),
                color="red",
                alpha=0.15,
                label=None if drawn else "limit exceeded",
            )
            ax.plot([(a - t0) * 1e-9], [peak], "rx")
            drawn = True
    ax.set_xlabel("time since first sample [s]")
    ax.set_ylabel("jerk bound over link geometry [m/s³]")
    ax.set_title(f"per-link jerk bound ({summary.topic}, {summary.analysed} samples)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, ncol=2, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, format="png")
    plt.close(fig)
