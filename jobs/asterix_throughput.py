#!/usr/bin/env python3
"""ASTERIX decoder throughput on a large synthetic CAT048 file, and ingest of it.

    python jobs/asterix_throughput.py [--records 1000000] [--workdir DIR]

Writes N CAT048 records (Mode S, with I048/010, 140, 020, 040, 070, 090, 220, 161:
the items a real monoradar feed carries for every plot, 21-24 bytes each) as a raw
file and as a dual-LAN pcap (40 records a datagram), and prints a table: decoding
alone (FSPEC walk), decoding with every field extracted, and the whole ingest
(validation, placement, Parquet) of each file, in records per second.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.formats import asterix, captures
from pipeline.config import load_config
from pipeline.ingest import ingest
from pipeline.sites import Site
from pipeline.warehouse import Warehouse


def synthetic(n: int, seed: int = 1) -> bytes:
    rng = np.random.default_rng(seed)
    tod = np.sort(rng.uniform(0, 86000, n))
    return asterix.encode_cat048(
        25, 3, tod, rng.uniform(5e3, 3.5e5, n), rng.uniform(0, 360, n), np.round(rng.uniform(50, 400, n) * 4) / 4,
        rng.integers(0, 2**24, n), rng.integers(0, 4096, n), rng.integers(0, 4096, n),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=1_000_000)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="asterix-bench-"))
    n = args.records
    data = synthetic(n)
    rows = []

    t = time.perf_counter()
    decoded = asterix.decode(data)
    rows.append(("decode (FSPEC walk, item offsets)", n, time.perf_counter() - t))
    t = time.perf_counter()
    decoded = asterix.decode(data)
    asterix.cat048_fields(data, decoded)
    rows.append(("decode + all mapped fields", n, time.perf_counter() - t))
    assert len(decoded.records[48]["offset"]) == n and not decoded.rejects

    raw = work / "synthetic_2026-03-01.ast"
    raw.write_bytes(data)
    blocks, p = [], 0
    while p < len(data):
        length = int.from_bytes(data[p + 1:p + 3], "big")
        blocks.append(data[p:p + length])
        p += length
    pcap = work / "synthetic.pcap"
    t0 = 1772323200.0  # 2026-03-01
    pcap.write_bytes(captures.write_pcap(blocks, [t0 + 86000 * i / len(blocks) for i in range(len(blocks))], lans=2))

    config = load_config()
    site = Site("SYN", 45.0, 15.0, 300.0, 5.0, 40.0, 0.05, sac=25, sic=3)
    for label, path, records in (("ingest raw .ast", raw, n), ("ingest dual-LAN pcap", pcap, 2 * n)):
        wh = Warehouse.open(work / f"wh-{path.suffix[1:]}", create=True)
        t = time.perf_counter()
        result = ingest([path], [site], wh, config)
        rows.append((label, records, time.perf_counter() - t))
        f = result.files[0]
        assert f.n_read == f.n_accepted + f.n_rejected == records, (f.n_read, f.n_accepted, f.n_rejected)

    print(f"{'step':<36} {'records':>10} {'seconds':>8} {'records/s':>11}")
    for label, records, seconds in rows:
        print(f"{label:<36} {records:>10,} {seconds:>8.2f} {records / seconds:>11,.0f}")
    print(f"file: {len(data) / 1e6:.1f} MB raw, {pcap.stat().st_size / 1e6:.1f} MB pcap; workdir {work}")


if __name__ == "__main__":
    main()
