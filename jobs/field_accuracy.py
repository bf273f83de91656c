"""Bias-field accuracy on simulated scenarios of issue 4, against the truth.

    python jobs/field_accuracy.py [--workdir DIR] [--seed N]

1. Scenario `position` (azimuth sinusoids of 0.15-0.25 deg, range errors growing with
   range to 200-300 m): RMS error of the relative shifts (the part radar data can see)
   over the supported cells, nonparametric field against the parametric constant
   model's piecewise-constant field, both against the truth.
2. Scenario `constant`: agreement of the nonparametric field with the parametric
   estimate (the fused constants as a shift field at each cell centre), per cell.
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

from pipeline.cluster import WarehouseParts, dask_client
from pipeline.config import load_config
from pipeline.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
from pipeline.run import run_estimate, run_ingest
from pipeline.simulate import SCENARIOS, simulate
from pipeline.simulation_files import write_simulation
from pipeline.warehouse import Warehouse


def build(work: Path, name: str, seed: int, config):
    sim = simulate(SCENARIOS[name], seed)
    files = write_simulation(sim, work / name / "sim")
    cfg = config.override(warehouse__path=str(work / name / "warehouse"))
    warehouse = Warehouse.open(cfg.warehouse.path, create=True)
    run_ingest([files["logs"]], files["sites"], warehouse, cfg)
    return sim, cfg, warehouse


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-field-"))
    console = Console(width=140)
    config = load_config()
    table = Table("scenario", "field", "cells", "RMS error of relative shifts", "RMS true", "error / truth", "lambda")
    with dask_client(config) as client:
        for name in ("position", "constant"):
            sim, cfg, warehouse = build(work, name, args.seed, config)
            radars = {r.site.id: r for r in sim.scenario.radars}
            source = WarehouseParts(warehouse, cfg)
            heights = source.query(CELL_HEIGHTS_SQL)
            nonpar = run_estimate(warehouse, cfg, "nonparametric", client=client)
            par = run_estimate(warehouse, cfg, "parametric", client=client)
            par_field = par.bias_field.filter(pl.col("n_samples") >= cfg.nonparametric.min_tuples)
            for label, field, lam in (("nonparametric", nonpar.bias_field, f"{nonpar.estimator.lambda_:.3g}"),
                                      ("parametric, piecewise constant", par_field, "")):
                truth = field_truth(field, radars, source.frame, source.cell_size_m, heights)
                err = relative_shift_error(field, truth[:, 0], truth[:, 1])
                table.add_row(name, label, f"{err['n_cells']:,}", f"{err['rms_error_m']:.1f} m", f"{err['rms_true_m']:.1f} m",
                              f"{100 * err['ratio']:.1f}%", lam)
            if name == "constant":
                # the parametric estimate as a field: its fused constants, as shifts at the cell centres
                fitted = {
                    row["radar"]: dataclasses.replace(radars[row["radar"]], range_bias_m=row["range_bias_m"],
                                                      azimuth_bias_deg=row["azimuth_bias_deg"])
                    for row in par.radar_bias.iter_rows(named=True)
                }
                field = nonpar.bias_field
                model = field_truth(field, fitted, source.frame, source.cell_size_m, heights)
                f = field.with_columns(pl.Series("pe", model[:, 0]), pl.Series("pn", model[:, 1]))
                f = f.with_columns(pl.len().over("cell").alias("k")).filter(pl.col("k") >= 2)
                cols = ("shift_east_m", "shift_north_m", "pe", "pn")
                rel = f.with_columns([(pl.col(c) - pl.col(c).mean().over("cell")).alias(f"r_{c}") for c in cols])
                diff = np.hypot(rel["r_shift_east_m"] - rel["r_pe"], rel["r_shift_north_m"] - rel["r_pn"]).to_numpy()
                console.print(
                    f"constant: nonparametric vs parametric relative shift per (cell, radar), {diff.size} rows: "
                    f"median {np.median(diff):.1f} m, RMS {np.sqrt(np.mean(diff ** 2)):.1f} m, "
                    f"95th percentile {np.percentile(diff, 95):.1f} m, within 10 m: {100 * np.mean(diff <= 10):.0f}%; "
                    f"cells with >= 50 tuples per radar: RMS "
                    f"{np.sqrt(np.mean(diff[(f['n_samples'] >= 50).to_numpy()] ** 2)):.1f} m"
                )
            console.print(f"{name}: nonparametric timings {nonpar.estimator.timings_}; lambda: {nonpar.estimator.lambda_method_}")
    console.print(table)
    console.print(f"files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
