"""Each SQL stage's wall and CPU seconds on a warehouse, and its tables against a kept copy.

    PYTHONPATH=. python jobs/stage_times.py WAREHOUSE [--keep DIR] [--against DIR]

Builds the stages (``run_stages``, forced) on WAREHOUSE, a copy of an ingested warehouse (the
stages are rebuilt in it: never the original), and prints per stage its rows, wall seconds and
CPU seconds (user + sys of this process, all DuckDB threads: on a shared machine the figure that
means something; wall is inflated by the others' load). ``--keep DIR`` copies the built SQL
stage tables there; ``--against DIR`` compares them with tables kept so by another run (an older
commit): rows, ``EXCEPT ALL`` both ways, and, for every table written in its rows' order (all but
track_plots), row by row in file order. Exits 1 if any table differs. Issue 19: what the stages
cost beside the ingest.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import time
from pathlib import Path

import duckdb

from pipeline.config import load_config
from pipeline.stages import executor
from pipeline.stages.registry import STAGES
from pipeline.stages.state import run_stages
from pipeline.warehouse import Warehouse

UNORDERED = ("track_plots",)  # written in no particular order (sql/track_plots.sql)


def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def time_stages(warehouse: Warehouse, config) -> dict[str, tuple[float, float, int]]:
    """{stage: (wall s, CPU s, rows)} of one forced build."""
    per, build = {}, executor.build_stage

    def timed(wh, con, stage, cfg, generation=None):
        c0, t0 = cpu_seconds(), time.perf_counter()
        rows = build(wh, con, stage, cfg, generation)
        per[stage.name] = (time.perf_counter() - t0, cpu_seconds() - c0, rows)
        return rows

    executor.build_stage = timed
    try:
        run_stages(warehouse, config, force=True)
    finally:
        executor.build_stage = build
    return per


def compare(kept: Path, built: Path, name: str, con) -> tuple[bool, str]:
    """Whether stage table ``name`` is the same in both folders, and how far."""
    a, b = (f"read_parquet('{d / name}/**/*.parquet', hive_partitioning = false)" for d in (kept, built))
    na, nb = (con.execute(f"SELECT count(*) FROM {x}").fetchone()[0] for x in (a, b))
    ab = con.execute(f"SELECT count(*) FROM (FROM {a} EXCEPT ALL FROM {b})").fetchone()[0]
    ba = con.execute(f"SELECT count(*) FROM (FROM {b} EXCEPT ALL FROM {a})").fetchone()[0]
    same_schema = con.execute(f"DESCRIBE FROM {a}").fetchall() == con.execute(f"DESCRIBE FROM {b}").fetchall()
    files = [sorted(str(p.relative_to(d / name)) for p in (d / name).rglob("*.parquet")) for d in (kept, built)]
    out_of_place = 0
    if name not in UNORDERED and files[0] == files[1]:
        cols = [r[0] for r in con.execute(f"DESCRIBE FROM {a}").fetchall()]
        differ = " OR ".join(f'x."{c}" IS DISTINCT FROM y."{c}"' for c in cols)
        for f in files[0]:
            x, y = (f"(SELECT *, row_number() OVER () AS _n FROM read_parquet('{d / name / f}'))" for d in (kept, built))
            out_of_place += con.execute(f"SELECT count(*) FROM {x} AS x FULL JOIN {y} AS y USING (_n) WHERE {differ}").fetchone()[0]
    ok = na == nb and ab == ba == 0 and same_schema and files[0] == files[1] and out_of_place == 0
    order = "-" if name in UNORDERED else f"{out_of_place} out of place"
    return ok, (f"rows {na:,} / {nb:,}, kept-built {ab}, built-kept {ba}, files {len(files[0])}/{len(files[1])}, "
                f"schema {'same' if same_schema else 'differs'}, order {order}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("warehouse")
    parser.add_argument("--keep", help="copy the built SQL stage tables into this folder")
    parser.add_argument("--against", help="compare the built SQL stage tables with those kept in this folder")
    args = parser.parse_args(argv)
    config = load_config().override(warehouse__path=args.warehouse)
    warehouse = Warehouse.from_config(config)
    c0, t0 = cpu_seconds(), time.perf_counter()
    per = time_stages(warehouse, config)
    wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
    for name, (w, c, rows) in per.items():
        print(f"{name:16s} rows {rows:>10,}  wall {w:7.2f} s  cpu {c:7.2f} s")
    print(f"{'all stages':16s} {'':15s}  wall {wall:7.2f} s  cpu {cpu:7.2f} s")
    built = warehouse.root / "stages" / warehouse.stage_generation()
    names = [s.name for s in STAGES]
    if args.keep:
        for name in names:
            shutil.rmtree(Path(args.keep) / name, ignore_errors=True)
            shutil.copytree(built / name, Path(args.keep) / name)
    if not args.against:
        return 0
    con, ok = duckdb.connect(), True
    con.execute("SET TimeZone = 'UTC'")
    for name in names:
        same, how = compare(Path(args.against), built, name, con)
        ok &= same
        print(f"{name:16s} {'same' if same else 'DIFFERS'}: {how}")
    con.close()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
