"""Parametric accuracy on the simulated scenarios of issue 3, against the truth.

    python jobs/parametric_accuracy.py [--workdir DIR]

For each scenario (constant, gain, time, outliers; ~250k plots each) it simulates,
ingests, runs the SQL stages and estimates on a local Dask cluster, then prints one
row per estimated constant: estimate, reported sd, error, error in sd, and the bound
it must meet. Time biases are compared in the estimator's gauge (zero mean).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from pipeline.warehouse.cluster import dask_client
from pipeline.config import load_config
from pipeline.estimators.base import TERM_COLUMNS
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS

BOUNDS = {  # issue 3: (nonlinear, linearized)
    "range_bias_m": (3.0, 6.0),
    "azimuth_bias_deg": (0.003, 0.006),
    "range_gain_ppm": (20.0, 20.0),
    "time_bias_s": (0.1, 0.1),
}
TERM_SD = dict(TERM_COLUMNS.values())
RUNS = [
    ("constant", ("range", "azimuth"), "nonlinear"),
    ("constant", ("range", "azimuth"), "linearized"),
    ("gain", ("range", "gain", "azimuth"), "nonlinear"),
    ("time", ("range", "azimuth", "time"), "nonlinear"),
    ("outliers", ("range", "azimuth"), "nonlinear"),
]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-accuracy-"))
    console = Console(width=140)
    table = Table("scenario", "variant", "radar", "constant", "estimate", "sd", "error", "error/sd", "bound", "ok")
    failures = 0
    notes: list[str] = []
    config = load_config()
    with dask_client(config) as client:
        built: dict[str, tuple] = {}
        for scenario, terms, variant in RUNS:
            if scenario not in built:
                net = simulate_and_ingest(SCENARIOS[scenario], args.seed, work / scenario, config)
                built[scenario] = (net.sim, net.config, net.warehouse)
            sim, cfg, warehouse = built[scenario]
            t0 = time.perf_counter()
            outcome = run_estimate(warehouse, cfg, "parametric", terms, variant, client=client)
            seconds = time.perf_counter() - t0
            rejected = sum(r.n_rejected for r in outcome.estimator.encounter_results_)
            notes.append(f"{scenario} {variant}: {rejected:,} plots rejected as gross outliers "
                         f"({int(sim.plots['outlier'].sum()):,} injected), residual sd {outcome.estimator.residual_sd_:.3f}")
            truth = {r.site.id: r for r in sim.scenario.radars}
            mean_tau = np.mean([r.time_bias_s for r in truth.values()])
            for row in outcome.radar_bias.iter_rows(named=True):
                t = truth[row["radar"]]
                true_values = {
                    "range_bias_m": t.range_bias_m, "azimuth_bias_deg": t.azimuth_bias_deg,
                    "range_gain_ppm": t.range_gain_ppm, "time_bias_s": t.time_bias_s - mean_tau,
                }
                for col, bounds in BOUNDS.items():
                    if row[col] is None:
                        continue
                    sd = row[TERM_SD[col]]
                    err = row[col] - true_values[col]
                    bound = bounds[0] if variant == "nonlinear" else bounds[1]
                    ok = abs(err) <= bound and abs(err) <= 4 * sd
                    failures += not ok
                    table.add_row(
                        f"{scenario} ({sim.plots.height:,} plots, {seconds:.1f} s)", variant, row["radar"], col,
                        f"{row[col]:.4f}", f"{sd:.4f}", f"{err:+.4f}", f"{err / sd:+.2f}", f"{bound:g}", "yes" if ok else "NO",
                    )
    console.print(table)
    for note in notes:
        console.print(note)
    console.print(f"{failures} constant(s) outside their bound; files in {work}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
