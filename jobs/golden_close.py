"""How far the pipeline's tables are from the pinned golden tables, column by column.

    PYTHONPATH=. python jobs/golden_close.py [--rtol 1e-9] [--tables DIR] [--against DIR]

tests/test_golden.py pins 16 tables to 1e-9 relative (``table_gap``). A change that only
reorders floating-point sums (the compiled encounter fits of issue 19) moves numbers by ~1e-13:
before such a change regenerates the golden tables, this job runs the pipeline on the pinned input
(tests/fixtures/golden/input, one local Dask cluster) and checks every table against the
pinned one: the same rows and columns, non-float columns equal, every float within
``rtol`` relative (of the column's largest magnitude). It prints the largest relative
difference per table and exits 1 if any is beyond ``rtol``. ``--against DIR`` compares with
the tables another run kept (``--tables DIR``) instead of the pinned ones: how far one change
moves them when another, meant to move them, is already in both.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_golden import EXPECTED, golden_tables, table_gap  # noqa: E402

from pipeline.config import load_config  # noqa: E402
from pipeline.warehouse.cluster import dask_client  # noqa: E402


def sd_gap(actual: pl.DataFrame, expected: pl.DataFrame) -> float:
    """radar_bias: the largest difference of an estimate in its own published sd."""
    worst = 0.0
    for col in actual.columns:
        if col.endswith("_sd_m") or col.endswith("_sd_deg") or col.endswith("_sd_ppm") or col.endswith("_sd_s"):
            value = col.replace("_sd", "")
            if value in actual.columns:
                d = (actual[value] - expected[value]).abs() / expected[col]
                worst = max(worst, float(d.max() or 0.0))
    return worst


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rtol", type=float, default=1e-9)
    parser.add_argument("--tables", type=Path, default=None,
                        help="keep the run's tables here; if they are there already, compare them without a run")
    parser.add_argument("--against", type=Path, default=None,
                        help="compare with the tables another run kept here (--tables) instead of the pinned ones")
    args = parser.parse_args()
    expected_dir = args.against or EXPECTED
    if args.tables and any(args.tables.glob("*.parquet")):
        tables = {p.stem: pl.read_parquet(p) for p in sorted(args.tables.glob("*.parquet"))}
    else:
        config = load_config(None)
        with tempfile.TemporaryDirectory() as work, dask_client(config) as client:
            tables = golden_tables(Path(work), config, client)
        if args.tables:
            args.tables.mkdir(parents=True, exist_ok=True)
            for name, frame in tables.items():
                frame.write_parquet(args.tables / f"{name}.parquet")
    bad = 0
    for name, actual in tables.items():
        expected = pl.read_parquet(expected_dir / f"{name}.parquet")
        gap, where = table_gap(actual, expected)
        bad += gap > args.rtol
        print(f"{name:18s} largest relative difference {gap:.2e} {where}{'  BEYOND rtol' if gap > args.rtol else ''}")
        if name == "radar_bias":
            for version, part in actual.group_by("version", maintain_order=True):
                old = expected.filter(pl.col("version") == version[0])
                print(f"    version {version[0]}: largest relative difference {table_gap(part, old)[0]:.2e} "
                      f"{table_gap(part, old)[1]}, largest difference {sd_gap(part, old):.2e} sd")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
