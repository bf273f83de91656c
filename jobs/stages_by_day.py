"""The SQL stages in one local DuckDB against the per-day build on a Dask cluster (issue 19).

    python jobs/stages_by_day.py SIM_DIR WAREHOUSE [--workers 2]

SIM_DIR is what `radar-bias simulate` wrote (logs/, sites.toml). The logs are ingested into
WAREHOUSE once (kept for the next run); then the stages are built twice over it, in this
process (as `ingest` without `--scheduler`) and per day on a new local cluster of `--workers`
worker processes (as with `--scheduler`), and every stage table of the two builds is compared
row for row in DuckDB (EXCEPT ALL both ways). Prints per stage: rows, seconds of each build
(per day: the tasks' seconds summed over the workers), and whether the tables are equal; then
wall and CPU seconds of each whole build (CPU: this process's threads for the local build, the
workers' for the per-day one).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pipeline.config import load_config
from pipeline.ingest import ingest
from pipeline.sites import load_sites
from pipeline.stages import STAGES, run_stages
from pipeline.warehouse import Warehouse
from pipeline.warehouse.cluster import dask_client
from pipeline.warehouse.layout import sql_str


def _cpu() -> float:
    return time.process_time()


def differing_rows(wh: Warehouse, name: str, a: str, b: str) -> tuple[int, int]:
    """Rows of stage ``name`` in generation ``a`` not in ``b`` and the other way (as multisets)."""
    con = wh._duckdb(wh.memory_limit)
    try:
        views = {}
        for g in (a, b):
            folder = wh.stage_dir(name, g)
            files = list(folder.rglob("*.parquet"))
            views[g] = (f"(SELECT * FROM read_parquet('{sql_str(str(folder))}/**/*.parquet', hive_partitioning = false))"
                        if files else None)
        if views[a] is None or views[b] is None:
            return (0, 0) if views[a] == views[b] else (-1, -1)
        ab = con.execute(f"SELECT count(*) FROM ({views[a]} EXCEPT ALL {views[b]})").fetchone()[0]
        ba = con.execute(f"SELECT count(*) FROM ({views[b]} EXCEPT ALL {views[a]})").fetchone()[0]
        return ab, ba
    finally:
        con.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("sim", type=Path)
    parser.add_argument("warehouse", type=Path)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    config = load_config().override(warehouse__path=str(args.warehouse), dask__n_workers=args.workers)
    wh = Warehouse.open(args.warehouse, create=True)
    if not wh.manifest_path.exists():
        t = time.perf_counter()
        result = ingest([args.sim / "logs"], load_sites(args.sim / "sites.toml"), wh, config)
        print(f"ingested {result.n_accepted:,} plots in {time.perf_counter() - t:.1f} s")
    t, c = time.perf_counter(), _cpu()
    local = run_stages(wh, config, force=True)
    local_wall, local_cpu = time.perf_counter() - t, _cpu() - c
    local_generation = wh.stage_generation()
    with dask_client(config) as client:
        before = client.run(_cpu)
        t = time.perf_counter()
        by_day = run_stages(wh, config, force=True, client=client)
        day_wall = time.perf_counter() - t
        after = client.run(_cpu)
    day_cpu = sum(after[w] - before[w] for w in after)
    day_generation = wh.stage_generation()  # the local one is kept as the previous generation
    print("| stage | rows | local s | per day: tasks' s (tasks) | equal |")
    print("|---|---|---|---|---|")
    for stage in STAGES:
        ab, ba = differing_rows(wh, stage.name, local_generation, day_generation)
        lo, dy = local[stage.name], by_day[stage.name]
        same = "yes" if ab == ba == 0 and lo["rows"] == dy["rows"] else f"NO ({ab}, {ba} rows differ)"
        print(f"| {stage.name} | {lo['rows']:,} | {lo['seconds']:.2f} | {dy['seconds']:.2f} ({dy['tasks']}) | {same} |")
    margins = {k: v["margin_s"] for k, v in by_day.items() if "margin_s" in v}
    print(f"| all stages, wall / CPU | | {local_wall:.1f} / {local_cpu:.1f} | {day_wall:.1f} / {day_cpu:.1f} "
          f"({args.workers} workers; margins {margins}) | |")


if __name__ == "__main__":
    main()
