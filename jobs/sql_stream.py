"""`radar-bias sql ... --format json|csv` on N rows: peak memory and time to the first byte.

    python jobs/sql_stream.py WAREHOUSE [--rows 10000000] [--format json] [--code DIR]

The rows are the warehouse's plots repeated (``SELECT p.* FROM plots p, range(k)``, cut to N by
``LIMIT``): real columns (timestamps, text, doubles). The command runs in a child process whose
output is read and counted as it comes; the peak RSS is the child's (``ru_maxrss`` of the
children). ``--code`` runs another checkout (say /work/main, for the figure before streaming).
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("warehouse")
    parser.add_argument("--rows", type=int, default=10_000_000)
    parser.add_argument("--format", default="json", choices=["json", "csv"])
    parser.add_argument("--code", default=str(ROOT))
    args = parser.parse_args()
    sys.path.insert(0, args.code)
    from pipeline.warehouse import Warehouse

    n_plots = Warehouse.open(args.warehouse).query("SELECT count(*) AS n FROM plots")["n"][0]
    k = -(-args.rows // n_plots)
    query = f"SELECT p.* FROM plots p, range({k}) LIMIT {args.rows}"
    cmd = [sys.executable, "-m", "pipeline.cli", "sql", query, "--format", args.format, "--warehouse", args.warehouse]
    t0 = time.perf_counter()  # the start-up alone (imports, views): a one-row query
    subprocess.run(cmd[:4] + ["SELECT 1"] + cmd[5:], capture_output=True, env={**os.environ, "PYTHONPATH": args.code})
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": args.code})
    first = proc.stdout.read(1)
    t_first = time.perf_counter() - t0
    size = len(first)
    newlines = first.count(b"\n")
    for block in iter(lambda: proc.stdout.read(1 << 20), b""):
        size += len(block)
        newlines += block.count(b"\n")
    err = proc.stderr.read().decode()
    proc.wait()
    total = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 2**20  # KiB -> GiB
    print(f"code {args.code}: {args.rows:,} rows as {args.format}: exit {proc.returncode}, {size / 2**30:.2f} GiB, "
          f"{newlines:,} lines; first byte after {t_first:.2f} s (a one-row query takes {startup:.2f} s), all after {total:.1f} s; peak RSS {peak:.2f} GiB "
          f"(machine shared){' ' + err.strip()[:300] if proc.returncode else ''}")


if __name__ == "__main__":
    main()
