"""The report of a version: one self-contained HTML file (pictures embedded) and its figures as JSON.

Pure apart from rendering: takes frames and dictionaries, returns the HTML text and the
JSON-ready dictionary; run.py writes them.
"""

from __future__ import annotations

import base64
import html
import io
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import polars as pl  # noqa: E402

from pipeline.grid import cell_centres, parse_cells  # noqa: E402


def _png(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def field_maps(field: pl.DataFrame, sites_enu: dict[str, tuple[float, float]], cell_size_m: float) -> list[tuple[str, str]]:
    """Per radar: the shift at each supported cell centre as an arrow, coloured by its size."""
    out = []
    east, north = cell_centres(*parse_cells(field["cell"]), cell_size_m)
    f = field.with_columns(pl.Series("e_km", east / 1000), pl.Series("n_km", north / 1000))
    for radar in sorted(f["radar"].unique().to_list()):
        g = f.filter(pl.col("radar") == radar)
        fig, ax = plt.subplots(figsize=(6.4, 5.6))
        size = np.hypot(g["shift_east_m"].to_numpy(), g["shift_north_m"].to_numpy())
        ax.scatter(g["e_km"], g["n_km"], s=(cell_size_m / 1000) ** 2 / 4, marker="s", color="#e8eef7", zorder=0,
                   label="cells with support")
        q = ax.quiver(g["e_km"], g["n_km"], g["shift_east_m"], g["shift_north_m"], size, cmap="viridis", zorder=2)
        q.set_clim(0.0, float(np.percentile(size, 98)) if size.size else 1.0)  # a few thin cells must not set the scale
        fig.colorbar(q, ax=ax, label="shift, m (measured minus true)")
        for name, (e, n) in sites_enu.items():
            ax.plot(e / 1000, n / 1000, "^", color="red" if name == radar else "black", markersize=9, zorder=3)
            ax.annotate(name, (e / 1000, n / 1000), textcoords="offset points", xytext=(5, 5), fontsize=9)
        ax.set_xlabel("east, km (network frame)")
        ax.set_ylabel("north, km")
        ax.set_title(f"{radar}: bias field ({g.height} cells)")
        ax.set_aspect("equal")
        ax.legend(loc="lower left", fontsize=8)
        out.append((radar, _png(fig)))
    return out


def distance_histogram(before: np.ndarray, after: np.ndarray) -> str:
    """The histogram of synchronised distances before and after, as a base64 PNG."""
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    top = np.percentile(np.concatenate([before, after]), 99) if before.size + after.size else 1.0
    bins = np.linspace(0, top, 60)
    ax.hist(before, bins=bins, alpha=0.6, label=f"before (RMS {np.sqrt(np.mean(before ** 2)):.0f} m)")
    ax.hist(after, bins=bins, alpha=0.6, label=f"after (RMS {np.sqrt(np.mean(after ** 2)):.0f} m)")
    ax.set_xlabel("distance between two radars' synchronised positions, m")
    ax.set_ylabel("epochs")
    ax.legend()
    return _png(fig)


def pair_bars(per_pair_before: list[dict], per_pair_after: list[dict]) -> str:
    """Bars of the RMS distance per radar pair before and after, as a base64 PNG."""
    labels = [f"{p['radar_a']}-{p['radar_b']}" for p in per_pair_before]
    after = {(p["radar_a"], p["radar_b"]): p["rms_m"] for p in per_pair_after}
    x = np.arange(len(labels))
    fig, ax = plt.subplots(figsize=(6.4, 3.2))
    ax.bar(x - 0.2, [p["rms_m"] for p in per_pair_before], 0.4, label="before")
    ax.bar(x + 0.2, [after.get((p["radar_a"], p["radar_b"]), math.nan) for p in per_pair_before], 0.4, label="after")
    ax.set_xticks(x, labels)
    ax.set_ylabel("RMS distance, m")
    ax.legend()
    return _png(fig)


def height_offset_map(offsets: pl.DataFrame) -> str:
    """Each encounter's fitted height offset (true height minus pressure altitude) at its mean position,
    as a base64 PNG: the day's weather as the radars saw it."""
    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    sc = ax.scatter(offsets["mean_lon_deg"], offsets["mean_lat_deg"], c=offsets["offset_m"], cmap="coolwarm", s=18)
    fig.colorbar(sc, ax=ax, label="true height minus pressure altitude, m")
    ax.set_xlabel("longitude, deg")
    ax.set_ylabel("latitude, deg")
    ax.set_title("fitted height offsets per encounter")
    return _png(fig)


def _table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label in columns)
    body = []
    for row in rows:
        cells = []
        for key, _ in columns:
            value = row.get(key)
            cells.append(f"<td>{'-' if value is None else (f'{value:.4g}' if isinstance(value, float) else html.escape(str(value)))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def render(figures: dict, maps: list[tuple[str, str]], histogram: str, bars: str, offsets_map: str | None = None,
           changes: str = "", trend: str = "") -> str:
    """The self-contained report.html from the figures and the pictures; ``changes`` and ``trend``:
    HTML sections of products/history.py (the detected changes come first)."""
    v = figures["version"]
    radar_cols = [("radar", "radar"), ("range_bias_m", "range bias m"), ("range_bias_sd_m", "sd"),
                  ("range_gain_ppm", "gain ppm"), ("range_gain_sd_ppm", "sd"), ("azimuth_bias_deg", "azimuth bias deg"),
                  ("azimuth_bias_sd_deg", "sd"), ("time_bias_s", "time bias s"), ("time_bias_sd_s", "sd"),
                  ("n_tracks", "tracks"), ("n_plots", "plots")]
    pairs = [{"pair": f"{b['radar_a']}-{b['radar_b']}", "before": b["rms_m"], "after": a["rms_m"], "n": b["n"]}
             for b, a in zip(figures["consistency_per_pair_before"], figures["consistency_per_pair_after"])]
    warnings = "".join(f"<li>{html.escape(w)}</li>" for w in figures["warnings"]) or "<li>none</li>"
    truth = ""
    if figures.get("truth"):
        t = figures["truth"]
        truth = "<h2>Estimate against the simulation truth</h2>" + _table(t["constants"], [
            ("radar", "radar"), ("quantity", "constant"), ("estimate", "estimate"), ("sd", "sd"), ("truth", "truth"),
            ("error", "error"), ("error_sd", "error / sd")]) if t.get("constants") else "<h2>Estimate against the simulation truth</h2>"
        if t.get("field"):
            f = t["field"]
            truth += (f"<p>Relative shifts (what radar data can see): RMS error {f['rms_error_m']:.1f} m against "
                      f"{f['rms_true_m']:.1f} m of truth ({100 * f['ratio']:.1f}%) over {f['n_cells']} cells.</p>")
    lam = "" if v.get("smoothing_lambda") is None else (
        f"<p>Smoothing weight lambda = {v['smoothing_lambda']:.4g}, chosen by {html.escape(str(v.get('lambda_method')))}.</p>")
    heights = ""
    if figures.get("height_offsets"):
        h = figures["height_offsets"]
        heights = (f"<h2>Heights: true height minus pressure altitude</h2><p>{h['n_encounters']} encounters: mean "
                   f"{h['mean_offset_m']:.0f} m, spread {h['spread_m']:.0f} m, median sd {h['median_sd_m']:.1f} m "
                   f"(table height_offsets). Fit: encounters' spread about the fused estimate "
                   f"{v.get('encounter_spread') or float('nan'):.2f} of their sds; published sds multiplied by "
                   f"{v.get('sd_inflation') or 1.0:.2f}.</p>")
        if offsets_map:
            heights += f'<img alt="height offsets per encounter" src="{offsets_map}">'
    images = "".join(f'<figure><img alt="bias field of {html.escape(r)}" src="{src}"><figcaption>{html.escape(r)}</figcaption></figure>'
                     for r, src in maps)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>radar-bias report, version {v['version']}</title>
