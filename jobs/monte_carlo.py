"""Monte Carlo calibration: one scenario re-simulated over N seeds, each estimator against the truth.

    python jobs/monte_carlo.py [--scenario tiny] [--seeds 5] [--first-seed 1] [--hours H] [--flights N]
                               [--estimators parametric,nonparametric,time-robust] [--terms range,azimuth]
                               [--workdir DIR] [--keep]

The default is small (the `tiny` scenario: 3 radars, 1 hour, constant biases, ~35k plots per
seed; 5 seeds). The README's table came from
``--scenario tiny --seeds 20 --estimators parametric`` and
``--scenario position --seeds 3 --estimators nonparametric,time-robust``.

Per estimator, over all seeds:

- field estimators (per published (cell, radar) row and coordinate, relative shifts: each
  radar's shift minus the mean of the radars in the cell, the part radar data can see):
  the RMSE against the truth, the RMS of the reported sds, RMSE / RMS sd, the RMS of
  error / sd (1 when the sds are honest), and the relative-shift error (RMSE of the
  relative shifts over their RMS);
- parametric (per radar and constant, each constant apart): the RMSE against the truth,
  the RMS of the reported sd (its sd is the inverse of the fused information: the
  Cramer-Rao bound of its model, scaled by the residual variance), RMSE / bound, and the
  RMS of error / sd. Time biases are compared in the estimator's gauge (zero mean); on a
  scenario whose biases vary with position the parametric constants have no single truth,
  so run it on constant-bias scenarios (``tiny``, ``constant``).

Each seed's warehouse is deleted after its estimates (``--keep`` keeps them).
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
from rich.console import Console
from rich.table import Table

from pipeline.config import load_config
from pipeline.estimators.base import TERM_COLUMNS
from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_error_summary, field_errors, field_truth
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import scenario_by_name
from pipeline.warehouse.cluster import WarehouseParts, dask_client

FIELDS = ("nonparametric", "time-robust")


def parametric_errors(radar_bias: pl.DataFrame, radars: dict) -> list[dict]:
    """Per radar and estimated constant: error against the truth (time biases in the zero-mean gauge) and sd."""
    mean_tau = np.mean([r.time_bias_s for r in radars.values()])
    out = []
    for row in radar_bias.iter_rows(named=True):
        t = radars[row["radar"]]
        true = {"range_bias_m": t.range_bias_m, "range_gain_ppm": t.range_gain_ppm,
                "azimuth_bias_deg": t.azimuth_bias_deg, "time_bias_s": t.time_bias_s - mean_tau}
        for col, sd_col in TERM_COLUMNS.values():
            if row[col] is not None and row[sd_col] is not None:
                out.append({"radar": row["radar"], "constant": col, "err": row[col] - true[col], "sd": row[sd_col]})
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="tiny")
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--first-seed", type=int, default=1)
    parser.add_argument("--hours", type=float, default=None, help="override the scenario's duration")
    parser.add_argument("--flights", type=int, default=None, help="override the scenario's number of flights")
    parser.add_argument("--estimators", default="parametric,nonparametric,time-robust")
    parser.add_argument("--terms", default="range,azimuth", help="the parametric terms")
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--keep", action="store_true", help="keep each seed's warehouse")
    args = parser.parse_args()
    estimators = [e.strip() for e in args.estimators.split(",") if e.strip()]
    terms = tuple(t.strip() for t in args.terms.split(",") if t.strip())
    scenario = scenario_by_name(args.scenario, args.hours, args.flights)
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-monte-carlo-"))
    console = Console(width=150)
    config = load_config()
    field_rows: dict[str, list[pl.DataFrame]] = {e: [] for e in estimators if e in FIELDS}
    par_rows: list[dict] = []
    per_seed: list[str] = []
    with dask_client(config) as client:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            t0 = time.perf_counter()
            net = simulate_and_ingest(scenario, seed, work / f"seed{seed}", config)
            radars = {r.site.id: r for r in net.sim.scenario.radars}
            source = WarehouseParts(net.warehouse, net.config)
            heights = source.query(CELL_HEIGHTS_SQL)
            line = [f"seed {seed}: {net.sim.plots.height:,} plots"]
            for name in estimators:
                outcome = run_estimate(net.warehouse, net.config, name, terms if name == "parametric" else ("range", "azimuth"),
                                       client=client)
                if name in FIELDS:
                    truth = field_truth(outcome.bias_field, radars, source.frame, source.cell_size_m, heights)
                    rows = field_errors(outcome.bias_field, truth)
                    field_rows[name].append(rows)
                    s = field_error_summary(rows)
                    line.append(f"{name} {100 * s['relative']:.1f}% z {s['z']:.2f}")
                else:
                    errs = parametric_errors(outcome.radar_bias, radars)
                    par_rows += [{**e, "seed": seed} for e in errs]
                    z = np.sqrt(np.mean([(e["err"] / e["sd"]) ** 2 for e in errs]))
                    line.append(f"parametric z {z:.2f}")
            per_seed.append(", ".join(line) + f" ({time.perf_counter() - t0:.0f} s)")
            console.print(per_seed[-1])
            if not args.keep:
                shutil.rmtree(work / f"seed{seed}", ignore_errors=True)
    table = Table("estimator", "quantity", "rows x seeds", "RMSE vs truth", "RMS reported sd (parametric: bound)",
                  "RMSE / RMS sd", "RMS of error / sd", "relative-shift error",
                  title=f"{args.scenario}: {args.seeds} seeds from {args.first_seed}")
    for name, frames in field_rows.items():
        s = field_error_summary(pl.concat(frames))
        table.add_row(name, "relative shift (m, per coordinate)", f"{s['n']:,}", f"{s['rmse']:.2f} m", f"{s['rms_sd']:.2f} m",
                      f"{s['ratio']:.2f}", f"{s['z']:.2f}", f"{100 * s['relative']:.2f}%")
    if par_rows:
        par = pl.DataFrame(par_rows)
        for (constant,), g in par.group_by(["constant"], maintain_order=True):
            err, sd = g["err"].to_numpy(), g["sd"].to_numpy()
            rmse, rms_sd = np.sqrt(np.mean(err**2)), np.sqrt(np.mean(sd**2))
            table.add_row("parametric", constant, f"{g.height:,}", f"{rmse:.4g}", f"{rms_sd:.4g}", f"{rmse / rms_sd:.2f}",
                          f"{np.sqrt(np.mean((err / sd) ** 2)):.2f}", "")
        err, sd = par["err"].to_numpy(), par["sd"].to_numpy()
        table.add_row("parametric", "all constants", f"{par.height:,}", "", "", "", f"{np.sqrt(np.mean((err / sd) ** 2)):.2f}", "")
    console.print(table)
    console.print(f"files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
