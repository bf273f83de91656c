#!/usr/bin/env python3
"""The change alarm on simulated nights (README, "Biases over time"; issue 17's must-show runs).

For each seed: ten simulated days of the `constant` network (--hours of traffic each, from
08:00 UTC), one new day a night into an archive, one nightly run a night (parametric only, no
report; the rolling window of --window-days). In the step runs KOLT's azimuth bias steps by
+0.08 deg in the middle of night 6's traffic; in the drift run every radar's azimuth bias has a
daily cycle of 0.02 deg amplitude and nothing steps. Prints, per run, every bias_changes row
against the truth, and the false-alarm and detection counts; --json writes them.

    python jobs/bias_changes.py --seeds 1,2,3,4,5 --drift-seeds 1 --workdir /tmp/changes
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

from pipeline.config import load_config
from pipeline.jobs.nightly import run_nightly
from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import SCENARIOS, BiasDrift, BiasStep, simulate, with_movements
from pipeline.warehouse import Warehouse

FIRST_DAY = datetime(2026, 3, 1, 8, 0, tzinfo=timezone.utc)


def night_scenario(day: int, hours: float, flights: int, step_size: float, drift: float):
    """Day ``day`` (1-based) of the network, with the step (in night 6's middle) or the drift."""
    start = FIRST_DAY + timedelta(days=day - 1)
    base = dataclasses.replace(SCENARIOS["constant"], hours=hours, n_flights=flights, start=start)
    step_at = FIRST_DAY + timedelta(days=5, hours=hours / 2)
    steps = {"KOLT": [BiasStep("azimuth", step_at, step_size)]} if step_size else {}
    drifts = {"*": [BiasDrift("azimuth", drift)]} if drift else {}
    return with_movements(base, steps, drifts), step_at


def run(seed: int, workdir: Path, args, step_size: float, drift: float, client) -> dict:
    """Ten nights of one seed: every nightly's exit code and bias_changes rows."""
    root = workdir / f"{'step' if step_size else 'drift'}-{seed}"
    shutil.rmtree(root, ignore_errors=True)
    archive = root / "archive"
    config = load_config().override(warehouse__path=str(root / "warehouse"))
    warehouse = Warehouse.from_config(config, create=True)
    nights = []
    step_at = None
    for day in range(1, args.nights + 1):
        scenario, step_at = night_scenario(day, args.hours, args.flights, step_size, drift)
        sim = simulate(scenario, seed * 100 + day)
        files = write_simulation(sim, root / f"sim{day}", truth_tables=False)
        shutil.copytree(files["logs"], archive / f"day{day}")
        t0 = time.perf_counter()
        result = run_nightly(archive, files["sites"], warehouse, config, window_days=args.window_days,
                             algorithms=("parametric",), client=client, say=lambda *_: None, report=False)
        version = result.record.get("versions", {}).get("parametric")
        nights.append({"night": day, "exit_code": result.exit_code, "version": version,
                       "seconds": round(time.perf_counter() - t0, 1), "changes": result.record.get("changes", [])})
        print(f"  seed {seed} night {day}: exit {result.exit_code}, version {version}, "
              f"{len(nights[-1]['changes'])} change(s), {nights[-1]['seconds']} s", flush=True)
    return {"seed": seed, "step_at": step_at.isoformat() if step_size else None, "nights": nights}


def summarise(result: dict, step_size: float) -> dict:
    """Detections (the right radar, term and night, time within 20 min, delta within 0.01 deg)
    and false alarms (every other row)."""
    step_at = datetime.fromisoformat(result["step_at"]) if result["step_at"] else None
    detected, false_alarms, rows = 0, 0, []
    for night in result["nights"]:
        for c in night["changes"]:
            t = c["change_time"] if isinstance(c["change_time"], datetime) else datetime.fromisoformat(str(c["change_time"]))
            row = {"night": night["night"], "radar": c["radar"], "term": c["term"], "change_time": t.isoformat(),
                   "change_time_sd_s": c["change_time_sd_s"], "delta": c["delta"], "delta_sd": c["delta_sd"],
                   "significance": c["significance"], "threshold": c["threshold"]}
            hit = (step_at is not None and night["night"] == 6 and c["radar"] == "KOLT" and c["term"] == "azimuth")
            if hit:
                row["time_error_s"] = (t - step_at).total_seconds()
                row["delta_error"] = c["delta"] - step_size
                hit = abs(row["time_error_s"]) <= 1200 and abs(row["delta_error"]) <= 0.01
            detected += hit
            false_alarms += not hit
            rows.append(row | {"correct": bool(hit)})
    return {"seed": result["seed"], "detected": detected, "false_alarms": false_alarms, "rows": rows,
            "seconds": sum(n["seconds"] for n in result["nights"])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="1,2,3,4,5", help="seeds of the step runs")
    parser.add_argument("--drift-seeds", default="1", help="seeds of the drift runs ('' none)")
    parser.add_argument("--nights", type=int, default=10)
    parser.add_argument("--hours", type=float, default=2.0, help="traffic per day")
    parser.add_argument("--flights", type=int, default=200, help="flights per day")
    parser.add_argument("--window-days", type=int, default=3)
    parser.add_argument("--step", type=float, default=0.08, help="azimuth step of KOLT in night 6, deg")
    parser.add_argument("--drift", type=float, default=0.02, help="amplitude of the daily azimuth cycle, deg")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/radar-bias-changes"))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    from distributed import Client, LocalCluster

    summaries = {"step": [], "drift": []}
    with LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0") as cluster, Client(cluster) as client:
        for seed in [int(s) for s in args.seeds.split(",") if s]:
            print(f"step run, seed {seed}", flush=True)
            summaries["step"].append(summarise(run(seed, args.workdir, args, args.step, 0.0, client), args.step))
        for seed in [int(s) for s in args.drift_seeds.split(",") if s]:
            print(f"drift run, seed {seed}", flush=True)
            summaries["drift"].append(summarise(run(seed, args.workdir, args, 0.0, args.drift, client), 0.0))
    print("\n| run | seed | detected | false alarms | change_time error | delta error | significance / threshold |")
    print("|---|---|---|---|---|---|---|")
    for kind, items in summaries.items():
        for s in items:
            hits = [r for r in s["rows"] if r["correct"]]
            err_t = f"{hits[0]['time_error_s']:+.0f} s (sd {hits[0]['change_time_sd_s']:.0f} s)" if hits else "-"
            err_d = f"{hits[0]['delta_error']:+.4f} deg (sd {hits[0]['delta_sd']:.4f})" if hits else "-"
            sig = f"{hits[0]['significance']:.1f} / {hits[0]['threshold']:.2f}" if hits else "-"
            print(f"| {kind} | {s['seed']} | {s['detected']} | {s['false_alarms']} | {err_t} | {err_d} | {sig} |")
            for r in s["rows"]:
                if not r["correct"]:
                    print(f"|   false alarm | night {r['night']} | {r['radar']} {r['term']} | {r['change_time']} | "
                          f"{r['delta']:+.4g} | {r['significance']:.1f} / {r['threshold']:.2f} | |")
    total = {k: (sum(s["detected"] for s in v), sum(s["false_alarms"] for s in v)) for k, v in summaries.items()}
    print(f"\nstep runs: {total['step'][0]} detections of {len(summaries['step'])}, {total['step'][1]} false alarms; "
          f"drift runs: {total['drift'][1]} false alarms")
    if args.json:
        args.json.write_text(json.dumps(summaries, indent=1, default=str))


if __name__ == "__main__":
    main()
