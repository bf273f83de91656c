"""Ingest: every row accounted for, rejects with reasons, re-ingest a no-op, atomic visibility."""

from __future__ import annotations

import gzip
import json

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.ingest import ingest
from pipeline.formats.rawlogs import describe
from pipeline.sites import Site
from pipeline.warehouse import Warehouse

SITES = [
    Site("KOLT", 56.920868, 59.322184, 310.0, 6.0, 40.0, 0.05),
    Site("BERZ", 57.75, 60.9, 250.0, 4.8, 55.0, 0.07),
]
HEADER = "radar,time,range_m,azimuth_deg,altitude_ft,address,mode3a,track_number"
GOOD = [
    "KOLT,2026-03-01T00:00:18.876858Z,120000.5,45.25,32000,4ca1b2,0754,17",
    "KOLT,1772323230.5,121000,45.5,32025,,0754,17",
    "BERZ,2026-03-01T02:00:31+02:00,90000,359.999,31000,,,",
    "BERZ,2026-03-01 00:00:40.25,91000,0,,,1200,5",
]
BAD = {
    "MARS,2026-03-01T00:00:18Z,120000,45,32000,,,": "unknown radar 'MARS'",
    "KOLT,yesterday,120000,45,32000,,,": "unparseable time 'yesterday'",
    "KOLT,2026-03-01T00:00:18Z,-5,45,32000,,,": "range_m outside (0, 1e+06]",
    "KOLT,2026-03-01T00:00:18Z,120000,360,32000,,,": "azimuth_deg outside [0, 360)",
    "KOLT,2026-03-01T00:00:18Z,120000,nan,32000,,,": "azimuth_deg is not finite",
    "KOLT,2026-03-01T00:00:18Z,abc,45,32000,,,": "range_m is not a number",
    "KOLT,2026-03-01T00:00:18Z,120000,45,70000,,,": "altitude_ft outside [-1500, 60000]",
    "KOLT,2026-03-01T00:00:18Z,120000,45,32000,XYZ123,,": "address is not 6 hex digits",
    "KOLT,2026-03-01T00:00:18Z,120000,45,32000,,0798,": "mode3a is not 4 octal digits",
    "KOLT,2026-03-01T00:00:18Z,120000,45,32000,,,1.5": "track_number is not an integer",
    "KOLT,2026-03-01T00:00:18Z,5000,45,32000,,,": "range shorter than the height difference between site and reported altitude",
    ",2026-03-01T00:00:18Z,120000,45,32000,,,": "radar is empty",
    "KOLT,1970-01-01T00:00:01Z,120000,45,32000,,,": "time outside [1990-01-01, ingest time + 86400 s]",
    "KOLT,2126-03-01T00:00:00Z,120000,45,32000,,,": "time outside [1990-01-01, ingest time + 86400 s]",
    "KOLT,,,45,32000,,,": "time is empty; range_m is empty",
}


@pytest.fixture
def warehouse(tmp_path, config):
    return Warehouse.open(tmp_path / "wh", create=True), config.override(warehouse__path=str(tmp_path / "wh"))


def _write(path, lines, gz=False):
    text = "\n".join([HEADER, *lines]) + "\n"
    if gz:
        with gzip.open(path, "wt") as fh:
            fh.write(text)
    else:
        path.write_text(text)
    return path


def _sql(wh, query):
    con = wh.connect()
    try:
        return con.sql(query).pl()
    finally:
        con.close()


def test_good_and_broken_rows_every_row_accounted(tmp_path, warehouse):
    wh, cfg = warehouse
    path = _write(tmp_path / "mixed.csv", GOOD + list(BAD))
    result = ingest([path], SITES, wh, cfg)
    assert (result.n_read, result.n_accepted, result.n_rejected) == (len(GOOD) + len(BAD), len(GOOD), len(BAD))
    rejects = _sql(wh, "SELECT location, reason, raw FROM rejects ORDER BY location")
    assert rejects.height == len(BAD)
    by_line = {int(r["location"].split()[1]): r for r in rejects.to_dicts()}
    for i, (line, reason) in enumerate(BAD.items()):
        row = by_line[len(GOOD) + i + 2]  # header is line 1
        assert row["reason"] == reason, line
        assert json.loads(row["raw"])["radar"] == (line.split(",")[0] or None)
    plots = _sql(wh, "SELECT * FROM plots ORDER BY plot_id")
    assert plots["mode3a"].to_list() == ["0754", "0754", None, "1200"]  # leading zero kept
    assert plots["address"].to_list()[0] == "4CA1B2"
    assert plots["aircraft_key"].to_list() == ["S:4CA1B2", "A:0754:KOLT:17", None, "A:1200:BERZ:5"]
    times = plots["time"].dt.strftime("%Y-%m-%dT%H:%M:%S%.6f").to_list()
    assert times == ["2026-03-01T00:00:18.876858", "2026-03-01T00:00:30.500000", "2026-03-01T00:00:31.000000",
                     "2026-03-01T00:00:40.250000"]
    # a primary-only plot (no altitude) is kept, without a position
    assert plots["lat_deg"].null_count() == 1 and plots.filter(pl.col("altitude_ft").is_null())["lat_deg"][0] is None
    manifest = _sql(wh, "SELECT n_read, n_accepted, n_rejected FROM manifest").row(0)
    assert manifest == (len(GOOD) + len(BAD), len(GOOD), len(BAD))


