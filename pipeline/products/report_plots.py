"""The report's charts: each a titled picture with units on its axes, and the numbers drawn.

A chart is a ``Figure``: an id (the same in report.html and report.json), a title, the
embedded PNG and the data behind it (JSON-ready), so report.json holds every figure shown.
Horizontal bars carry the radar or pair names on their axis (they never run together) and
legends sit outside the bars.
"""

from __future__ import annotations

import base64
import io
from dataclasses import dataclass, field

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

BEFORE, AFTER = "#c0504d", "#4f81bd"
DPI = 90


@dataclass
class Figure:
    """One picture of the report: ``id`` (unique in a report), title, PNG data URI, its data."""

    id: str
    title: str
    png: str
    data: dict = field(default_factory=dict)
    caption: str = ""

    def to_json(self) -> dict:
        """The figure in report.json: its title, caption and numbers (the picture is in the HTML)."""
        return {"title": self.title, "caption": self.caption, "data": self.data}


def png(fig) -> str:
    """A matplotlib figure as a base64 PNG data URI (the figure is closed)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def before_after_bars(fig_id: str, title: str, labels: list[str], before: list[float], after: list[float],
                      xlabel: str, counts: list[int] | None = None) -> Figure:
    """Horizontal bars, before and after a correction, one pair of bars per label."""
    n = len(labels)
    fig, ax = plt.subplots(figsize=(6.6, 1.2 + 0.42 * n))
    y = np.arange(n)
    ax.barh(y - 0.2, before, 0.4, color=BEFORE, label="before correction")
    ax.barh(y + 0.2, after, 0.4, color=AFTER, label="after correction")
    top = max([v for v in before + after if np.isfinite(v)] or [1.0])
    for yi, b, a in zip(y, before, after):
        for offset, v in ((-0.2, b), (0.2, a)):
            if np.isfinite(v):
                ax.text(v + 0.01 * top, yi + offset, f"{v:.1f}", va="center", fontsize=8)
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlim(0, top * 1.15)
    ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=11)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    data = {"labels": labels, "before": before, "after": after}
    if counts is not None:
        data["n"] = counts
    return Figure(fig_id, title, png(fig), data)


def distance_histogram(before: np.ndarray, after: np.ndarray) -> Figure:
    """The distribution of the synchronised distances before and after a correction."""
    title = "Distance between two radars' positions of the same aircraft"
    fig, ax = plt.subplots(figsize=(6.6, 3.6))
    both = np.concatenate([before, after])
    top = float(np.percentile(both, 99)) if both.size else 1.0
    bins = np.linspace(0, top, 60)
    rms = lambda x: float(np.sqrt(np.mean(x**2))) if x.size else float("nan")  # noqa: E731
    hb, _ = np.histogram(before, bins)
    ha, _ = np.histogram(after, bins)
    ax.hist(before, bins=bins, alpha=0.6, color=BEFORE, label=f"before (RMS {rms(before):.1f} m)")
    ax.hist(after, bins=bins, alpha=0.6, color=AFTER, label=f"after (RMS {rms(after):.1f} m)")
    ax.set_xlabel("distance, m (epochs beyond the 99th percentile not drawn)")
    ax.set_ylabel("epochs")
    ax.set_title(title, fontsize=11)
    ax.legend(fontsize=8)
    data = {"bin_edges_m": bins.round(3).tolist(), "before_counts": hb.tolist(), "after_counts": ha.tolist(),
            "rms_before_m": rms(before), "rms_after_m": rms(after)}
    return Figure("distance_histogram", title, png(fig), data)


def plots_over_time(fig_id: str, counts: dict[str, tuple[list, list]], bin_minutes: int) -> Figure:
    """Accepted plots per radar per time bin: where each radar's data starts, stops or thins."""
    title = f"Accepted plots per radar per {bin_minutes} min (UTC)"
    fig, ax = plt.subplots(figsize=(6.6, 3.4))
    for radar, (times, n) in counts.items():
        ax.step(times, n, where="post", label=radar, linewidth=1.2)
    ax.set_ylabel(f"plots per {bin_minutes} min")
    ax.set_xlabel("time, UTC")
    ax.set_title(title, fontsize=11)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    fig.autofmt_xdate()
    data = {r: {"bin_start": [t.isoformat() for t in times], "plots": n} for r, (times, n) in counts.items()}
    return Figure(fig_id, title, png(fig), data)


def value_bars(fig_id: str, title: str, labels: list[str], values: list[float], xlabel: str,
               errors: list[float] | None = None, reference: float | None = None, reference_label: str = "") -> Figure:
    """Horizontal bars of one value per label (with 1-sd error bars and a reference line if given)."""
    n = len(labels)
    fig, ax = plt.subplots(figsize=(6.6, 1.2 + 0.4 * n))
    y = np.arange(n)
    ax.barh(y, values, 0.6, xerr=errors, color="#7f9fbf", capsize=3)
    if reference is not None:
        ax.axvline(reference, color="black", linestyle="--", linewidth=1, label=reference_label)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    ax.axvline(0, color="#444444", linewidth=0.6)
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel(xlabel)
    ax.set_title(title, fontsize=11)
    data = {"labels": labels, "values": values}
    if errors is not None:
        data["sd"] = errors
    return Figure(fig_id, title, png(fig), data)
