"""Stage order from the SQL files' own headers; the nightly window as SQL variables; track_plots."""

from __future__ import annotations

from datetime import timedelta

import pytest

from pipeline import resource_dir, schemas
from pipeline.stages import STAGES, StageOrderError, load_stages, run_stages, stage_order
from pipeline.stages.executor import restrict_plots
from pipeline.stages.graph import read_header
from test_stages import T0, load, plot_rows, sql


def write_stage(folder, name, inputs, body="SELECT 1 AS x", parameters=""):
    (folder / f"{name}.sql").write_text(
        f"-- {name}: a hand-written stage.\n-- Grain: one row.\n-- Inputs: {inputs}\n-- Parameters:{parameters}\n{body}\n"
    )


def test_order_follows_the_inputs_headers_not_the_file_names(tmp_path):
    # names chosen so that alphabetical order is wrong: a reads c, c reads b, b reads the source
    write_stage(tmp_path, "a_last", "c_middle, plots.")
    write_stage(tmp_path, "b_first", "plots (a remark in parentheses is ignored).")
    write_stage(tmp_path, "c_middle", "b_first.")
    write_stage(tmp_path, "d_alone", "plots.")
    order = [h.name for h in stage_order(tmp_path)]
    assert order == ["b_first", "d_alone", "c_middle", "a_last"]
    assert read_header(tmp_path / "a_last.sql").inputs == ("c_middle", "plots")


def test_a_cycle_is_an_error_naming_its_stages(tmp_path):
    write_stage(tmp_path, "tracks", "plots.")
    write_stage(tmp_path, "alpha", "tracks, gamma.")
    write_stage(tmp_path, "beta", "alpha.")
    write_stage(tmp_path, "gamma", "beta.")
    with pytest.raises(StageOrderError, match="cycle") as err:
        stage_order(tmp_path)
    assert {"alpha", "beta", "gamma"} <= set(str(err.value).split(": ")[-1].split(" -> "))
    assert "tracks" not in str(err.value)


def test_an_unknown_input_or_a_missing_header_is_an_error_naming_the_file(tmp_path):
    write_stage(tmp_path, "tracks", "plots.")
    write_stage(tmp_path, "encounters", "tracks, trakcs.")
    with pytest.raises(StageOrderError, match=r"encounters\.sql: input trakcs is neither a stage"):
        stage_order(tmp_path)
    (tmp_path / "encounters.sql").write_text("-- encounters: no inputs line\nSELECT 1\n")
    with pytest.raises(StageOrderError, match=r"encounters\.sql: the header has no '-- Inputs:' line"):
        stage_order(tmp_path)


def test_parameter_headers_are_read_with_their_continuation_lines(tmp_path):
    write_stage(tmp_path, "segments", "plots.", parameters=(
        "\n--   heading_window_plots  headings are taken over this many plots,"
        "\n--                         to average the noise"
        "\n--   min_duration_s, min_plots  a segment must last this long"
        "\n-- Identity: not a parameter"))
    assert read_header(tmp_path / "segments.sql").parameters == ("heading_window_plots", "min_duration_s", "min_plots")


def test_the_project_stages_headers_registry_and_schemas_agree(config):
    stages = load_stages(config=config)  # raises if a header, its SQL variables and the registry disagree
    names = [s.name for s in stages]
    assert names == [s.name for s in STAGES]
    assert set(names) == {p.stem for p in resource_dir("sql").glob("*.sql")}
    for k, stage in enumerate(stages):
        assert schemas.TABLES[stage.name].stage
        assert all(i == "plots" or i in names[:k] for i in stage.inputs), stage.name
    # the track -> plots join is one stage, read by the four that repeated it
    readers = {s.name for s in stages if "track_plots" in s.inputs}
    assert readers == {"encounters", "encounter_plots", "segments", "segment_plots"}
    assert not any("plots" in s.inputs for s in stages if s.name in readers)


