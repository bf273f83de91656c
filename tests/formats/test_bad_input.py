"""The bad-input catalogue (issue 10): each case ends in a reason, the counts balance,
nothing is lost; files read in batches behave as files read whole; a 1 GB file is
ingested in bounded memory; random valid rows round-trip and random bytes never crash."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from pipeline.ingest import ingest
from pipeline.warehouse import Warehouse

from test_ingest import BAD, GOOD, HEADER, SITES, _sql, _write


@pytest.fixture
def warehouse(tmp_path, config):
    return Warehouse.open(tmp_path / "wh", create=True), config.override(warehouse__path=str(tmp_path / "wh"))


def _balance(wh, result) -> None:
    """read = accepted + rejected, per file and in the warehouse's own tables."""
    for f in result.files:
        assert f.n_read == f.n_accepted + f.n_rejected, f
    plots = _sql(wh, "SELECT count(*) AS n FROM plots")["n"][0]
    rejects = _sql(wh, "SELECT count(*) AS n FROM rejects WHERE location <> 'file'")["n"][0]
    manifest = _sql(wh, "SELECT coalesce(sum(n_read), 0) AS r, coalesce(sum(n_accepted), 0) AS a, coalesce(sum(n_rejected), 0) AS j FROM manifest").row(0)
    assert manifest[0] == manifest[1] + manifest[2]
    assert (plots, rejects) == (manifest[1], manifest[2])


def test_mixed_types_nan_and_infinities(tmp_path, warehouse):
    wh, cfg = warehouse
    rows = [
        "KOLT,2026-03-01T00:00:18Z,inf,45,32000,,,",
        "KOLT,2026-03-01T00:00:19Z,120000,45,-inf,,,",
        "KOLT,2026-03-01T00:00:20Z,NaN,45,32000,,,",
        "KOLT,2026-03-01T00:00:21Z,1.2e5,45,3.2e4,,,",  # numbers in another notation: fine
        "KOLT,2026-03-01T00:00:22Z,twelve,45,32000,,,",  # text in a number column
        "KOLT,2026-03-01T00:00:23Z,120000,45,32000,,,true",
    ]
    result = ingest([_write(tmp_path / "mixed.csv", rows)], SITES, wh, cfg)
    reasons = dict(_sql(wh, "SELECT location, reason FROM rejects ORDER BY location").rows())
    assert reasons == {
        "line 2": "range_m is not finite",
        "line 3": "altitude_ft is not finite",
        "line 4": "range_m is not finite",
        "line 6": "range_m is not a number",
        "line 7": "track_number is not an integer",
    }
    assert result.n_accepted == 1
    _balance(wh, result)


def test_parquet_with_the_wrong_schema(tmp_path, warehouse):
    """Wrong types are read as text and judged row by row; missing columns reject every row."""
    wh, cfg = warehouse
    pq.write_table(pa.table({
        "radar": [1, 2], "time": ["2026-03-01T00:00:18Z", "soon"], "range_m": ["120000", "far"], "azimuth_deg": [45, 46],
    }), tmp_path / "typed_wrong.parquet")
    pq.write_table(pa.table({"radar": ["KOLT"], "when": [1772323218.0]}), tmp_path / "no_time.parquet")
    result = ingest([tmp_path], SITES, wh, cfg)
    reasons = dict(_sql(wh, "SELECT split_part(source, '/', -1) || ' ' || location, reason FROM rejects").rows())
    assert reasons["typed_wrong.parquet row 0"] == "unknown radar '1'"
    assert reasons["typed_wrong.parquet row 1"] == "unknown radar '2'; unparseable time 'soon'; range_m is not a number"
    assert reasons["no_time.parquet row 0"].startswith("file lacks required column(s) time, range_m, azimuth_deg")
    assert result.n_accepted == 0
    _balance(wh, result)


def test_ragged_rows_and_bytes_that_are_not_text(tmp_path, warehouse):
    wh, cfg = warehouse
    path = tmp_path / "ragged.csv"
    path.write_bytes(
        ("\n".join([HEADER, GOOD[0], "KOLT,2026-03-01T00:00:30Z,120000", GOOD[1], GOOD[2] + ",extra,fields"]) + "\n").encode()
        + b"KOLT,2026-03-01T00:00:40Z,12\xff000,45,,,,\n" + (GOOD[3] + "\n").encode()
    )
    result = ingest([path], SITES, wh, cfg)
    reasons = dict(_sql(wh, "SELECT location, reason FROM rejects ORDER BY location").rows())
    assert reasons == {"line 3": "3 fields where the header has 8", "line 5": "10 fields where the header has 8",
                       "line 6": "not UTF-8 text"}
    assert sorted(_sql(wh, "SELECT plot_id & 4294967295 AS line FROM plots")["line"].to_list()) == [2, 4, 7]
    _balance(wh, result)


