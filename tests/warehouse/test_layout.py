"""The warehouse face: connection() and query(), the named lock, state and run-record files."""

from __future__ import annotations

import json
import subprocess
import sys

import duckdb
import polars as pl
import pytest

from pipeline import schemas
from pipeline.jobs.nightly import EXIT_LOCKED, run_nightly
from pipeline.warehouse import Warehouse, WarehouseError
from pipeline.warehouse.views import stage_names


def test_connection_defines_the_views_and_closes_on_exit_and_on_error(tmp_path):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    with wh.connection() as con:
        assert con.execute("SELECT count(*) FROM plots").fetchone() == (0,)
        assert con.execute("SELECT current_setting('TimeZone')").fetchone() == ("UTC",)
    with pytest.raises(duckdb.ConnectionException):
        con.execute("SELECT 1")
    with pytest.raises(ZeroDivisionError):
        with wh.connection() as failing:
            1 / 0
    with pytest.raises(duckdb.ConnectionException):
        failing.execute("SELECT 1")


def test_read_only_connection_refuses_files_outside_the_warehouse(tmp_path):
    outside = tmp_path / "outside.csv"
    outside.write_text("a\n1\n")
    wh = Warehouse.open(tmp_path / "wh", create=True)
    with wh.connection(read_only_sql=True) as con:
        with pytest.raises(duckdb.Error):
            con.execute(f"SELECT * FROM read_csv('{outside}')").fetchall()
    with wh.connection() as con:  # an ordinary connection may
        assert con.execute(f"SELECT * FROM read_csv('{outside}')").fetchall() == [(1,)]


def test_query_returns_a_frame_with_parameters(tmp_path):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    frame = wh.query("SELECT ? AS n, $2 AS s", [3, "x"])
    assert isinstance(frame, pl.DataFrame) and frame.rows() == [(3, "x")]
    assert wh.query("SELECT count(*) AS n FROM radar_bias_latest")["n"].to_list() == [0]


def test_every_stage_table_in_the_schemas_has_a_view(tmp_path):
    names = stage_names()
    assert {"tracks", "track_plots", "encounter_plots", "tuples", "cell_sets", "segment_pairs", "cross_track_sets"} <= set(names)
    assert "plots" not in names and "radar_bias" not in names
    wh = Warehouse.open(tmp_path / "wh", create=True)
    with wh.connection() as con:
        views = {r[0] for r in con.execute("SELECT view_name FROM duckdb_views() WHERE NOT internal").fetchall()}
        assert set(names) <= views
        for name in names:  # an unbuilt stage is an empty table of its schema
            assert [r[0] for r in con.execute(f"DESCRIBE {name}").fetchall()] == schemas.TABLES[name].names


def test_a_stage_built_before_a_column_was_added_reads_null_in_it(tmp_path):
    """segment_pairs gained middle_east_m / middle_north_m: a warehouse whose stage predates them still
    answers every query (NULL there) until the next time-robust estimate builds the stage again."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    wh = Warehouse.open(tmp_path / "wh", create=True)
    spec = schemas.TABLES["segment_pairs"]
    row = {n: 1 if k == pa.int64() else 0.5 if k == pa.float64() else "x" for n, k, _ in spec.columns}
    full = pl.DataFrame([row]).to_arrow().cast(spec.schema)
    wh.write_stage_table("segment_pairs", full)
    old = full.drop(["middle_east_m", "middle_north_m"])
    [part] = list(wh.stage_dir("segment_pairs").rglob("*.parquet"))
    pq.write_table(old, part)  # as the previous code wrote it
    frame = wh.query("SELECT * FROM segment_pairs")
    assert frame.columns == spec.names and frame.height == 1
    assert frame["middle_east_m"].to_list() == [None] and frame["cross_m"].to_list() == [0.5]


def test_writing_a_table_that_is_not_a_stage_is_refused(tmp_path):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    with pytest.raises(WarehouseError, match="radar_bias is not a stage table"):
        wh.write_stage_table("radar_bias", schemas.RADAR_BIAS.schema.empty_table())
    assert not (wh.root / "stages").exists()


def test_the_named_lock_is_exclusive_and_says_who_holds_it(tmp_path):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    with wh.try_lock("nightly", "nightly run") as held_by:
        assert held_by is None
        assert (wh.root / ".nightly.lock").read_text().startswith("nightly run (pid ")
        with wh.try_lock("nightly", "nightly run") as second:  # another open file: flock refuses it
            assert second is not None and second.startswith("nightly run (pid ")
        other = subprocess.run(
            [sys.executable, "-c", "import sys; from pipeline.warehouse import Warehouse\n"
             "with Warehouse.open(sys.argv[1]).try_lock('nightly', 'nightly run') as h: print(h)", str(wh.root)],
            capture_output=True, text=True, timeout=60,
        )
        assert other.returncode == 0, other.stderr
        assert other.stdout.startswith("nightly run (pid ")
        with wh.try_lock("other", "other job") as unrelated:  # another name is another lock
            assert unrelated is None
    with wh.try_lock("nightly", "nightly run") as again:  # released on exit
        assert again is None
    assert (wh.root / ".nightly.lock").read_text() == ""


def test_a_nightly_run_exits_at_once_while_the_warehouse_lock_is_held(tmp_path, config):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    (tmp_path / "archive").mkdir()
    with wh.try_lock("nightly", "nightly run"):
        result = run_nightly(tmp_path / "archive", tmp_path / "no-sites.toml", wh, config, window_days=1,
                             algorithms=("parametric",))
    assert result.exit_code == EXIT_LOCKED and "another nightly run is in progress: nightly run (pid" in result.message
    assert not (wh.root / "nightly.jsonl").exists() and not wh.manifest_path.exists()


def test_state_and_record_files_keep_their_names_on_disk(tmp_path):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    assert wh.read_state("nightly") == {} and wh.read_state("stages") == {}
    wh.write_state("nightly", {"estimated_fingerprint": "abc"})
    wh.write_state("stages", {"state": "s1"})
    wh.write_state("stages", {"state": "s2"})
    wh.append_record("nightly", {"status": "done"})
    wh.append_record("nightly", {"status": "nothing new"})
    assert json.loads((wh.root / "nightly_state.json").read_text()) == {"estimated_fingerprint": "abc"}
    assert wh.read_state("stages") == {"state": "s2"}
    assert json.loads((wh.root / "stages" / "_state.json").read_text()) == {"state": "s2"}
    lines = (wh.root / "nightly.jsonl").read_text().splitlines()
    assert [json.loads(line)["status"] for line in lines] == ["done", "nothing new"]
    assert sorted(p.name for p in wh.root.rglob("*") if p.is_file()) == ["_state.json", "nightly.jsonl", "nightly_state.json"]