def test_registry_disagreeing_with_a_header_is_an_error(tmp_path, config):
    from pipeline.stages.registry import SETTINGS

    for path in resource_dir("sql").glob("*.sql"):
        (tmp_path / path.name).write_text(path.read_text())
    settings = {**SETTINGS, "grid": (lambda c: {"cell_size_m": 1.0, "unused_m": 2.0}, None)}
    with pytest.raises(StageOrderError, match=r"grid\.sql: parameters disagree"):
        load_stages(tmp_path, settings, config)


def test_the_window_restricts_the_plots_the_stages_see(tmp_path, config):
    rows = plot_rows("KOLT", "S:AAAAAA", [0, 6, 12, 18, 24, 30], 0, 0, address="AAAAAA")
    wh = load(tmp_path, config, rows)
    cfg = config.override(warehouse__path=str(wh.root))
    assert sql(wh, "SELECT sum(n_plots) AS n FROM tracks")["n"].to_list() == [6]
    window = (T0 + timedelta(seconds=6), T0 + timedelta(seconds=24))  # start included, end excluded
    stats = run_stages(wh, cfg, window=window)
    assert stats is not None and stats["tracks"]["rows"] == 1
    tracks = sql(wh, "SELECT n_plots, epoch(time_start) - epoch(TIMESTAMPTZ '2026-03-01 12:00:00+00') AS s FROM tracks")
    assert tracks.rows() == [(3, 6.0)]
    assert sql(wh, "SELECT count(*) AS n FROM track_plots")["n"].to_list() == [3]
    assert run_stages(wh, cfg, window=window) is None  # the same window again: nothing to rebuild
    assert run_stages(wh, cfg) is not None  # the whole span is another state
    assert sql(wh, "SELECT sum(n_plots) AS n FROM tracks")["n"].to_list() == [6]


def test_the_window_is_a_variable_not_text_in_the_view(tmp_path, config):
    wh = load(tmp_path, config, plot_rows("KOLT", "S:AAAAAA", [0, 6, 12], 0, 0, address="AAAAAA"))
    with wh.connection() as con:
        restrict_plots(con, T0 + timedelta(seconds=5), T0 + timedelta(seconds=60))
        view = con.execute("SELECT sql FROM duckdb_views() WHERE view_name = 'plots'").fetchone()[0]
        assert "getvariable('window_start')" in view and "2026" not in view
        assert con.execute("SELECT count(*) FROM plots").fetchone()[0] == 2
        assert con.execute("SELECT count(*) FROM all_plots").fetchone()[0] == 3
        con.execute("SET VARIABLE window_start = ?::TIMESTAMPTZ", [T0 - timedelta(seconds=1)])
        assert con.execute("SELECT count(*) FROM plots").fetchone()[0] == 3


def test_track_plots_hold_each_placed_plot_of_a_track_once(tmp_path, config):
    rows = plot_rows("KOLT", "S:AAAAAA", [0, 60, 121, 127], 0, 0, address="AAAAAA")  # two tracks (a 61 s gap after a 60 s one)
    rows += plot_rows("BERZ", "S:AAAAAA", [3, 9], 0, 0, address="AAAAAA")
    unplaced = plot_rows("BERZ", "S:AAAAAA", [15], 0, 0, address="AAAAAA")
    unplaced[0].update(east_m=None, north_m=None, up_m=None, height_m=None)
    wh = load(tmp_path, config, rows + unplaced)
    tp = sql(wh, "SELECT t.radar, t.n_plots, count(p.plot_id) AS placed, count(DISTINCT p.plot_id) AS distinct_plots "
                 "FROM tracks t LEFT JOIN track_plots p USING (track_id) GROUP BY t.track_id, t.radar, t.n_plots ORDER BY 1, 2, 3")
    assert tp.rows() == [("BERZ", 3, 2, 2), ("KOLT", 2, 2, 2), ("KOLT", 2, 2, 2)]
    assert sql(wh, "SELECT count(*) AS n, count(DISTINCT plot_id) AS d FROM track_plots").row(0) == (6, 6)