<style>
body {{ font-family: sans-serif; margin: 2em; color: #222; max-width: 1100px; }}
table {{ border-collapse: collapse; margin: 1em 0; }} td, th {{ border: 1px solid #bbb; padding: 3px 8px; text-align: right; }}
th {{ background: #eef; }} figure {{ display: inline-block; margin: 0.5em; }} img {{ max-width: 520px; }} img.wide {{ max-width: 1000px; }}
.big {{ font-size: 1.3em; }}
</style></head><body>
<h1>radar-bias report: version {v['version']} ({html.escape(v['algorithm'])})</h1>
<p>Published {html.escape(str(v['created_at']))}; data {html.escape(str(v['time_from']))} to {html.escape(str(v['time_to']))};
{v['n_plots']:,} plots; gauge: {html.escape(str(v['gauge']))}.</p>
{changes}
{lam}
<h2>Consistency between radars</h2>
<p class="big">RMS distance between different radars' synchronised positions of the same aircraft:
{figures['consistency_rms_before_m']:.1f} m before, {figures['consistency_rms_after_m']:.1f} m after correction
({figures['consistency_improvement']:.1f}x).</p>
{_table(pairs, [("pair", "radar pair"), ("before", "RMS before, m"), ("after", "RMS after, m"), ("n", "epochs")])}
<img alt="consistency per radar pair" src="{bars}">
<img alt="distance distributions before and after" src="{histogram}">
<h2>Biases per radar</h2>
{_table(figures['radar_bias'], radar_cols)}
<h3>Observability and data warnings</h3><ul>{warnings}</ul>
{trend}
{truth}
{heights}
<h2>Bias field per radar</h2>
<p>Arrows: the horizontal shift (measured minus true position) at each supported cell centre; red triangle: the radar.</p>
{images}
</body></html>
"""