def test_reingest_is_a_no_op_and_parts_are_by_day_and_radar(tmp_path, warehouse):
    wh, cfg = warehouse
    a = _write(tmp_path / "a.csv.gz", GOOD, gz=True)
    first = ingest([tmp_path], SITES, wh, cfg)
    assert first.n_accepted == 4
    again = ingest([a, tmp_path], SITES, wh, cfg)
    assert [f.status for f in again.files] == ["already ingested"]
    assert _sql(wh, "SELECT count(*) AS n FROM plots")["n"][0] == 4
    days = sorted(p.relative_to(wh.plots_dir).parts[:2] for p in wh.plots_dir.rglob("*.parquet"))
    assert days == [("day=2026-03-01", "radar=BERZ"), ("day=2026-03-01", "radar=KOLT")]
    # the same rows under another name are the same content: still a no-op
    (tmp_path / "copy").mkdir()
    (tmp_path / "copy" / "b.csv.gz").write_bytes(a.read_bytes())
    assert ingest([tmp_path / "copy"], SITES, wh, cfg).files[0].status == "already ingested"


def test_parquet_input_with_typed_columns(tmp_path, warehouse):
    wh, cfg = warehouse
    table = pa.table({
        "radar": ["KOLT", "KOLT"],
        "time": pa.array([1772323218_000000, 1772323224_000000], pa.timestamp("us", tz="UTC")),
        "range_m": [120000.0, 120500.0],
        "azimuth_deg": [45.0, 45.1],
        "altitude_ft": [32000.0, None],
        "mode3a": ["0017", "0017"],
        "extra_column": [1, 2],
    })
    pq.write_table(table, tmp_path / "in.parquet")
    result = ingest([tmp_path / "in.parquet"], SITES, wh, cfg)
    assert (result.n_accepted, result.n_rejected) == (2, 0)
    plots = _sql(wh, "SELECT mode3a, epoch(time) AS t FROM plots ORDER BY time")
    assert plots["mode3a"].to_list() == ["0017", "0017"]
    assert plots["t"].to_list() == [1772323218.0, 1772323224.0]


def test_missing_required_column_rejects_the_whole_file(tmp_path, warehouse):
    wh, cfg = warehouse
    path = tmp_path / "no_range.csv"
    path.write_text("radar,time,azimuth_deg\nKOLT,2026-03-01T00:00:18Z,45\nKOLT,2026-03-01T00:00:24Z,46\n")
    result = ingest([path], SITES, wh, cfg)
    assert (result.n_read, result.n_accepted, result.n_rejected) == (2, 0, 2)
    reasons = set(_sql(wh, "SELECT reason FROM rejects")["reason"])
    assert reasons == {"file lacks required column(s) range_m (has: radar, time, azimuth_deg)"}


def test_unreadable_file_is_reported_not_fatal(tmp_path, warehouse):
    wh, cfg = warehouse
    (tmp_path / "broken.csv.gz").write_bytes(gzip.compress(("\n".join([HEADER, *GOOD]) + "\n").encode())[:40])
    _write(tmp_path / "fine.csv", GOOD)
    result = ingest([tmp_path], SITES, wh, cfg)
    status = {f.source.split("/")[-1]: f.status for f in result.files}
    assert status == {"broken.csv.gz": "unreadable", "fine.csv": "ingested"}
    rejects = _sql(wh, "SELECT location, reason FROM rejects")
    assert rejects["location"].to_list() == ["file"] and "cannot read" in rejects["reason"][0]


