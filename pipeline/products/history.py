"""The report's story across nights: a trend picture per term, a panel per radar with the
estimate of every version at the middle of its window, its +-2 sd band, and the detected
changes (view ``bias_changes``) as vertical lines.

Pure apart from drawing: frames of the views ``bias_history`` and ``bias_changes`` in,
``report_plots.Figure`` objects out (``report.trend_section`` places them).
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.products.report_plots import Figure, plt, png

HISTORY_DAYS = 30  # the trend covers the versions whose window ends this many days before the report's


def trend_figures(history: pl.DataFrame, changes: pl.DataFrame | None) -> list[Figure]:
    """One figure per term of ``history`` (rows of ``bias_history``), its numbers as the figure's data."""
    out = []
    history = history.drop_nulls(["time_from", "time_to", "estimate"])  # a version without a window has no place in time
    if history.height == 0:
        return out
    changes = changes if changes is not None else pl.DataFrame()
    for (term,), part in sorted(history.partition_by("term", as_dict=True).items()):
        radars = sorted(part["radar"].unique())
        unit = part["unit"][0]
        scale, shown = (1000.0, "mdeg") if unit == "deg" else (1.0, unit)
        fig, axes = plt.subplots(len(radars), 1, figsize=(8, 1.3 + 1.5 * len(radars)), sharex=True, squeeze=False)
        data = {}
        for ax, radar in zip(axes[:, 0], radars):
            rows = part.filter(pl.col("radar") == radar).sort("time_from")
            mid = [a + (b - a) / 2 for a, b in zip(rows["time_from"], rows["time_to"])]
            est, sd = rows["estimate"].to_numpy() * scale, rows["sd"].fill_null(0.0).to_numpy() * scale
            ax.fill_between(mid, est - 2 * sd, est + 2 * sd, color="#9bd", alpha=0.6, label="+-2 sd")
            ax.plot(mid, est, "o-", color="#236", ms=3, label="estimate")
            mine = (changes.filter((pl.col("radar") == radar) & (pl.col("term") == term))
                    if changes.height else changes)
            for c in mine.iter_rows(named=True):
                ax.axvline(c["change_time"], color="#c22", lw=1.2)
                ax.annotate(f"{c['delta'] * scale:+.3g}", (c["change_time"], float(np.nanmax(est))), color="#c22", fontsize=8)
            ax.set_ylabel(f"{radar}\n{shown}")
            ax.grid(alpha=0.3)
            data[radar] = {"version": rows["version"].to_list(), "window_middle": [t.isoformat() for t in mid],
                           "estimate": rows["estimate"].to_list(), "sd": rows["sd"].to_list(),
                           "changes": [c["change_time"].isoformat() for c in mine.iter_rows(named=True)]}
        title = f"{term}: estimate per version (window middle), +-2 sd; red: detected changes"
        axes[0, 0].set_title(title, fontsize=11)
        axes[-1, 0].set_xlabel("time, UTC")
        fig.autofmt_xdate()
        out.append(Figure(f"trend_{term}", title, png(fig), {"unit": unit, "by_radar": data}))
    return out
