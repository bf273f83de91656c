"""Reliability II: mistakes a user can correct, nothing lost silently, nothing stale (issue 20)."""

from __future__ import annotations

import codecs
import dataclasses
import gzip
import json
import os

import polars as pl
import pytest
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from pipeline.ingest import ingest
from pipeline.sites import SitesError, parse_sites
from pipeline.stages import run_stages
from pipeline.warehouse import Warehouse

from test_ingest import GOOD, HEADER, SITES

PLOTS = "SELECT * EXCLUDE (source_sha256) FROM plots ORDER BY plot_id"


def _rows(wh, sql):
    return wh.query(sql).rows()


# ---- no row lost: any line end, any encoding ------------------------------------------------
ENCODINGS = {  # what a spreadsheet or an old tool writes
    "utf-8": lambda text: text.encode("utf-8"),
    "utf-8 with BOM": lambda text: codecs.BOM_UTF8 + text.encode("utf-8"),
    "utf-16 (BOM, LE)": lambda text: text.encode("utf-16"),
    "utf-16-le, no BOM": lambda text: text.encode("utf-16-le"),
    "utf-16-be, no BOM": lambda text: text.encode("utf-16-be"),
}
row_strategy = st.tuples(
    st.sampled_from(["KOLT", "BERZ", "MARS"]),  # MARS is not in the sites: a reject
    st.integers(0, 86_399), st.integers(20_000, 250_000), st.integers(0, 35_999),  # ranges beyond any height
    st.one_of(st.none(), st.integers(100, 400)),  # flight level, or a primary-only plot
    st.one_of(st.just(""), st.integers(0, 0o7777).map(lambda c: f"{c:04o}")),
)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture],
          phases=(Phase.explicit, Phase.reuse, Phase.generate), derandomize=True)  # no shrinking: the example is printed
@given(rows=st.lists(row_strategy, min_size=1, max_size=40), newline=st.sampled_from(["\n", "\r\n", "\r"]),
       encoding=st.sampled_from(sorted(ENCODINGS)), blanks=st.sets(st.integers(0, 40), max_size=4),
       zipped=st.booleans(), batch_bytes=st.sampled_from([300, 64 << 20]))
def test_every_row_read_is_accepted_or_rejected_whatever_the_line_ends_and_encoding(
        tmp_path_factory, config, rows, newline, encoding, blanks, zipped, batch_bytes):
    """Random valid rows (and some of an unknown radar) with each line end and encoding, blank
    lines among them: read = accepted + rejected, row for row, at the line each was written on."""
    lines, expected = [HEADER], {}
    for k, (radar, second, rng, az, fl, code) in enumerate(rows):
        if k in blanks:
            lines.append("")
        lines.append(f"{radar},2026-03-01T{second // 3600:02d}:{second // 60 % 60:02d}:{second % 60:02d}.{k:03d}Z,"
                     f"{rng}.5,{az / 100},{'' if fl is None else fl * 100},,{code},{k}")
        expected[f"line {len(lines)}"] = (radar, float(f"{rng}.5"), k)
    data = ENCODINGS[encoding](newline.join(lines) + newline)
    tmp = tmp_path_factory.mktemp("prop")
    path = tmp / ("rows.csv.gz" if zipped else "rows.csv")
    path.write_bytes(gzip.compress(data) if zipped else data)
    wh = Warehouse.open(tmp / "wh", create=True)
    result = ingest([path], SITES, wh, config.override(ingest__batch_bytes=batch_bytes))
    f = result.files[0]
    assert f.status == "ingested", f.message
    assert (f.n_read, f.n_blank) == (len(rows), len(blanks & set(range(len(rows)))))
    accepted = {f"line {pid & 0xFFFFFFFF}": (r, rng, tn) for pid, r, rng, tn in
                _rows(wh, "SELECT plot_id, radar, range_m, track_number FROM plots")}
    rejected = dict(_rows(wh, "SELECT location, reason FROM rejects"))
    assert f.n_accepted == len(accepted) and f.n_rejected == len(rejected)
    assert not set(accepted) & set(rejected) and set(accepted) | set(rejected) == set(expected)
    assert accepted == {loc: v for loc, v in expected.items() if v[0] != "MARS"}  # every value as written
    assert set(rejected.values()) <= {"unknown radar 'MARS'"}


