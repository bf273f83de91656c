"""The report's story across nights: the detected changes (first in the report) and a trend plot
per radar and term (the estimate with a +-2 sd band over the versions, changes marked).

Pure apart from rendering: frames of the views ``bias_history`` and ``bias_changes`` in, HTML
and JSON-ready dictionaries out (report.py places them, run.py reads the views).
"""

from __future__ import annotations

import html

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from pipeline.products.report import _png, _table  # noqa: E402

HISTORY_DAYS = 30  # the trend covers the versions whose window ends this many days before the report's


def changes_html(changes: pl.DataFrame) -> str:
    """The "Detected changes" section: one row per bias_changes row, newest first."""
    if changes.height == 0:
        return "<h2>Detected changes</h2><p>No change in any radar's constants (table bias_changes).</p>"
    rows = [{**r, "change_time": f"{r['change_time']:%Y-%m-%d %H:%M} UTC",
             "delta": f"{r['delta']:+.4g} {r['unit']}", "delta_sd": f"{r['delta_sd']:.2g}",
             "before": f"{r['before']:.4g}", "after": f"{r['after']:.4g}",
             "change_time_sd_s": f"{r['change_time_sd_s']:.0f}", "significance": f"{r['significance']:.1f} / {r['threshold']:.1f}"}
            for r in changes.sort("change_time", descending=True).iter_rows(named=True)]
    return ('<h2>Detected changes</h2><p class="big">A step in a radar\'s constant was found '
            f"{len(rows)} time(s) (table bias_changes):</p>" + _table(rows, [
                ("radar", "radar"), ("term", "term"), ("change_time", "when"), ("change_time_sd_s", "sd s"),
                ("before", "before"), ("after", "after"), ("delta", "step"), ("delta_sd", "sd"),
                ("significance", "z / threshold"), ("detected_in_version", "found by version")]))


def trend_plots(history: pl.DataFrame, changes: pl.DataFrame) -> list[tuple[str, str]]:
    """One picture per term: a panel per radar with the estimate of every version at the middle of
    its window, its +-2 sd band, and the detected changes as vertical lines. (term, PNG data URL)."""
    out = []
    if history.height == 0:
        return out
    for (term,), part in sorted(history.partition_by("term", as_dict=True).items()):
        radars = sorted(part["radar"].unique())
        fig, axes = plt.subplots(len(radars), 1, figsize=(8, 1.9 * len(radars)), sharex=True, squeeze=False)
        unit = part["unit"][0]
        for ax, radar in zip(axes[:, 0], radars):
            rows = part.filter(pl.col("radar") == radar).sort("time_from")
            mid = [a + (b - a) / 2 for a, b in zip(rows["time_from"], rows["time_to"])]
            est, sd = rows["estimate"].to_numpy(), rows["sd"].to_numpy()
            ax.fill_between(mid, est - 2 * sd, est + 2 * sd, color="#9bd", alpha=0.6, label="+-2 sd")
            ax.plot(mid, est, "o-", color="#236", ms=3, label="estimate")
            for c in changes.filter((pl.col("radar") == radar) & (pl.col("term") == term)).iter_rows(named=True):
                ax.axvline(c["change_time"], color="#c22", lw=1.2)
                ax.annotate(f"{c['delta']:+.3g}", (c["change_time"], np.nanmax(est)), color="#c22", fontsize=8)
            ax.set_ylabel(f"{radar}\n{unit}")
            ax.grid(alpha=0.3)
        axes[0, 0].set_title(f"{term}: estimate per version (window middle), +-2 sd; red: detected changes")
        fig.autofmt_xdate()
        out.append((term, _png(fig)))
    return out


def trend_html(plots: list[tuple[str, str]]) -> str:
    """The "Trend" section: the trend pictures."""
    if not plots:
        return ""
    images = "".join(f'<figure><img class="wide" alt="trend of {html.escape(t)}" src="{src}">'
                     f"<figcaption>{html.escape(t)}</figcaption></figure>" for t, src in plots)
    return f"<h2>Trend over the versions</h2><p>View bias_history, the last {HISTORY_DAYS} days.</p>{images}"


def history_figures(history: pl.DataFrame, changes: pl.DataFrame) -> dict:
    """What report.json gets: the changes, and the versions the trend shows."""
    plain = lambda frame: [{k: (v.isoformat() if hasattr(v, "isoformat") else v) for k, v in r.items()}  # noqa: E731
                           for r in frame.to_dicts()]
    return {"changes": plain(changes), "trend_versions": sorted(set(history["version"].to_list()))}
