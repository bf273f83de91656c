#!/usr/bin/env python3
"""Biases within the window (issue 17, ``--time-blocks``): the blocks follow a step, the
whole-window constants on steady data are unchanged, the change time from the joint search.

Per seed, the `constant` network (3 radars) over --hours of traffic from 08:00 UTC, three runs:
KOLT's azimuth bias stepping by --step deg in the middle of the traffic; steady (no step); a
daily thermal cycle of --drift deg on every radar's azimuth (largest at 14:00 UTC). Each is
estimated twice (parametric, no blocks and --time-blocks), and the change alarm is run on the
blocks' version. Prints Markdown tables (README, "Biases within the window").

    python jobs/time_blocks.py [--seeds 1,2] [--hours 3] [--flights 150] [--block 1h]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from pipeline.config import load_config
from pipeline.estimators.time_blocks import parse_duration
from pipeline.run import run_change_alarm, run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS, BiasDrift, BiasStep, with_movements

START = datetime(2026, 3, 6, 8, 0, tzinfo=timezone.utc)


def scenario(kind: str, hours: float, flights: int, step: float, drift: float):
    """The network with the step (at the middle of the traffic), steady, or the drift; the step time."""
    base = dataclasses.replace(SCENARIOS["constant"], hours=hours, n_flights=flights, start=START)
    at = START + timedelta(hours=hours / 2)
    if kind == "step":
        return with_movements(base, {"KOLT": [BiasStep("azimuth", at, step)]}), at
    if kind == "drift":
        return with_movements(base, None, {"*": [BiasDrift("azimuth", drift)]}), None
    return base, None


def drift_block_mean(amplitude: float, t0: float, t1: float, period_s: float = 86_400.0, peak_h: float = 14.0) -> float:
    """The mean over [t0, t1] of the simulator's drift, amplitude * cos(2 pi (t - peak) / period)."""
    k = 2 * np.pi / period_s
    peak = peak_h * 3600.0
    return float(amplitude * (np.sin(k * (t1 - peak)) - np.sin(k * (t0 - peak))) / (k * (t1 - t0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="1,2")
    parser.add_argument("--hours", type=float, default=3.0)
    parser.add_argument("--flights", type=int, default=150)
    parser.add_argument("--step", type=float, default=0.08)
    parser.add_argument("--drift", type=float, default=0.02)
    parser.add_argument("--block", default="1h")
    parser.add_argument("--kinds", default="step,steady,drift")
    args = parser.parse_args()
    from distributed import Client, LocalCluster

    block_s = parse_duration(args.block)
    blocks_rows, totals, alarms = [], [], []
    with tempfile.TemporaryDirectory() as tmp, LocalCluster(n_workers=2, threads_per_worker=1,
                                                            dashboard_address=":0") as cluster, Client(cluster) as client:
        for seed in [int(s) for s in args.seeds.split(",") if s]:
            for kind in args.kinds.split(","):
                scen, at = scenario(kind, args.hours, args.flights, args.step, args.drift)
                net = simulate_and_ingest(scen, seed, Path(tmp) / f"{kind}-{seed}", load_config())
                plain = run_estimate(net.warehouse, net.config, "parametric", client=client)
                config = net.config.override(parametric__time_block_s=block_s)
                blocked = run_estimate(net.warehouse, config, "parametric", client=client)
                truth = {r.site.id: r for r in scen.radars}
                for a, c in zip(plain.radar_bias.sort("radar").to_dicts(), blocked.radar_bias.sort("radar").to_dicts()):
                    totals.append((kind, seed, a["radar"], a["azimuth_bias_deg"], a["azimuth_bias_sd_deg"],
                                   c["azimuth_bias_deg"], a["range_bias_m"], c["range_bias_m"],
                                   a["azimuth_bias_deg"] - truth[a["radar"]].azimuth_bias_deg))
                rows = net.warehouse.query(
                    "SELECT radar, term, time_from, time_to, estimate, sd, n_plots FROM radar_bias_blocks "
                    "WHERE version = ? AND term = 'azimuth' ORDER BY radar, time_from", params=[blocked.version])
                for r in rows.to_dicts():
                    true = truth[r["radar"]].azimuth_bias_deg
                    mid = r["time_from"] + (r["time_to"] - r["time_from"]) / 2
                    if kind == "drift":
                        true = true + drift_block_mean(args.drift, r["time_from"].timestamp(), r["time_to"].timestamp())
                    if kind == "step" and r["radar"] == "KOLT":
                        # the block's true mean: the step's share of the block
                        t0, t1 = r["time_from"].timestamp(), r["time_to"].timestamp()
                        share = float(np.clip((t1 - at.timestamp()) / (t1 - t0), 0, 1))
                        true = true + args.step * share
                    blocks_rows.append((kind, seed, r["radar"], r["time_from"], mid, r["estimate"], r["sd"],
                                        r["n_plots"], true))
                changes = run_change_alarm(net.warehouse, config, blocked)
                for c in changes.to_dicts():
                    err = (c["change_time"] - at).total_seconds() if at is not None else float("nan")
                    alarms.append((kind, seed, c["radar"], c["term"], c["change_time"], err, c["change_time_sd_s"],
                                   c["delta"], c["delta_sd"], c["significance"], c["threshold"]))
                if not changes.height:
                    alarms.append((kind, seed, "-", "-", None, float("nan"), float("nan"), float("nan"),
                                   float("nan"), float("nan"), float("nan")))
                print(f"{kind} seed {seed}: versions {plain.version}, {blocked.version}; "
                      f"blocks {blocked.timings.get('time_blocks_s', 0):.1f} s", flush=True)
    print("\n| run | seed | radar | block from (UTC) | azimuth estimate deg | sd | truth (block mean) | error / sd | plots |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind, seed, radar, t0, _, est, sd, n, true in blocks_rows:
        print(f"| {kind} | {seed} | {radar} | {t0:%H:%M} | {est:+.4f} | {sd:.4f} | {true:+.4f} | "
              f"{(est - true) / sd:+.1f} | {n:,} |")
    # the blocks' information-weighted mean per radar (azimuth), against the whole-window constant
    wmean = {}
    for kind, seed, radar, _, _, est, sd, _, _ in blocks_rows:
        a, w = wmean.get((kind, seed, radar), (0.0, 0.0))
        wmean[(kind, seed, radar)] = (a + est / sd**2, w + 1 / sd**2)
    print("\n| run | seed | radar | azimuth, no blocks deg (sd) | radar_bias with blocks | blocks' weighted mean "
          "(diff / sd) | range, no blocks m | with blocks | azimuth error deg |")
    print("|---|---|---|---|---|---|---|---|---|")
    for kind, seed, radar, a, sd, c, ra, rc, err in totals:
        s_, w_ = wmean.get((kind, seed, radar), (float("nan"), 1.0))
        m = s_ / w_
        print(f"| {kind} | {seed} | {radar} | {a:+.5f} ({sd:.5f}) | {c:+.5f} | {m:+.5f} ({(m - a) / sd:+.2f}) | "
              f"{ra:+.2f} | {rc:+.2f} | {err:+.5f} |")
    print("\n| run | seed | radar | term | change_time | error | sd | delta | delta sd | z / threshold |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind, seed, radar, term, t, err, tsd, d, dsd, z, thr in alarms:
        if t is None:
            print(f"| {kind} | {seed} | none | | | | | | | |")
        else:
            print(f"| {kind} | {seed} | {radar} | {term} | {t:%H:%M:%S} | {err:+.0f} s | {tsd:.0f} s | {d:+.4f} | "
                  f"{dsd:.4f} | {z:.1f} / {thr:.2f} |")


if __name__ == "__main__":
    main()
