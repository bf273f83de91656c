"""The field estimators against their plain reference on one simulated scenario: the same numbers?

    PYTHONPATH=. python jobs/field_reference_check.py [--scenario tiny] [--seed 1] [--hours H]
                                                     [--estimators nonparametric,time-robust] [--workdir DIR]

Simulates and ingests the scenario, then per field estimator: the pipeline's estimate
(``run_estimate`` on a local Dask cluster, published as a version) and the plain reference
(``pipeline/jobs/field_reference.py``: one process, no Dask, numpy kernels, heights as the
estimate kept them), each timed. Prints the largest difference of their fields relative to
the column's largest magnitude (as ``golden_close`` does) and in the estimate's sds, of their
sds, and of the time biases; the (radar, cell) only one publishes; and the reference's time over
the estimate's. Exits 1 if a field differs by more than ``--rtol`` (1e-9) relative. What
`radar-bias benchmark` prints beside its field estimates, without the rest of the benchmark.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.config import load_config
from pipeline.jobs.field_reference import FIELD_ALGORITHMS, field_apart, field_reference
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import scenario_by_name
from pipeline.warehouse.cluster import dask_client


def relative_gap(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| over max(|a|, |b|): the difference relative to the column's largest magnitude."""
    scale = max(float(np.max(np.abs(a), initial=0.0)), float(np.max(np.abs(b), initial=0.0)))
    return float(np.max(np.abs(a - b), initial=0.0)) / scale if scale > 0 else 0.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="tiny")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--hours", type=float, default=None)
    parser.add_argument("--estimators", default=",".join(FIELD_ALGORITHMS))
    parser.add_argument("--rtol", type=float, default=1e-9)
    parser.add_argument("--workdir", default=None)
    args = parser.parse_args()
    config = load_config()
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-field-ref-"))
    net = simulate_and_ingest(scenario_by_name(args.scenario, args.hours), args.seed, work, config)
    print(f"{args.scenario}, seed {args.seed}: {net.sim.plots.height:,} plots ({work})")
    bad = 0
    with dask_client(net.config) as client:
        for algorithm in [e.strip() for e in args.estimators.split(",") if e.strip()]:
            t0 = time.perf_counter()
            outcome = run_estimate(net.warehouse, net.config, algorithm, client=client)
            estimate_s = time.perf_counter() - t0
            ref = field_reference(net.warehouse, net.config, algorithm)
            est, plain = outcome.estimator, ref.estimator
            keys = ["radar", "cell"]
            both = est.bias_field_.join(plain.bias_field_, on=keys, how="inner", suffix="_ref")
            gaps = {c: relative_gap(both[c].to_numpy(), both[f"{c}_ref"].to_numpy())
                    for c in ("shift_east_m", "shift_north_m", "sd_east_m", "sd_north_m")}
            apart = field_apart(plain, est)
            line = (f"{algorithm}: {both.height:,} (radar, cell) in both, {int(apart['cells_only_one'])} in one only; "
                    f"shifts {max(gaps['shift_east_m'], gaps['shift_north_m']):.2e} relative "
                    f"({apart['shift']:.2e} sd), sds {max(gaps['sd_east_m'], gaps['sd_north_m']):.2e} relative")
            if hasattr(est, "time_bias_"):
                line += (f", time biases {relative_gap(est.time_bias_, plain.time_bias_):.2e} relative "
                         f"({apart['time_bias']:.2e} sd)")
            worst = max(gaps.values())
            bad += worst > args.rtol or apart["cells_only_one"] > 0
            print(line + ("  BEYOND rtol" if worst > args.rtol else ""))
            print(f"    estimate (pipeline, Dask) {estimate_s:.2f} s, plain reference {ref.seconds:.2f} s: "
                  f"{ref.seconds / estimate_s:.2f}x as fast as the reference")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
