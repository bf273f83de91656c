"""Primary radars against the truth: the parametric estimate with a primary-only radar, the links
under large biases, and the account of what was left out.

    python -m pipeline.jobs.primary_accuracy [--workdir DIR] [--seed N] [--hours H]

Scenarios (3 radars, 4 h by default): ``constant`` (all SSR: the reference bounds), ``primary``
(KOLT primary-only, 120 m and 0.15 deg), ``primary-large`` (KOLT 1 km and 1 deg), ``psr-ssr``
(BERZ PSR + SSR). Each is simulated, ingested and estimated (parametric, nonlinear, range and
azimuth) on one local Dask cluster. Printed: per radar the estimate, sd, error, error / sd and
whether it meets 5 m / 0.005 deg and 4 sd; per scenario the share of the primary plots linked
(and of the primary tracks), the ambiguous ones, and the version's plot account and warnings.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from pipeline.config import load_config
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import scenario_by_name
from pipeline.warehouse.cluster import dask_client

SCENARIOS = ("constant", "primary", "primary-large", "psr-ssr")
BOUNDS = {"range_bias_m": ("range_bias_sd_m", 5.0), "azimuth_bias_deg": ("azimuth_bias_sd_deg", 0.005),
          "psr_range_bias_m": ("psr_range_bias_sd_m", 5.0), "psr_azimuth_bias_deg": ("psr_azimuth_bias_sd_deg", 0.005)}

LINK_SQL = """
    SELECT radar, count(*) AS plots, count(*) FILTER (WHERE status = 'linked') AS linked,
           count(DISTINCT track_id) AS tracks, count(DISTINCT track_id) FILTER (WHERE status = 'linked') AS linked_tracks,
           count(DISTINCT track_id) FILTER (WHERE status = 'ambiguous link') AS ambiguous_tracks,
           any_value(range_bias_m) AS assoc_range_bias_m, any_value(azimuth_bias_deg) AS assoc_azimuth_bias_deg
    FROM primary_plots GROUP BY radar ORDER BY radar
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=None)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--hours", type=float, default=None, help="override the scenarios' 4 hours")
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    args = parser.parse_args()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-primary-"))
    console = Console(width=160)
    table = Table("scenario", "radar", "constant", "truth", "estimate", "sd", "error", "error/sd", "ok")
    links = Table("scenario", "radar", "primary plots", "linked", "share", "tracks linked", "ambiguous tracks",
                  "association's own bias", "radar's plots used")
    failures = 0
    notes = []
    config = load_config()
    with dask_client(config) as client:
        for name in args.scenarios.split(","):
            scenario = scenario_by_name(name, hours=args.hours)
            t0 = time.perf_counter()
            net = simulate_and_ingest(scenario, args.seed, work / name, config)
            t1 = time.perf_counter()
            out = run_estimate(net.warehouse, net.config, "parametric", client=client)
            t2 = time.perf_counter()
            truth = {r.site.id: r for r in scenario.radars}
            for row in out.radar_bias.iter_rows(named=True):
                t = truth[row["radar"]]
                for col, (sd_col, bound) in BOUNDS.items():
                    if col.startswith("psr_") and t.sensor != "psr+ssr":
                        continue
                    if row[col] is None:  # a PSR + SSR radar whose PSR constants were not estimated
                        failures += 1
                        table.add_row(name, f"{row['radar']} ({t.sensor})", col, f"{getattr(t, col):g}", "none", "", "", "", "NO")
                        continue
                    err, sd = row[col] - getattr(t, col), row[sd_col]
                    ok = abs(err) <= bound and abs(err) <= 4 * sd
                    failures += not ok
                    table.add_row(name, f"{row['radar']} ({t.sensor})", col, f"{getattr(t, col):g}", f"{row[col]:.4f}",
                                  f"{sd:.4f}", f"{err:+.4f}", f"{err / sd:+.2f}", "yes" if ok else "NO")
            account = json.loads(out.fields["plot_account"])
            for r in net.warehouse.query(LINK_SQL).iter_rows(named=True):
                used = account[r["radar"]]
                links.add_row(name, r["radar"], f"{r['plots']:,}", f"{r['linked']:,}", f"{r['linked'] / r['plots']:.1%}",
                              f"{r['linked_tracks']} of {r['tracks']}", str(r["ambiguous_tracks"]),
                              "" if r["assoc_range_bias_m"] is None else
                              f"{r['assoc_range_bias_m']:.1f} m, {r['assoc_azimuth_bias_deg']:.4f} deg",
                              f"{used['used']:,} of {used['plots']:,} ({used['used'] / used['plots']:.1%})")
            notes.append(f"{name}: {net.sim.plots.height:,} plots; simulate + ingest {t1 - t0:.1f} s, estimate {t2 - t1:.1f} s")
            notes.append(f"  plot account: {json.dumps(json.loads(out.fields['plot_account']))}")
            notes += [f"  warning: {w}" for w in out.warnings]
    console.print(table)
    console.print(links)
    for note in notes:
        console.print(note)
    console.print(f"{failures} constant(s) outside 5 m / 0.005 deg or 4 sd; files in {work}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