def test_a_cr_only_file_of_1000_rows_is_read_whole(tmp_path, config):
    """Old-Mac line ends (CR alone): 1,000 rows, 1,000 accepted (before: read 0, accepted 0)."""
    rows = [f"KOLT,{1772323200 + i},{100000 + i},45,32000,,0754,{i}" for i in range(1000)]
    (tmp_path / "mac.csv").write_bytes(("\r".join([HEADER, *rows]) + "\r").encode())
    result = ingest([tmp_path / "mac.csv"], SITES, Warehouse.open(tmp_path / "wh", create=True), config)
    assert (result.n_read, result.n_accepted, result.n_rejected) == (1000, 1000, 0)


def test_blank_lines_header_spaces_iso_forms_and_short_mode3a(tmp_path, config):
    """Blank lines are skipped and counted, spaces around header names are stripped, ISO 8601's
    common forms are read, a mode3a of 1-3 digits is padded (with a note)."""
    text = "\n".join([
        "radar, time , range_m,azimuth_deg , altitude_ft,mode3a",
        "KOLT,2026-03-01t00:00:18z,120000,45,32000,754",      # lower-case t and z; 754 -> 0754
        "",
        "KOLT,2026-03-01T00:01,121000,45,32000,7",             # minutes without seconds; 7 -> 0007
        "   ",
        "KOLT,20260301T000200Z,122000,45,32000,0123",           # basic format
        "KOLT,2026-03-01T02:03:00+0200,123000,45,32000,",       # offset without a colon
        "KOLT,2026-03-01 00:04:00,5,124000,45,32000",           # too many fields: one reject, not four reasons
        "KOLT,2026-03-01T00:05:00.5+02,125000,45,32000,",        # offset in hours
    ]) + "\n"
    (tmp_path / "f.csv").write_text(text)
    wh = Warehouse.open(tmp_path / "wh", create=True)
    f = ingest([tmp_path / "f.csv"], SITES, wh, config).files[0]
    assert (f.n_read, f.n_accepted, f.n_rejected, f.n_blank) == (6, 5, 1, 2)
    got = _rows(wh, "SELECT strftime(time, '%H:%M:%S.%f'), mode3a FROM plots ORDER BY plot_id")
    assert got == [("00:00:18.000000", "0754"), ("00:01:00.000000", "0007"), ("00:02:00.000000", "0123"),
                   ("00:03:00.000000", None), ("22:05:00.500000", None)]  # the day before, UTC
    assert any("2 mode3a code(s) of 1-3 digits" in n for n in f.notes)
    assert _rows(wh, "SELECT location FROM rejects") == [("line 8",)]


def test_unknown_columns_are_named_with_the_nearest_known_one(tmp_path, config):
    (tmp_path / "f.csv").write_text("radar,time,range_m,azimuth_deg,altitude,Mode3A,icao\n"
                                    "KOLT,2026-03-01T00:00:18Z,120000,45,32000,0754,4CA1B2\n")
    f = ingest([tmp_path / "f.csv"], SITES, Warehouse.open(tmp_path / "wh", create=True), config).files[0]
    assert f.notes == ["column(s) not used: altitude (did you mean altitude_ft?), Mode3A (did you mean mode3a?), "
                       "icao (did you mean address?)"]
    assert (f.n_accepted, f.n_unplaced) == (1, 1)  # no altitude_ft: accepted without a position, and counted


def test_a_column_given_twice_is_a_file_reject(tmp_path, config):
    (tmp_path / "f.csv").write_text("radar,time,range_m,azimuth_deg,range_m\nKOLT,2026-03-01T00:00:18Z,1,45,120000\n")
    wh = Warehouse.open(tmp_path / "wh", create=True)
    f = ingest([tmp_path / "f.csv"], SITES, wh, config).files[0]
    assert f.status == "unreadable"
    assert _rows(wh, "SELECT location, reason FROM rejects") == [
        ("file", "column(s) range_m appear more than once in the header: keep one of each")]


