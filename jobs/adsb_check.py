"""The independent ADS-B check (issue 18) on a simulated network, against the truth.

    python jobs/adsb_check.py [--scenario pressure] [--hours H] [--seed N] [--workdir DIR] [--out FILE.json]

The scenario flies with ADS-B (``pipeline/simulation/adsb.py``: NACp 9 with 5 % of aircraft at
NACp 6, 0.1 s uncompensated latency, geometric height and flight level), written as CAT021 beside
the radars' logs, ingested with them. A parametric and a nonparametric version are estimated
(radar data only), and each is checked against ADS-B (``radar-bias check-adsb``). Printed:

- per radar and version, the range and azimuth residuals (radar minus ADS-B) before and after the
  correction: the plain mean, and the offset with the ADS-B lag fitted beside it (± its standard
  error), beside the truth (before) and minus the estimate's own error (after: the ADS-B check sees
  truth - estimate);
- the height check: per encounter, the fitted height offset against ADS-B (geometric height minus
  flight level) and both against the true offset of the simulation (its plots' mean).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
from rich.console import Console
from rich.table import Table

from pipeline.config import load_config
from pipeline.products.adsb_check import check_version
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import scenario_by_name
from pipeline.warehouse.cluster import dask_client


def _pm(fit: dict, key: str, spec: str) -> str:
    head, unit = key.rsplit("_", 1)
    return f"{fit[key]:{spec}} ± {fit[f'{head}_se_{unit}']:{spec}}"


def true_offsets(net, version: int) -> pl.DataFrame:
    """Per encounter of the version: the simulation's true height offset, its plots' mean (plots are
    matched to the truth by radar and time to the microsecond, as CSV keeps them)."""
    truth = net.sim.plots.select("radar", (pl.col("time_s") * 1e6).round().cast(pl.Int64).alias("t_us"), "true_height_offset_m")
    plots = net.warehouse.query(
        "SELECT encounter_id, radar, round(time_s * 1e6)::BIGINT AS t_us FROM encounter_plots WHERE encounter_id IN "
        "(SELECT encounter_id FROM height_offsets WHERE version = ?)", params=[version])
    return plots.join(truth, on=["radar", "t_us"]).group_by("encounter_id").agg(
        pl.col("true_height_offset_m").mean().alias("true_offset_m"))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="pressure")
    parser.add_argument("--hours", type=float, default=None)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--out", default=None, help="write every figure to this JSON file")
    args = parser.parse_args(argv)
    console = Console(width=160)
    scenario = scenario_by_name(args.scenario, args.hours, adsb=True)
    config = load_config()
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="adsb-check-"))
    t0 = time.perf_counter()
    net = simulate_and_ingest(scenario, args.seed, workdir, config, "csv")
    truth = {r.site.id: r for r in scenario.radars}
    console.print(f"{scenario.name}: {net.sim.plots.height:,} plots, {net.sim.adsb.height:,} ADS-B reports of "
                  f"{net.sim.adsb['flight'].n_unique()} aircraft, simulated and ingested in {time.perf_counter() - t0:.0f} s ({workdir})")
    results = {}
    with dask_client(net.config) as client:
        for algorithm in ("parametric", "nonparametric"):
            outcome = run_estimate(net.warehouse, net.config, algorithm, client=client)
            t = time.perf_counter()
            figures = check_version(net.warehouse, net.config, outcome.version)
            figures["check_seconds"] = time.perf_counter() - t
            figures["estimate"] = outcome.radar_bias.drop("version").to_dicts()
            results[algorithm] = figures
            est = {r["radar"]: r for r in figures["estimate"]}
            table = Table("radar", "plots", "range mean before / after, m", "range offset before, m", "truth, m",
                          "range offset after, m", "truth - estimate, m", "azimuth offset before, deg", "truth, deg",
                          "azimuth offset after, deg", "truth - estimate, deg", "ADS-B lag after, s",
                          title=f"{algorithm} (version {outcome.version}) against ADS-B: {figures['n_plots_matched']:,} of "
                                f"{figures['n_plots_of_adsb_aircraft']:,} plots matched, {figures['n_usable_reports']:,} of "
                                f"{figures['n_reports']:,} reports used; check {figures['check_seconds']:.1f} s",
                          title_justify="left")
            for r in figures["per_radar"]:
                b, a, tr, e = r["before"]["offsets"], r["after"]["offsets"], truth[r["radar"]], est[r["radar"]]
                table.add_row(r["radar"], f"{r['before']['range_m']['n']:,}",
                              f"{r['before']['range_m']['mean']:.1f} / {r['after']['range_m']['mean']:.1f}",
                              _pm(b, "range_offset_m", ".1f"), f"{tr.range_bias_m:.1f}", _pm(a, "range_offset_m", ".1f"),
                              f"{tr.range_bias_m - e['range_bias_m']:.1f}", _pm(b, "azimuth_offset_deg", ".4f"),
                              f"{tr.azimuth_bias_deg:.4f}", _pm(a, "azimuth_offset_deg", ".4f"),
                              f"{tr.azimuth_bias_deg - e['azimuth_bias_deg']:.4f}", _pm(a, "time_offset_s", ".3f"))
            console.print(table)
            per = pl.DataFrame(figures.get("height_check_per_encounter") or [])
            if per.height:
                per = per.join(true_offsets(net, outcome.version), on="encounter_id")
                rows = {
                    "fitted - ADS-B": (per["fitted_offset_m"] - per["adsb_offset_m"]).to_numpy(),
                    "fitted - truth": (per["fitted_offset_m"] - per["true_offset_m"]).to_numpy(),
                    "ADS-B - truth": (per["adsb_offset_m"] - per["true_offset_m"]).to_numpy(),
                }
                ht = Table("difference", "encounters", "mean, m", "median |d|, m", "RMS, m", "RMS / fitted sd",
                           title=f"height check, {algorithm}: true offsets {per['true_offset_m'].mean():.0f} m on average "
                                 f"(true height minus pressure altitude)", title_justify="left")
                sd = per["offset_sd_m"].to_numpy()
                summary = {}
                for name, d in rows.items():
                    summary[name] = {"n": int(d.size), "mean_m": float(d.mean()), "median_abs_m": float(np.median(np.abs(d))),
                                     "rms_m": float(np.sqrt(np.mean(d ** 2))), "rms_sd": float(np.sqrt(np.mean((d / sd) ** 2)))}
                    s = summary[name]
                    ht.add_row(name, str(s["n"]), f"{s['mean_m']:+.1f}", f"{s['median_abs_m']:.1f}", f"{s['rms_m']:.1f}",
                               f"{s['rms_sd']:.2f}" if name != "ADS-B - truth" else "-")
                figures["height_check_against_truth"] = summary
                console.print(ht)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