def test_uncommitted_files_are_invisible(tmp_path, warehouse):
    """A crash between writing a file's plots and the manifest commit leaves nothing visible."""
    wh, cfg = warehouse
    path = _write(tmp_path / "a.csv", GOOD)
    ingest([path], SITES, wh, cfg)
    orphan = wh.plots_dir / "day=2026-03-02" / "radar=KOLT" / "part-deadbeefdeadbeef.parquet"
    orphan.parent.mkdir(parents=True)
    table = pq.read_table(next(wh.plots_dir.rglob("*.parquet")))
    pq.write_table(table.set_column(table.column_names.index("source_sha256"), "source_sha256",
                                    pa.array(["deadbeef"] * table.num_rows)), orphan)
    assert _sql(wh, "SELECT count(*) AS n FROM plots")["n"][0] == 4


def test_changed_site_is_a_new_record(tmp_path, warehouse):
    wh, cfg = warehouse
    path = _write(tmp_path / "a.csv", GOOD)
    assert sorted(ingest([path], SITES, wh, cfg).changed_sites) == ["BERZ", "KOLT"]
    moved = [SITES[0].__class__(**{**SITES[0].to_dict(), "alt_m": 315.0}), SITES[1]]
    assert ingest([path], moved, wh, cfg).changed_sites == ["KOLT"]
    sites = _sql(wh, "SELECT radar, alt_m FROM sites ORDER BY recorded_at, radar")
    assert sites.rows() == [("BERZ", 250.0), ("KOLT", 310.0), ("KOLT", 315.0)]
    assert {s.id: s.alt_m for s in wh.read_sites()} == {"BERZ": 250.0, "KOLT": 315.0}


def test_simulated_network_counts_balance(tiny_network):
    """The simulated logs: read = accepted + rejected, exactly, per file and in total."""
    result = tiny_network["ingest"]
    assert result.n_read == tiny_network["sim"].plots.height
    assert result.n_read == result.n_accepted + result.n_rejected
    for f in result.files:
        assert f.n_read == f.n_accepted + f.n_rejected
    assert describe(tiny_network["files"]["logs"] / "KOLT.csv.gz").sha256 in set(
        tiny_network["warehouse"].read_manifest().column("source_sha256").to_pylist()
    )


def test_empty_header_only_and_corrupt_files_end_in_a_reason(tmp_path, warehouse):
    wh, cfg = warehouse
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    (inbox / "empty.csv").write_text("")
    (inbox / "header.csv").write_text(HEADER + "\n")
    (inbox / "semicolons.csv").write_text(HEADER.replace(",", ";") + "\n" + GOOD[0].replace(",", ";") + "\n")
    (inbox / "corrupt.parquet").write_bytes(b"PAR1" + b"\x00garbage" * 10)
    result = ingest([inbox], SITES, wh, cfg)
    status = {f.source.split("/")[-1]: (f.status, f.n_read, f.n_accepted, f.n_rejected) for f in result.files}
    assert status["empty.csv"] == ("ingested", 0, 0, 0)
    assert status["header.csv"] == ("ingested", 0, 0, 0)
    assert status["semicolons.csv"] == ("ingested", 1, 0, 1)  # one column: the required ones are missing
    assert status["corrupt.parquet"][0] == "unreadable"
    reasons = _sql(wh, "SELECT source, reason FROM rejects ORDER BY source")
    by_file = {s.split("/")[-1]: r for s, r in reasons.rows()}
    assert by_file["semicolons.csv"].startswith("file lacks required column(s) radar, time, range_m, azimuth_deg")
    assert by_file["corrupt.parquet"].startswith("cannot parse") or by_file["corrupt.parquet"].startswith("cannot read")