def test_a_file_that_cannot_be_read_is_one_reject_and_the_rest_goes_on(tmp_path, config):
    """A file whose read fails (here /proc/self/mem, which fails as root too, where permission
    bits do not) is one `file` reject; the readable file beside it is ingested."""
    (tmp_path / "good.csv").write_text("\n".join([HEADER, *GOOD]) + "\n")
    os.symlink("/proc/self/mem", tmp_path / "unreadable.csv")
    wh = Warehouse.open(tmp_path / "wh", create=True)
    result = ingest([tmp_path], SITES, wh, config)
    status = {f.source.split("/")[-1]: f.status for f in result.files}
    assert status == {"good.csv": "ingested", "mem": "unreadable"} or status == {"good.csv": "ingested", "unreadable.csv": "unreadable"}
    (location, reason), = _rows(wh, "SELECT location, reason FROM rejects")
    assert location == "file" and reason.startswith("cannot read")
    assert result.n_accepted == len(GOOD)


def test_sites_with_a_repeated_sac_sic_or_id_are_refused():
    base = {k: v for k, v in dataclasses.asdict(SITES[0]).items() if v is not None and k != "altitude_reference"}
    with pytest.raises(SitesError, match="KOLT and BERZ both have sac = 1, sic = 2"):
        parse_sites({"radar": [{**base, "sac": 1, "sic": 2}, {**base, "id": "BERZ", "sac": 1, "sic": 2}]})
    with pytest.raises(SitesError, match="radar id KOLT appears twice"):
        parse_sites({"radar": [base, base]})


# ---- derived data follows its inputs -----------------------------------------------------------
def test_a_radar_added_to_the_sites_later_has_all_its_plots_taken_in_once(tmp_path, config):
    path = tmp_path / "a.csv"
    path.write_text("\n".join([HEADER, *GOOD]) + "\n")
    wh = Warehouse.open(tmp_path / "wh", create=True)
    first = ingest([path], SITES[:1], wh, config)  # BERZ not in the sites yet: its 2 rows rejected
    assert (first.n_accepted, first.n_rejected) == (2, 2)
    second = ingest([path], SITES, wh, config).files[0]
    assert (second.status, second.n_read, second.n_accepted) == ("already ingested; rejects taken in", 2, 2)
    third = ingest([path], SITES, wh, config).files[0]
    assert (third.status, third.n_accepted) == ("already ingested", 0)  # once
    right = Warehouse.open(tmp_path / "right", create=True)
    ingest([path], SITES, right, config)
    measured = "SELECT plot_id, radar, time, range_m, azimuth_deg, altitude_ft, lat_deg, lon_deg, height_m FROM plots ORDER BY 1"
    assert _rows(wh, measured) == _rows(right, measured)  # all in, none twice, the ids a first ingest gives
    resolved = _rows(wh, "SELECT location, reason, resolved FROM rejects ORDER BY location")
    assert [(loc, reason) for loc, reason, _ in resolved] == [("line 4", "unknown radar 'BERZ'"), ("line 5", "unknown radar 'BERZ'")]
    assert all(r.startswith("accepted as plot ") and "radar is in the sites file now" in r for _, _, r in resolved)


def test_a_site_moved_and_moved_back_gives_the_warehouse_of_a_right_first_ingest(tmp_path, config):
    """KOLT 1 km north by mistake, then corrected: every plot (of KOLT, and the network frame it
    was part of) placed again, the stages rebuilt; equal, bit for bit, to a right first ingest."""
    path = tmp_path / "a.csv"
    path.write_text("\n".join([HEADER, *GOOD]) + "\n")
    moved = [dataclasses.replace(SITES[0], lat_deg=SITES[0].lat_deg + 0.009)] + SITES[1:]
    wh = Warehouse.open(tmp_path / "wh", create=True)
    ingest([path], moved, wh, config)
    run_stages(wh, config)
    wrong = _rows(wh, PLOTS)
    fixed = ingest([path], SITES, wh, config)
    assert fixed.changed_sites == ["KOLT"] and fixed.replaced == {"KOLT": 2, "BERZ": 2}
    assert run_stages(wh, config) is not None  # the stages follow the plots
    right = Warehouse.open(tmp_path / "right", create=True)
    ingest([path], SITES, right, config)
    assert _rows(wh, PLOTS) == _rows(right, PLOTS) != wrong
    assert ingest([path], SITES, wh, config).replaced == {}  # nothing stale left: nothing to do


