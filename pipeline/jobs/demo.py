"""`radar-bias demo`: a simulated network with known biases through the whole pipeline."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from rich.table import Table

import polars as pl

from pipeline.warehouse.cluster import WarehouseParts, dask_client
from pipeline.config import Config
from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
from pipeline.run import run_estimate, run_reports, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS

TRUTH_KEYS = {
    "range_bias_m": ("range_bias_m", "range_bias_sd_m", ".2f", "m"),
    "azimuth_bias_deg": ("azimuth_bias_deg", "azimuth_bias_sd_deg", ".4f", "deg"),
}


def comparison_rows(radar_bias, truth: dict):
    """(radar, quantity, estimate, sd, truth, error, error in sd) for every estimated constant."""
    rows = []
    by_radar = {r["radar"]: r for r in truth["radars"]}
    for row in radar_bias.iter_rows(named=True):
        t = by_radar[row["radar"]]
        for key, (col, sd_col, _, _) in TRUTH_KEYS.items():
            err = row[col] - t[key]
            rows.append((row["radar"], key, row[col], row[sd_col], t[key], err, err / row[sd_col]))
    return rows


def run_demo(config: Config, keep: str | None, variant: str, console, out) -> list[tuple]:
    """`radar-bias demo`: simulate the demo network, ingest, estimate, report, and print the
    estimates beside the truth."""
    work = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="radar-bias-demo-"))
    scenario = SCENARIOS["demo"]
    t0 = time.perf_counter()
    with console.status(f"1/4 simulating {scenario.description}, 2/4 ingesting it and building the SQL stages"):
        net = simulate_and_ingest(scenario, 1, work, config)
    sim, warehouse, result, stats = net.sim, net.warehouse, net.ingest, net.stages
    config = net.config
    console.print(f"1/4 simulated {sim.plots.height:,} plots")
    console.print(
        f"2/4 ingested {result.n_accepted:,} of {result.n_read:,} plots ({result.n_rejected} rejected); "
        f"{stats['tracks']['rows']:,} tracks, {stats['encounters']['rows']:,} encounter tracks "
        f"({time.perf_counter() - t0:.1f} s)"
    )
    with dask_client(config) as client:  # one local Dask cluster for the three estimates
        t2 = time.perf_counter()
        with console.status("3/4 estimating (parametric, on a local Dask cluster)") as status:

            def on_round(i, n):
                status.update(f"3/4 estimating (parametric, {variant}): round {i + 1}")

            outcome = run_estimate(warehouse, config, "parametric", ("range", "azimuth"), variant, client=client,
                                   progress=on_round)
        console.print(f"3/4 published version {outcome.version} ({time.perf_counter() - t2:.1f} s)")
        truth = {"radars": [{**r.__dict__, "radar": r.site.id} for r in scenario.radars]}
        rows = comparison_rows(outcome.radar_bias, truth)
        table = Table(
            "radar", "constant", "estimate ± sd", "truth", "error", "error / sd",
            title=f"parametric ({variant}) estimate beside the truth", title_justify="left",
        )
        for radar, key, value, sd, true, err, z in rows:
            fmt, unit = TRUTH_KEYS[key][2], TRUTH_KEYS[key][3]
            table.add_row(radar, key, f"{value:{fmt}} ± {sd:{fmt}}", f"{true:{fmt}}", f"{err:+{fmt}} {unit}", f"{z:+.2f}")
        out.print(table)
        for w in outcome.warnings:
            out.print(f"warning: {w}")
        t3 = time.perf_counter()
        with console.status("4/4 estimating the bias field (nonparametric and time-robust)"):
            field_outcome = run_estimate(warehouse, config, "nonparametric", client=client)
            robust_outcome = run_estimate(warehouse, config, "time-robust", client=client)
        console.print(
            f"4/4 published versions {field_outcome.version} and {robust_outcome.version} ({time.perf_counter() - t3:.1f} s)"
        )
        radars = {r.site.id: r for r in scenario.radars}
        source = WarehouseParts(warehouse, config)
        heights = source.query(CELL_HEIGHTS_SQL)
        fields = Table(
            "field", "cells", "RMS error of relative shifts", "RMS of true relative shifts", "error / truth",
            title="bias field beside the truth (relative shifts: what radar data can see)", title_justify="left",
        )
        for label, field in (
            ("nonparametric", field_outcome.bias_field),
            ("time-robust", robust_outcome.bias_field),
            ("parametric (piecewise constant)", outcome.bias_field.filter(pl.col("n_samples") >= config.nonparametric.min_tuples)),
        ):
            truth = field_truth(field, radars, source.frame, source.cell_size_m, heights)
            err = relative_shift_error(field, truth[:, 0], truth[:, 1])
            fields.add_row(label, f"{err['n_cells']:,}", f"{err['rms_error_m']:.1f} m", f"{err['rms_true_m']:.1f} m", f"{100 * err['ratio']:.1f}%")
        out.print(fields)
    t4 = time.perf_counter()
    versions = [outcome.version, field_outcome.version, robust_outcome.version]
    with console.status("writing a report for each version") as status:
        reports = run_reports(warehouse, config, versions, truth_path=net.files["truth"],
                              progress=lambda k, n: status.update(f"writing the report of version {versions[k]} ({k + 1}/{n})"))
    figures = reports[0][2]
    out.print(
        f"consistency between radars, parametric correction: {figures['consistency_rms_before_m']:.0f} m before, "
        f"{figures['consistency_rms_after_m']:.0f} m after ({time.perf_counter() - t4:.1f} s for {len(reports)} reports)"
    )
    for version, (html_path, _, f) in zip(versions, reports):
        out.print(f"report of version {version} ({f['version']['algorithm']}): {html_path}", soft_wrap=True)
    out.print(f"index of the reports: {warehouse.root / 'reports' / 'index.html'}", soft_wrap=True)
    out.print(f"total {time.perf_counter() - t0:.1f} s; files and warehouse in {work}")
    out.print(f'try: radar-bias sql "SELECT * FROM radar_bias_latest" --warehouse {work / "warehouse"}')
    return rows
