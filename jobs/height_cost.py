"""What the height unknowns cost the field estimates: CPU seconds with heights on against off.

    PYTHONPATH=. python jobs/height_cost.py [--workdir DIR] [--rounds 7] [--estimators nonparametric,time-robust]
                                            [--plain] [--unpooled]

Simulates scenario ``constant`` at scale 1 (seed 1, the benchmark's network) into ``DIR`` once
(kept there for the next run), then, per round and estimator, fits the estimate once with
``heights.terms = ""`` and once with the default heights, each in a fresh process, in one
process without Dask, with no kept heights (``encounter_heights`` emptied first) and BLAS on
one thread, and records its CPU seconds. On a shared machine CPU seconds swing with the
load as much as the heights cost, so the figure is the median over rounds of each round's
on / off ratio (README, "The height unknowns' cost in the nonparametric estimate").
``--plain``: the plain numpy height fits (``parametric.compiled_fits = false``). ``--unpooled``:
a third estimate per round, heights on with the pooled height prior off (``heights.pooled_prior
= false``), so the pooled prior's own cost is in the same rounds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def one(warehouse: str, algorithm: str, state: str, plain: bool) -> float:
    """CPU seconds of one field estimate in this process (heights ``on``, ``off``, or on with the pooled
    prior off: ``unpooled``)."""
    from threadpoolctl import threadpool_limits

    from pipeline import schemas
    from pipeline.config import load_config
    from pipeline.estimators.nonparametric import NonparametricEstimator
    from pipeline.estimators.time_robust import TimeRobustEstimator
    from pipeline.warehouse import Warehouse
    from pipeline.warehouse.cluster import WarehouseParts

    over = {"warehouse__path": warehouse}
    if plain:
        over["parametric__compiled_fits"] = False
    if state == "off":
        over["heights__terms"] = ""
    elif state == "unpooled":
        over["heights__pooled_prior"] = False
    cfg = load_config(None).override(**over)
    estimator = (NonparametricEstimator if algorithm == "nonparametric" else TimeRobustEstimator).from_config(cfg)
    with threadpool_limits(1):
        source = WarehouseParts(Warehouse.from_config(cfg), cfg)
        try:
            source.write_stage("encounter_heights", schemas.ENCOUNTER_HEIGHTS.schema.empty_table())  # none kept
            t0 = time.process_time()
            estimator.fit(source)
            return time.process_time() - t0
        finally:
            source.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", default=None, help="where the simulated warehouse is (made on the first run)")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--estimators", default="nonparametric,time-robust", help="comma-separated")
    parser.add_argument("--plain", action="store_true", help="the plain numpy height fits (parametric.compiled_fits = false)")
    parser.add_argument("--unpooled", action="store_true",
                        help="also heights on with the pooled prior off (heights.pooled_prior = false), each round")
    parser.add_argument("--one", nargs=3, metavar=("WAREHOUSE", "ALGORITHM", "ON_OFF"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(f"CPU {one(args.one[0], args.one[1], args.one[2], args.plain):.4f}")
        return 0
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-height-cost-"))
    warehouse = work / "warehouse"
    if not (warehouse / "stages").exists():
        from pipeline.config import load_config
        from pipeline.run import run_stages, simulate_and_ingest
        from pipeline.simulation.simulate import SCENARIOS

        net = simulate_and_ingest(SCENARIOS["constant"], 1, work, load_config(None))
        run_stages(net.warehouse, net.config)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    runs: dict[tuple[str, str], list[float]] = {}
    for r in range(args.rounds):
        for algorithm in args.estimators.split(","):
            for state in ("off", "on") + (("unpooled",) if args.unpooled else ()):
                out = subprocess.run([sys.executable, __file__, "--one", str(warehouse), algorithm, state]
                                     + (["--plain"] if args.plain else []), env=env, capture_output=True, text=True,
                                     check=True).stdout
                cpu = float(next(line for line in out.splitlines() if line.startswith("CPU ")).split()[1])
                runs.setdefault((algorithm, state), []).append(cpu)
                print(f"round {r + 1}: {algorithm} heights {state}: {cpu:.2f} s CPU (load {os.getloadavg()[0]:.1f})",
                      flush=True)
    for algorithm in args.estimators.split(","):
        off, on = runs[(algorithm, "off")], runs[(algorithm, "on")]
        ratios = sorted(b / a - 1 for a, b in zip(off, on))
        print(f"{algorithm}: heights off {statistics.median(off):.2f} s CPU (median), on {statistics.median(on):.2f} s; "
              f"cost +{100 * statistics.median(ratios):.0f} % (median of {len(ratios)} rounds' on / off; "
              f"{100 * ratios[0]:+.0f} to {100 * ratios[-1]:+.0f} %)")
        if args.unpooled:
            bare = runs[(algorithm, "unpooled")]
            ratios = sorted(b / a - 1 for a, b in zip(off, bare))
            pool = sorted(b / a - 1 for a, b in zip(bare, on))
            print(f"{algorithm}: heights on, pooled prior off {statistics.median(bare):.2f} s CPU (median); cost "
                  f"{100 * statistics.median(ratios):+.0f} % ({100 * ratios[0]:+.0f} to {100 * ratios[-1]:+.0f} %); "
                  f"the pooled prior's own: {100 * statistics.median(pool):+.0f} % "
                  f"({100 * pool[0]:+.0f} to {100 * pool[-1]:+.0f} %)")
    print(f"warehouse in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