def test_gzip_cut_short_keeps_what_was_read(tmp_path, warehouse):
    """A gzip that ends early: the lines before the cut are ingested, the rest is one reject."""
    wh, cfg = warehouse
    lines = [f"KOLT,{1772323200 + i},{100000 + i},45,32000,,," for i in range(20000)]
    whole = gzip.compress(("\n".join([HEADER, *lines]) + "\n").encode())
    (tmp_path / "cut.csv.gz").write_bytes(whole[: len(whole) * 3 // 4])
    result = ingest([tmp_path / "cut.csv.gz"], SITES, wh, cfg.override(ingest__batch_bytes=100_000))
    f = result.files[0]
    assert f.status == "ingested" and f.message == "cut short"
    (location, reason), = _sql(wh, "SELECT location, reason FROM rejects").rows()
    assert location.startswith("line ") and location.endswith("+") and "after line" in reason
    first_unread = int(location[5:-1])
    assert f.n_accepted == first_unread - 2 > 0  # every line before the cut
    _balance(wh, result)


@pytest.mark.parametrize("batch_bytes", [150, 600])
def test_batches_give_the_same_result_as_one_read(tmp_path, config, batch_bytes):
    """Small batches (so duplicates fall in different batches): the same plots, the same rejects."""
    rows = GOOD + list(BAD) + [GOOD[0], GOOD[2]]  # two repeats of earlier rows
    path = _write(tmp_path / "in.csv", rows)
    tables = {}
    for label, size in (("whole", 64 << 20), ("batched", batch_bytes)):
        wh = Warehouse.open(tmp_path / label, create=True)
        result = ingest([path], SITES, wh, config.override(ingest__batch_bytes=size))
        _balance(wh, result)
        tables[label] = (
            _sql(wh, "SELECT * EXCLUDE (source_sha256) FROM plots ORDER BY plot_id").rows(),
            _sql(wh, "SELECT location, reason FROM rejects ORDER BY location").rows(),
            result.files[0].n_batches,
        )
    assert tables["batched"][2] >= 2 and tables["whole"][2] == 1
    assert tables["batched"][:2] == tables["whole"][:2]
    repeats = [r for r in tables["whole"][1] if r[1].startswith("duplicate of an earlier row")]
    assert [loc for loc, _ in repeats] == [f"line {len(rows)}", f"line {len(rows) + 1}"]


BIG = textwrap.dedent("""
    import json, resource, sys, time
    from pipeline.config import load_config
    from pipeline.ingest import ingest
    from pipeline.warehouse import Warehouse
    sys.path.insert(0, sys.argv[3])
    from test_ingest import SITES
    t = time.perf_counter()
    result = ingest([sys.argv[1]], SITES, Warehouse.open(sys.argv[2], create=True), load_config())
    f = result.files[0]
    print(json.dumps({"read": f.n_read, "accepted": f.n_accepted, "rejected": f.n_rejected, "batches": f.n_batches,
                      "seconds": time.perf_counter() - t, "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024}))
""")


@pytest.mark.slow
def test_a_1_gb_file_is_ingested_in_bounded_memory(tmp_path):
    """1 GiB of CSV (13M plots) in a separate process: its peak RSS stays far below the file's
    size (reading it whole takes several times the file), and every row is accounted for."""
    n_block = 1_000_000
    block = pl.DataFrame({"i": pl.int_range(0, n_block, eager=True)}).with_columns(
        pl.lit("KOLT").alias("radar"),
        (pl.lit(1772323200.0) + pl.col("i") * 0.001).alias("t"),
        (100000 + (pl.col("i") % 90000)).cast(pl.Float64).alias("range_m"),
        ((pl.col("i") * 7) % 36000 / 100).alias("azimuth_deg"),
        pl.lit(32000.0).alias("altitude_ft"),
    )
    path = tmp_path / "big.csv"
    size, n_rows, k = 0, 0, 0
    with open(path, "wb") as fh:
        fh.write(b"radar,time,range_m,azimuth_deg,altitude_ft\n")
        while size < 1 << 30:
            part = block.with_columns((pl.col("t") + k * n_block * 0.001).alias("time")).select(
                "radar", "time", "range_m", "azimuth_deg", "altitude_ft")
            text = part.write_csv(include_header=False, float_precision=3).encode()
            fh.write(text)
            size += len(text)
            n_rows += part.height
            k += 1
    done = subprocess.run([sys.executable, "-c", BIG, str(path), str(tmp_path / "wh"), str(Path(__file__).parent)],
                          capture_output=True, text=True, timeout=900, cwd=str(tmp_path))
    assert done.returncode == 0, done.stderr[-2000:]
    got = json.loads(done.stdout.strip().splitlines()[-1])
    assert got["read"] == n_rows == got["accepted"] + got["rejected"]
    assert got["rejected"] == 0 and got["batches"] >= 16
    assert got["peak_rss"] < 1.5 * 2**30, got  # bounded by the batch size, not the file (1 GiB) size
    print(f"1 GiB CSV: {n_rows:,} rows in {got['seconds']:.0f} s, peak RSS {got['peak_rss'] / 2**30:.2f} GiB")


# --- property tests --------------------------------------------------------------------------------

_row = st.fixed_dictionaries({
    "radar": st.sampled_from(["KOLT", "BERZ"]),
    "time": st.integers(1772323200_000000, 1772323200_000000 + 86_399_999_999),
    "range_m": st.floats(20_000, 400_000),
    "azimuth_deg": st.floats(0, 360, exclude_max=True),
    "altitude_ft": st.one_of(st.none(), st.integers(0, 45000 // 25).map(lambda k: float(k * 25))),
    "address": st.one_of(st.none(), st.integers(0, 2**24 - 1).map(lambda a: f"{a:06x}")),
    "mode3a": st.one_of(st.none(), st.integers(0, 4095).map(lambda c: f"{c:04o}")),
    "track_number": st.one_of(st.none(), st.integers(0, 4095)),
})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.lists(_row, min_size=1, max_size=30, unique_by=lambda r: (r["radar"], r["time"])))
def test_random_valid_rows_round_trip(tmp_path_factory, config, rows):
    """Written as CSV, ingested, read back: the same values (times to the microsecond)."""
    tmp = tmp_path_factory.mktemp("prop")
    lines = []
    for r in rows:
        t = f"{r['time'] // 1_000_000}.{r['time'] % 1_000_000:06d}"
        fields = [r["radar"], t, repr(r["range_m"]), repr(r["azimuth_deg"]),
                  "" if r["altitude_ft"] is None else repr(r["altitude_ft"]), r["address"] or "", r["mode3a"] or "",
                  "" if r["track_number"] is None else str(r["track_number"])]
        lines.append(",".join(fields))
    wh = Warehouse.open(tmp / "wh", create=True)
    result = ingest([_write(tmp / "p.csv", lines)], SITES, wh, config)
    assert (result.n_accepted, result.n_rejected) == (len(rows), 0)
    back = _sql(wh, "SELECT plot_id & 4294967295 AS line, radar, epoch_us(time) AS t, range_m, azimuth_deg, altitude_ft, "
                    "address, mode3a, track_number FROM plots ORDER BY line")
    for r, got in zip(rows, back.iter_rows(named=True)):
        assert (got["radar"], got["t"], got["range_m"], got["azimuth_deg"]) == (r["radar"], r["time"], r["range_m"], r["azimuth_deg"])
        assert got["altitude_ft"] == r["altitude_ft"]
        assert got["address"] == (r["address"].upper() if r["address"] else None)
        assert (got["mode3a"], got["track_number"]) == (r["mode3a"], r["track_number"])


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(st.binary(max_size=400), st.sampled_from(["x.csv", "x.csv.gz", "x.parquet", "x.ast"]),
       st.booleans())
@pytest.mark.slow
def test_random_bytes_never_crash_the_reader(tmp_path_factory, config, data, name, with_header):
    """Any bytes under any name: the file is ingested or unreadable, never a crash; counts balance."""
    tmp = tmp_path_factory.mktemp("bytes")
    path = tmp / name
    path.write_bytes((HEADER + "\n").encode() + data if with_header else data)
    wh = Warehouse.open(tmp / "wh", create=True)
    result = ingest([path], SITES, wh, config)
    f = result.files[0]
    assert f.status in ("ingested", "unreadable")
    if f.status == "ingested":
        _balance(wh, result)
    else:
        assert _sql(wh, "SELECT location, count(*) AS n FROM rejects GROUP BY 1").rows() == [("file", 1)]