# ---- the stages swap as one generation -----------------------------------------------------------
def test_stage_tables_swap_as_one_generation(tiny_network, tmp_path, config):
    """A reader's connection opened before a rebuild keeps reading one generation; a rebuild
    killed before it publishes leaves the previous generation visible, and the next completes."""
    import shutil
    import subprocess
    import sys

    shutil.copytree(tiny_network["warehouse"].root, tmp_path / "wh")
    wh = Warehouse.open(tmp_path / "wh")
    count = "SELECT (SELECT count(*) FROM tracks), (SELECT count(*) FROM encounter_plots), (SELECT count(*) FROM segments)"
    before = _rows(wh, count)
    generation = wh.stage_generation()
    script = ("import sys; from pipeline.config import load_config; from pipeline.warehouse import Warehouse; "
              "from pipeline.stages import run_stages; run_stages(Warehouse.open(sys.argv[1]), load_config(), force=True)")
    killed = subprocess.run([sys.executable, "-c", script, str(wh.root)], capture_output=True, timeout=300,
                            env={**os.environ, "RADAR_BIAS_KILL_AT": "stages-before-publish"})
    assert killed.returncode == -9
    assert wh.stage_generation() == generation and _rows(wh, count) == before
    with wh.connection() as reader:
        run_stages(wh, config, force=True)  # a new generation published while the reader is open
        assert reader.execute(count).fetchall() == before  # the old one, whole
    assert wh.stage_generation() != generation and _rows(wh, count) == before
    assert sorted(p.name for p in (wh.root / "stages").iterdir() if p.is_dir()) == sorted([generation, wh.stage_generation()])


# ---- sql streams -------------------------------------------------------------------------------
def test_sql_streams_csv_and_json_with_a_limit(tiny_network):
    from click.testing import CliRunner

    from pipeline.cli import main

    wh = str(tiny_network["warehouse"].root)
    runner = CliRunner()
    query = "SELECT plot_id, radar, [1, 2] AS pair, {'k': radar} AS s FROM plots ORDER BY plot_id"
    csv_out = runner.invoke(main, ["sql", query, "--format", "csv", "--limit", "3", "--warehouse", wh])
    assert csv_out.exit_code == 0, csv_out.output
    frame = pl.read_csv(csv_out.output.encode())
    assert frame.height == 3 and frame["pair"].to_list() == ["[1,2]"] * 3  # nested as JSON text
    assert json.loads(frame["s"][0]) == {"k": frame["radar"][0]}
    whole = runner.invoke(main, ["sql", "SELECT plot_id FROM plots", "--format", "json", "--warehouse", wh])
    rows = json.loads(whole.output)
    n = tiny_network["warehouse"].query("SELECT count(*) AS n FROM plots")["n"][0]
    assert len(rows) == n > 20_000 and len({r["plot_id"] for r in rows}) == n  # several batches, every row once


# ---- interrupts ----------------------------------------------------------------------------------
def test_sigterm_during_ingest_is_one_line_and_the_next_run_completes(tiny_network, tmp_path):
    """SIGTERM to a running ingest: one line on stderr, exit 143, no _tmp/ left, and the same
    command run again ingests everything (jobs/interrupts.py does this at 20 random moments)."""
    import signal
    import subprocess
    import sys
    import time

    files = tiny_network["files"]
    cmd = [sys.executable, "-m", "pipeline.cli", "ingest", str(files["logs"]), "--radars", str(files["sites"]),
           "--warehouse", str(tmp_path / "wh")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (tmp_path / "wh" / ".lock").exists() and time.monotonic() < deadline:  # it has started ingesting
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the ingest finished before the signal")
    assert proc.returncode == 143 and len(err.strip().splitlines()) == 1 and "interrupted (SIGTERM)" in err
    assert not (tmp_path / "wh" / "_tmp").exists()
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0, again.stderr
    n = Warehouse.open(tmp_path / "wh").query("SELECT count(*) AS n FROM plots")["n"][0]
    assert n == tiny_network["ingest"].n_accepted