def test_duplicate_rows_within_and_across_files_are_rejected_with_the_original(tmp_path, warehouse):
    wh, cfg = warehouse
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    _write(inbox / "a.csv", GOOD + [GOOD[0]])  # the first row twice
    first = ingest([inbox / "a.csv"], SITES, wh, cfg)
    assert (first.n_read, first.n_accepted, first.n_rejected) == (5, 4, 1)
    _write(inbox / "b.csv", [GOOD[1], "KOLT,2026-03-01T00:05:00Z,100000,10,20000,,,"])  # overlaps a.csv
    second = ingest([inbox / "b.csv"], SITES, wh, cfg)
    assert (second.n_read, second.n_accepted, second.n_rejected) == (2, 1, 1)
    rejects = _sql(wh, "SELECT source, location, reason FROM rejects ORDER BY source, location").rows()
    assert rejects[0][1:] == ("line 6", "duplicate of an earlier row of this file (same radar, time, range and azimuth)")
    assert rejects[1][0].endswith("b.csv") and rejects[1][1] == "line 2"
    assert rejects[1][2].startswith(f"duplicate of plot {(1 << 32) + 3} from ") and rejects[1][2].endswith("a.csv")
    n, distinct = _sql(wh, "SELECT count(*) AS n, count(DISTINCT (radar, time, range_m, azimuth_deg)) AS d FROM plots").row(0)
    assert n == distinct == 5
    assert _sql(wh, "SELECT sum(n_read) AS r, sum(n_accepted) AS a, sum(n_rejected) AS j FROM manifest").row(0) == (7, 5, 2)


def test_the_duplicate_check_reads_only_parts_whose_time_spans_meet(tmp_path, warehouse):
    """A part whose time span misses every committed part of its day and radar cannot hold a
    duplicate (equal keys have equal times): its footer's span says so; one that meets is
    checked and its duplicate found."""
    from pipeline.warehouse.manifest import _overlap, _time_span

    wh, cfg = warehouse
    _write(tmp_path / "a.csv", GOOD[:2])  # KOLT 00:00:18.876858 and 00:00:30.5
    ingest([tmp_path / "a.csv"], SITES, wh, cfg)
    later = "KOLT,2026-03-01T01:00:00Z,120000.5,45.25,32000,4ca1b2,0754,17"  # GOOD[0]'s values an hour on
    _write(tmp_path / "c.csv", [later])
    assert ingest([tmp_path / "c.csv"], SITES, wh, cfg).n_rejected == 0
    _write(tmp_path / "d.csv", [GOOD[0], "KOLT,2026-03-01T00:10:00Z,100000,10,20000,,,"])
    d = ingest([tmp_path / "d.csv"], SITES, wh, cfg)
    assert (d.n_read, d.n_accepted, d.n_rejected) == (2, 1, 1)
    parts = {p.name[5:21]: p for p in wh.plots_dir.glob("day=2026-03-01/radar=KOLT/*.parquet")}
    spans = {name: _time_span(describe(tmp_path / name).sha256[:16] and parts[describe(tmp_path / name).sha256[:16]])
             for name in ("a.csv", "c.csv", "d.csv")}
    t0 = 1772323218876858  # 2026-03-01T00:00:18.876858Z in microseconds
    assert spans["a.csv"] == (t0, t0 + 11_623_142) and spans["c.csv"] == (1772326800_000000,) * 2
    assert not _overlap(spans["a.csv"], spans["c.csv"]) and _overlap(spans["a.csv"], (t0, t0 + 600_000_000))
    reasons = _sql(wh, "SELECT reason FROM rejects").rows()
    assert reasons == [(f"duplicate of plot {(1 << 32) + 2} from {tmp_path / 'a.csv'}",)]


def test_times_in_the_exporters_forms_take_one_parse_and_read_as_the_general_parse():
    """All ISO 8601 with Z, or all epoch seconds: the one-parse path gives the values of the
    general one; any other value leaves the column to the general path."""
    from pipeline.ingest import _plain_times, parse_time

    iso = ["2026-03-01T00:00:18.876858Z", "2026-03-01T00:00:00Z", "2026-03-01T23:59:59.5Z", "2026-03-01T00:00:00.1234567Z"]
    epoch = ["1772323200", "1772323230.5", "1772323200.0000015"]
    for values in (iso, epoch):
        text = pl.Series("time", values)
        general = pl.DataFrame({"time": values}).select(parse_time(pl.col("time")))["time"]
        assert _plain_times(text).to_list() == general.to_list()
    for mixed in ([iso[0], epoch[0]], [epoch[0], iso[0]], [epoch[0], "nan"], [iso[0], None], [iso[0], "2026-03-01 00:00:00"]):
        assert _plain_times(pl.Series("time", mixed)) is None
    for spaced in ([iso[0], " 2026-03-01T00:00:00Z"], [iso[0], "2026-03-01T00:00:00Z "], ["1772323200 ", "1772323200"]):
        fast = _plain_times(pl.Series("time", spaced))  # read by the one parse or left to the general one
        general = pl.DataFrame({"time": spaced}).select(parse_time(pl.col("time")))["time"]
        assert fast is None or fast.to_list() == general.to_list()
