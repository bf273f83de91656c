#!/usr/bin/env python3
"""A badly aligned radar keeps its data (issue 17): the same traffic with small biases and with
biases of up to 1.5 deg and 1 km, pairing by identity (20 km gates, the default) and with the
old 3 km gate. Per radar: encounters, plots used, and the parametric sds, against the small-bias
run. Prints a Markdown table (README, "Biases over time").

    python jobs/large_biases.py [--hours 2] [--flights 200] [--seed 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from pipeline.config import load_config
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS

BIG = {"KOLT": (1000.0, 1.5), "BERZ": (-600.0, -1.2), "SYSE": (400.0, 0.5)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--hours", type=float, default=2.0)
    parser.add_argument("--flights", type=int, default=200)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    from distributed import Client, LocalCluster

    base = dataclasses.replace(SCENARIOS["constant"], hours=args.hours, n_flights=args.flights)
    big = dataclasses.replace(base, radars=tuple(
        dataclasses.replace(r, range_bias_m=BIG[r.site.id][0], azimuth_bias_deg=BIG[r.site.id][1]) for r in base.radars))
    runs = {"small biases": (base, 20_000.0), "1.5 deg / 1 km, identity gate 20 km": (big, 20_000.0),
            "1.5 deg / 1 km, old gate 3 km": (big, 3_000.0)}
    out = {}
    with tempfile.TemporaryDirectory() as tmp, LocalCluster(n_workers=2, threads_per_worker=1,
                                                            dashboard_address=":0") as cluster, Client(cluster) as client:
        for k, (name, (scenario, gate)) in enumerate(runs.items()):
            config = load_config().override(encounters__max_separation_m=gate, encounters__max_identity_separation_m=gate)
            net = simulate_and_ingest(scenario, args.seed, Path(tmp) / str(k), config)
            try:
                outcome = run_estimate(net.warehouse, net.config, "parametric", client=client)
            except Exception as exc:  # the old gate may leave too little to fit: say so, go on
                print(f"{name}: failed: {type(exc).__name__}: {exc}", flush=True)
                continue
            enc = dict(net.warehouse.query("SELECT radar, count(DISTINCT encounter_id) FROM encounters GROUP BY 1").rows())
            truth = {r.site.id: r for r in scenario.radars}
            out[name] = {r["radar"]: {**r, "encounters": enc.get(r["radar"], 0),
                                      "range_error_m": r["range_bias_m"] - truth[r["radar"]].range_bias_m,
                                      "azimuth_error_deg": r["azimuth_bias_deg"] - truth[r["radar"]].azimuth_bias_deg}
                         for r in outcome.radar_bias.to_dicts()}
            out[name]["_warnings"] = outcome.warnings
            print(f"{name}: done", flush=True)
    ref = out["small biases"]
    print("\n| run | radar | encounters (share of small) | plots used | range sd m (ratio) | azimuth sd deg (ratio) | range error m | azimuth error deg |")
    print("|---|---|---|---|---|---|---|---|")
    for name, rows in out.items():
        for radar in sorted(r for r in rows if not r.startswith("_") and r in ref):
            r, s = rows[radar], ref[radar]
            print(f"| {name} | {radar} | {r['encounters']} ({r['encounters'] / s['encounters']:.2f}) | {r['n_plots']:,} | "
                  f"{r['range_bias_sd_m']:.2f} ({r['range_bias_sd_m'] / s['range_bias_sd_m']:.2f}) | "
                  f"{r['azimuth_bias_sd_deg']:.5f} ({r['azimuth_bias_sd_deg'] / s['azimuth_bias_sd_deg']:.2f}) | "
                  f"{r['range_error_m']:+.2f} | {r['azimuth_error_deg']:+.5f} |")
    for name, rows in out.items():
        for w in rows["_warnings"]:
            print(f"{name}: warning: {w}")


if __name__ == "__main__":
    main()
