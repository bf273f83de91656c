"""Bias-field accuracy on the simulated scenarios of issues 4 and 5, against the truth.

    python jobs/field_accuracy.py [--workdir DIR] [--seed N] [--scenarios a,b] [--fields-only]
        [--algorithms nonparametric,time-robust] [--nonparametric-radius 0,3] [--pooled on,off]
        [--height-refits 0,1] [--refit-correction field,smooth]

For the scenarios `position` (azimuth sinusoids of 0.15-0.25 deg, range errors growing
with range to 200-300 m), `constant`, `time` (time-stamp biases of +1.5 s and -2 s) and
`time-oneway` (the same with eastbound and northbound corridors only): the RMS error of
the relative shifts (the part radar data can see) over the supported cells, for the
nonparametric and time-robust fields and the parametric constant model's
piecewise-constant field, against the truth; the time-robust relative time biases;
and on `constant`, how closely the fields agree with each other, per cell. Beside each error,
the RMS of error / reported sd over the rows and coordinates (1 when the sds are honest).
Any other scenario of the simulator runs too (`position-b`, `position-corridors`,
`position-sparse`: other field shapes and traffic; `pressure`). `--nonparametric-radius`
estimates the nonparametric field once per within-cell gradient radius
(`nonparametric.gradient_radius_cells`; 0: the tuples taken at their cell's centre) on the
same simulation: the before and after in one run. `--pooled on,off` estimates each field once per
setting of the pooled height prior (`heights.pooled_prior`) on the same simulation.
`--height-refits 0,1` does the same for the field height refit (`nonparametric.height_refits`,
both field estimators: the heights fitted again on the plots corrected by the first field), and
`--refit-correction field,smooth` for what that refit corrects the plots by
(`nonparametric.height_refit_correction`; only estimates with a refit differ).
`--constant-terms "none;range,azimuth"` does the same for the split stage 2
(`nonparametric.constant_terms`, both field estimators), and on `constant` compares every field
with the parametric estimate per (cell, radar).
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

from pipeline.warehouse.cluster import WarehouseParts, dask_client
from pipeline.config import load_config
from pipeline.products.evaluation import (
    CELL_HEIGHTS_SQL, field_error_summary, field_errors, field_truth, relative_shift_error,
)
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS


def agreement(field: pl.DataFrame, other_east: np.ndarray, other_north: np.ndarray) -> str:
    """Per (cell, radar): the distance between two fields' relative shifts."""
    f = field.with_columns(pl.Series("pe", other_east), pl.Series("pn", other_north))
    f = f.with_columns(pl.len().over("cell").alias("k")).filter(pl.col("k") >= 2)
    cols = ("shift_east_m", "shift_north_m", "pe", "pn")
    rel = f.with_columns([(pl.col(c) - pl.col(c).mean().over("cell")).alias(f"r_{c}") for c in cols])
    diff = np.hypot(rel["r_shift_east_m"] - rel["r_pe"], rel["r_shift_north_m"] - rel["r_pn"]).to_numpy()
    return (f"{diff.size} rows: median {np.median(diff):.1f} m, RMS {np.sqrt(np.mean(diff ** 2)):.1f} m, "
            f"95th percentile {np.percentile(diff, 95):.1f} m, within 10 m: {100 * np.mean(diff <= 10):.0f}%")


