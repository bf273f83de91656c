"""The ASTERIX path on pressure altitudes (issue 15): one simulation, as CSV and as ASTERIX.

    python jobs/pressure_asterix.py [--scenario pressure-tiny] [--seed N] [--workdir DIR]

The scenario's aircraft report pressure altitude (`pressure-tiny`: ISA+10, QNH sloping
across the network). The same simulation is written as CSV (altitude in feet) and as
per-radar CAT048 files (flight level I048/090 in 1/4 FL, range 1/256 NM, azimuth
360/2^16 deg, time 1/128 s), each ingested into its own warehouse; the parametric
estimate (height unknowns on) runs on both. Printed per radar and constant: the two
estimates, their difference, and the difference in the CSV estimate's sd; the ASTERIX
quantisation is the only difference between the inputs, so the difference must be a small
fraction of an sd.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from rich.console import Console
from rich.table import Table

from pipeline.config import load_config
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS
from pipeline.warehouse.cluster import dask_client


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenario", default="pressure-tiny", choices=sorted(SCENARIOS))
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--workdir", type=Path, default=None, help="where to keep the warehouses (default: a temp dir)")
    args = parser.parse_args(argv)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="pressure-asterix-"))
    config = load_config()
    scenario = SCENARIOS[args.scenario]
    outcomes = {}
    with dask_client(config) as client:
        for fmt in ("csv", "asterix"):
            net = simulate_and_ingest(scenario, args.seed, work / fmt, config, fmt)
            outcomes[fmt] = run_estimate(net.warehouse, net.config, "parametric", client=client)
    table = Table("radar", "constant", "CSV", "ASTERIX", "difference", "difference / sd", title=f"{args.scenario}, seed {args.seed}")
    csv, ast = (outcomes[f].radar_bias.sort("radar") for f in ("csv", "asterix"))
    worst = 0.0
    for a, b in zip(csv.iter_rows(named=True), ast.iter_rows(named=True)):
        for col, sd_col, fmt in (("range_bias_m", "range_bias_sd_m", ".3f"), ("azimuth_bias_deg", "azimuth_bias_sd_deg", ".5f")):
            diff = b[col] - a[col]
            worst = max(worst, abs(diff / a[sd_col]))
            table.add_row(a["radar"], col, f"{a[col]:{fmt}} ± {a[sd_col]:{fmt}}", f"{b[col]:{fmt}} ± {b[sd_col]:{fmt}}",
                          f"{diff:+{fmt}}", f"{diff / a[sd_col]:+.2f}")
    Console().print(table)
    print(f"largest |difference| / sd: {worst:.2f}; encounters CSV {outcomes['csv'].fields['n_encounters']}, "
          f"ASTERIX {outcomes['asterix'].fields['n_encounters']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
