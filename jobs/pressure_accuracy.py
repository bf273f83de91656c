"""Accuracy when the reported altitudes are pressure altitudes (issue 15), against the truth.

    python jobs/pressure_accuracy.py [--scenario pressure] [--seed N] [--workdir DIR] [--with-gain-time] [--fields-only]

The scenario's aircraft report pressure altitude on its day (`pressure`: ISA+10, QNH from
about 1010 to 1034 hPa across the network, so the reports sit 100-450 m below the true
heights). Every estimator runs twice on the same warehouse: with the height unknowns
(`heights.terms = "offset,slope"`, the default) and without them (`""`, the reports taken
as true heights: the "before"). Printed: the parametric constants' errors in metres,
degrees and their own sds (both variants); the relative-shift error of the two fields;
the estimated height offsets against the simulated truth, RMS per encounter and per cell.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np
import polars as pl
from rich.console import Console
from rich.table import Table

from pipeline.config import load_config
from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS
from pipeline.warehouse.cluster import dask_client

HEIGHTS = {"with heights (offset, slope)": "offset,slope", "without (reports as heights)": ""}


def constants_rows(outcome, radars, table: Table, label: str) -> None:
    """One row per radar and estimated constant: error, sd, error / sd."""
    fields = outcome.fields
    tau_mean = np.mean([r.time_bias_s for r in radars.values()])
    for row in outcome.radar_bias.iter_rows(named=True):
        t = radars[row["radar"]]
        for col, sd_col, truth, unit in (("range_bias_m", "range_bias_sd_m", t.range_bias_m, "m"),
                                         ("range_gain_ppm", "range_gain_sd_ppm", t.range_gain_ppm, "ppm"),
                                         ("azimuth_bias_deg", "azimuth_bias_sd_deg", t.azimuth_bias_deg, "deg"),
                                         ("time_bias_s", "time_bias_sd_s", t.time_bias_s - tau_mean, "s")):
            if row[col] is None:
                continue
            err = row[col] - truth
            table.add_row(label, fields["variant"], row["radar"], col, f"{err:+.4g} {unit}", f"{row[sd_col]:.3g}",
                          f"{err / row[sd_col]:+.1f}", f"{fields['encounter_spread']:.2f} / {fields['sd_inflation']:.2f}")


def height_errors(outcome, net) -> tuple[float, float, int]:
    """RMS of (estimated - true) height offset over the encounters (their plots' mean) and over cells."""
    est = outcome.estimator
    truth = net.sim.plots.select(
        "radar", (pl.col("time_s") * 1e6).round().cast(pl.Int64).alias("t_us"), "true_height_offset_m")
    plots = net.warehouse.query(
        "SELECT encounter_id, radar, round(time_s * 1e6)::BIGINT AS t_us, height_m, cell FROM encounter_plots")
    plots = plots.join(truth, on=["radar", "t_us"], how="inner")
    rows = []
    for r, height in zip(est.encounter_results_, est.encounter_heights_):
        if r.height.size == 0:
            continue
        names = ("offset", "slope")[: r.height.size]
        rows.append({"encounter_id": r.encounter_id, **{n: float(v) for n, v in zip(names, height)},
                     "ref": r.height_reference_m, "sd": float(np.sqrt(r.height_cov[0, 0])) * outcome.fields["residual_sd"]})
    fitted = pl.DataFrame(rows)
    joined = plots.join(fitted, on="encounter_id", how="inner")
    slope = pl.col("slope") if "slope" in fitted.columns else pl.lit(0.0)
    # the reports are pressure altitudes: the true offset is measured against the reported height
    joined = joined.with_columns((pl.col("offset") + slope * (pl.col("height_m") - pl.col("ref")) / 1000).alias("est"))
    err = joined.with_columns((pl.col("est") - pl.col("true_height_offset_m")).alias("e"))
    per_enc = err.group_by("encounter_id").agg(pl.col("e").mean(), pl.col("sd").first())
    per_cell = err.group_by("cell").agg(pl.col("e").mean())["e"].to_numpy()
    e, sd = per_enc["e"].to_numpy(), per_enc["sd"].to_numpy()
    return (float(np.sqrt(np.mean(e**2))), float(np.sqrt(np.mean(per_cell**2))), e.size,
            float(np.median(np.abs(e))), float(np.sqrt(np.mean((e / sd) ** 2))))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="pressure")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--with-gain-time", action="store_true",
                        help="also range gains and time biases (gains -250..+400 ppm, time +1.5 / -2 s), --terms all four")
    parser.add_argument("--fields-only", action="store_true",
                        help="the nonparametric and time-robust fields only (no parametric estimate)")
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-pressure-"))
    console = Console(width=160)
    scenario = SCENARIOS[args.scenario]
    terms = ("range", "azimuth")
    if args.with_gain_time:
        radars = tuple(dataclasses.replace(r, range_gain_ppm=g, time_bias_s=t)
                       for r, g, t in zip(scenario.radars, (400.0, -250.0, 150.0), (1.5, -2.0, 0.0)))
        scenario = dataclasses.replace(scenario, name=scenario.name + "+gain+time", radars=radars, speed_mps=(170.0, 250.0))
        terms = ("range", "gain", "azimuth", "time")
    config = load_config()
    net = simulate_and_ingest(scenario, args.seed, work / scenario.name, config)
    offsets = net.sim.plots["true_height_offset_m"].to_numpy()
    console.print(f"{scenario.name}: {net.sim.plots.height:,} plots; true height minus report: min {offsets.min():.0f}, "
                  f"median {np.median(offsets):.0f}, max {offsets.max():.0f} m")
    radars = {r.site.id: r for r in scenario.radars}
    constants = Table("heights", "variant", "radar", "constant", "error", "sd", "error / sd", "spread / inflation",
                      title="parametric constants against the truth", title_justify="left")
    fields = Table("heights", "estimator", "cells", "RMS error of relative shifts", "RMS true", "error / truth",
                   title="bias fields against the truth", title_justify="left")
    with dask_client(config) as client:
        for label, height_terms in HEIGHTS.items():
            cfg = net.config.override(heights__terms=height_terms)
            for variant in () if args.fields_only else ("nonlinear", "linearized"):
                outcome = run_estimate(net.warehouse, cfg, "parametric", terms, variant, client=client)
                constants_rows(outcome, radars, constants, label)
                if height_terms:
                    enc, cell, n, med, z = height_errors(outcome, net)
                    console.print(f"{variant}: fitted height offsets against the truth ({n} encounters): RMS {enc:.1f} m "
                                  f"per encounter (median |error| {med:.1f} m; RMS of error / own sd {z:.2f}), "
                                  f"{cell:.1f} m per cell")
            heights = net.warehouse.query(CELL_HEIGHTS_SQL)
            for algorithm in ("nonparametric", "time-robust"):
                outcome = run_estimate(net.warehouse, cfg, algorithm, client=client)
                truth = field_truth(outcome.bias_field, radars, net.warehouse.network_frame(), cfg.grid.cell_size_m, heights)
                err = relative_shift_error(outcome.bias_field, truth[:, 0], truth[:, 1])
                fields.add_row(label, algorithm, f"{err['n_cells']:,}", f"{err['rms_error_m']:.1f} m",
                               f"{err['rms_true_m']:.1f} m", f"{100 * err['ratio']:.1f}%")
    console.print(constants)
    console.print(fields)
    console.print(f"files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