def error_over_sd(field: pl.DataFrame, truth: np.ndarray) -> float:
    """RMS over rows (cells with two or more radars) and coordinates of the relative-shift error over
    the row's reported sd: 1 when the sds are honest (``jobs/monte_carlo.field_errors``)."""
    return field_error_summary(field_errors(field, truth))["z"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--scenarios", default="position,constant,time,time-oneway", help="comma-separated")
    parser.add_argument("--fields-only", action="store_true",
                        help="the nonparametric and time-robust fields only (no parametric estimate)")
    parser.add_argument("--algorithms", default="nonparametric,time-robust",
                        help="comma-separated field estimators (nonparametric, time-robust)")
    parser.add_argument("--nonparametric-radius", default=None,
                        help="comma-separated nonparametric.gradient_radius_cells, one nonparametric estimate each "
                             "(default: the configured one)")
    parser.add_argument("--pooled", default=None,
                        help="comma-separated on/off: each field estimated once per setting of heights.pooled_prior "
                             "(default: the configured one)")
    parser.add_argument("--height-refits", default=None,
                        help="comma-separated nonparametric.height_refits (both field estimators), one estimate of each field "
                             "estimator each, e.g. 0,1 (default: the configured one)")
    parser.add_argument("--refit-correction", default=None,
                        help="comma-separated nonparametric.height_refit_correction (field, smooth), one estimate of each "
                             "field estimator each with a height refit (default: the configured one)")
    parser.add_argument("--constant-terms", default=None,
                        help='";"-separated nonparametric.constant_terms ("none": the plain stage 2), one estimate '
                             'of each field estimator each, e.g. "none;range,azimuth" (default: the configured one)')
    args = parser.parse_args()
    if args.refit_correction is not None and not set(args.refit_correction.split(",")) <= {"field", "smooth"}:
        parser.error("--refit-correction: comma-separated field, smooth")
    wanted = args.algorithms.split(",")
    pooled = None if args.pooled is None else args.pooled.split(",")
    if pooled is not None and not set(pooled) <= {"on", "off"}:
        parser.error("--pooled: comma-separated on, off")
    if not set(wanted) <= {"nonparametric", "time-robust"}:
        parser.error("--algorithms: choose from nonparametric, time-robust")
    unknown = [s for s in args.scenarios.split(",") if s not in SCENARIOS]
    if unknown:
        parser.error(f"unknown scenario {', '.join(unknown)}; choose from {', '.join(SCENARIOS)}")
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-field-"))
    console = Console(width=140)
    config = load_config()
    table = Table("scenario", "field", "cells", "RMS error of relative shifts", "RMS true", "error / truth",
                  "RMS error / sd", "lambda")
    with dask_client(config) as client:
        for name in args.scenarios.split(","):
            net = simulate_and_ingest(SCENARIOS[name], args.seed, work / name, config)
            sim, cfg, warehouse = net.sim, net.config, net.warehouse
            radars = {r.site.id: r for r in sim.scenario.radars}
            source = WarehouseParts(warehouse, cfg)
            heights = source.query(CELL_HEIGHTS_SQL)
            outcomes = {}
            splits = ([cfg.nonparametric.constant_terms] if args.constant_terms is None
                      else ["" if v.strip() == "none" else v.strip() for v in args.constant_terms.split(";")])
            refits = ([cfg.nonparametric.height_refits] if args.height_refits is None
                      else [int(r) for r in args.height_refits.split(",")])
            corrections = ([cfg.nonparametric.height_refit_correction] if args.refit_correction is None
                           else args.refit_correction.split(","))
            runs = [(p, t, r, c) for p in pooled or [None] for t in splits for r in refits
                    for c in (corrections if r > 0 else corrections[:1])]
            for setting, terms, refit, correction in runs:
                pcfg = cfg.override(nonparametric__constant_terms=terms, nonparametric__height_refits=refit,
                                    nonparametric__height_refit_correction=correction)
                pcfg = pcfg if setting is None else pcfg.override(heights__pooled_prior=setting == "on")
                tail = ("" if setting is None else f", pooled {setting}") + (
                    "" if args.constant_terms is None else f", constants {terms or 'none'}") + (
                    "" if args.height_refits is None else f", height refits {refit}") + (
                    "" if args.refit_correction is None or refit == 0 else f", correction {correction}")
                if "nonparametric" in wanted:
                    radii = ([cfg.nonparametric.gradient_radius_cells] if args.nonparametric_radius is None
                             else [int(r) for r in args.nonparametric_radius.split(",")])
                    for radius in radii:
                        label = ("nonparametric" if args.nonparametric_radius is None
                                 else f"nonparametric, radius {radius}") + tail
                        outcomes[label] = run_estimate(warehouse, pcfg.override(
                            nonparametric__gradient_radius_cells=radius), "nonparametric", client=client)
                if "time-robust" in wanted:
                    outcomes["time-robust" + tail] = run_estimate(warehouse, pcfg, "time-robust", client=client)
            if not args.fields_only:
                outcomes["parametric"] = run_estimate(warehouse, cfg, "parametric", client=client)
            fields = {a: o.bias_field for a, o in outcomes.items() if a != "parametric"}
            if "parametric" in outcomes:
                fields["parametric, piecewise constant"] = outcomes["parametric"].bias_field.filter(
                    pl.col("n_samples") >= cfg.nonparametric.min_tuples)
            for label, field in fields.items():
                truth = field_truth(field, radars, source.frame, source.cell_size_m, heights)
                err = relative_shift_error(field, truth[:, 0], truth[:, 1])
                est = outcomes.get(label)
                lam = f"{est.estimator.lambda_:.3g}" if est is not None else ""
                table.add_row(name, label, f"{err['n_cells']:,}", f"{err['rms_error_m']:.1f} m", f"{err['rms_true_m']:.1f} m",
                              f"{100 * err['ratio']:.1f}%", f"{error_over_sd(field, truth):.2f}", lam)
                console.print(f"{name}: {label}: {100 * err['ratio']:.1f}% ({err['rms_error_m']:.1f} m of "
                              f"{err['rms_true_m']:.1f} m, {err['n_cells']:,} cells), RMS error / sd "
                              f"{error_over_sd(field, truth):.2f}")
            for tr_label in [a for a in outcomes if a.startswith("time-robust")]:
                tr = outcomes[tr_label]
                true_tau = np.array([radars[r].time_bias_s for r in tr.radar_bias["radar"]])
                est_tau = tr.radar_bias["time_bias_s"].to_numpy()
                console.print(f"{name}: {tr_label} time biases {np.round(est_tau, 4).tolist()} "
                              f"(sd {np.round(tr.radar_bias['time_bias_sd_s'].to_numpy(), 4).tolist()}), truth in the "
                              f"gauge {np.round(true_tau - true_tau.mean(), 4).tolist()}: largest error "
                              f"{np.max(np.abs(est_tau - (true_tau - true_tau.mean()))):.4f} s")
            if name == "constant" and "parametric" in outcomes:
                par = outcomes["parametric"]
                fitted = {
                    row["radar"]: dataclasses.replace(radars[row["radar"]], range_bias_m=row["range_bias_m"],
                                                      azimuth_bias_deg=row["azimuth_bias_deg"])
                    for row in par.radar_bias.iter_rows(named=True)
                }
                for label in [a for a in fields if a.startswith(("nonparametric", "time-robust"))]:
                    field = fields[label]
                    model = field_truth(field, fitted, source.frame, source.cell_size_m, heights)
                    console.print(f"constant: {label} vs parametric constants, per (cell, radar): "
                                  + agreement(field, model[:, 0], model[:, 1]))
                    tr_label = "time-robust" + (label[label.index(", constants"):] if ", constants" in label else "")
                    if label.startswith("nonparametric") and tr_label in fields:
                        joined = fields[tr_label].join(
                            field.select("cell", "radar", pl.col("shift_east_m").alias("np_e"),
                                         pl.col("shift_north_m").alias("np_n")), on=["cell", "radar"], how="inner")
                        console.print(f"constant: {tr_label} vs {label} field, per (cell, radar) published by both: "
                                      + agreement(joined, joined["np_e"].to_numpy(), joined["np_n"].to_numpy()))
            for a, o in outcomes.items():
                if a != "parametric":
                    console.print(f"{name}: {a} timings {o.estimator.timings_}; lambda: {o.estimator.lambda_method_}")
                    if getattr(o.estimator, "constants_", None) is not None:
                        c = o.estimator.constants_
                        console.print(f"{name}: {a} split constants {c['terms']}: "
                                      f"{np.round(c['value'], 4).tolist()} (sd {np.round(c['sd'], 4).tolist()})")
    console.print(table)
    console.print(f"files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
