"""The SQL stages per day partition on a Dask cluster (``pipeline/stages/by_day.py``): the same
tables as the local build, on half an hour of traffic across midnight (tracks, encounters and a
primary radar's association crossing it), and a margin too short widened or refused, never a cut track."""

from __future__ import annotations

import dataclasses
from datetime import datetime, timezone

import polars as pl
import pyarrow.parquet as pq
import pytest

from pipeline.ingest import ingest
from pipeline.simulation.files import write_simulation
from pipeline.simulation.simulate import SCENARIOS, simulate
from pipeline.sites import load_sites
from pipeline.stages import STAGES, run_stages
from pipeline.stages.by_day import StageMarginError
from pipeline.warehouse import Warehouse

MIDNIGHT = datetime(2026, 3, 2, tzinfo=timezone.utc)


@pytest.fixture(scope="module")
def midnight(tmp_path_factory, config):
    """``primary-tiny`` (KOLT a primary radar: its tracks are linked by the association) from 23:40
    to 00:10, ingested; the stage tables of the local build, each sorted by every column."""
    root = tmp_path_factory.mktemp("midnight")
    scenario = dataclasses.replace(SCENARIOS["primary-tiny"], hours=0.5, n_flights=40,
                                   start=datetime(2026, 3, 1, 23, 40, tzinfo=timezone.utc))
    files = write_simulation(simulate(scenario, seed=2), root / "sim")
    cfg = config.override(warehouse__path=str(root / "wh"))
    wh = Warehouse.open(cfg.warehouse.path, create=True)
    ingest([files["logs"]], load_sites(files["sites"]), wh, cfg)
    stats = run_stages(wh, cfg, force=True)
    return {"warehouse": wh, "config": cfg, "stats": stats, "tables": tables(wh), "files": part_files(wh)}


def tables(wh: Warehouse) -> dict:
    con = wh.connect()
    try:
        return {s.name: (lambda f: f.sort(f.columns))(con.sql(f"SELECT * FROM {s.name}").pl()) for s in STAGES}
    finally:
        con.close()


def part_files(wh: Warehouse) -> dict:
    """The partitioned stages' files, partition by partition, as read (row order included; polars frames,
    as the estimators read them: DuckDB marks a column of a file REQUIRED when it knows it has no nulls)."""
    return {s.name: {f.parent.name: pl.from_arrow(pq.read_table(f)) for f in wh.stage_dir(s.name).rglob("*.parquet")}
            for s in STAGES if s.partition_by}


def assert_same_tables(midnight):
    built = tables(midnight["warehouse"])
    for name, local in midnight["tables"].items():
        assert built[name].equals(local), name
    for name, parts in part_files(midnight["warehouse"]).items():  # one file per partition, rows in the same order
        assert parts.keys() == midnight["files"][name].keys(), name
        assert all(parts[k].equals(midnight["files"][name][k]) for k in parts), name


def test_the_per_day_build_on_two_workers_equals_the_local_build(midnight, dask_client):
    local = midnight["tables"]
    # the fixture is worth its name: tracks, encounters and linked primary tracks across midnight
    assert local["tracks"].filter((local["tracks"]["time_start"] < MIDNIGHT) & (local["tracks"]["time_end"] >= MIDNIGHT)).height > 20
    spans = local["encounters"].group_by("encounter_id").agg(first=local["encounters"]["time_start"].min(),
                                                             last=local["encounters"]["time_end"].max())
    assert spans.filter((spans["first"] < MIDNIGHT) & (spans["last"] >= MIDNIGHT)).height > 10
    assert local["primary_plots"].filter(local["primary_plots"]["status"] == "linked").height > 1000
    stats = run_stages(midnight["warehouse"], midnight["config"], force=True, client=dask_client)
    assert_same_tables(midnight)
    assert {k: v["rows"] for k, v in stats.items()} == {k: v["rows"] for k, v in midnight["stats"].items()}
    assert stats["tracks"]["tasks"] == stats["encounters"]["tasks"] == 2 and stats["primary_plots"]["tasks"] == 1
    prefixes = dask_client.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
    assert {"day_task", "whole_task", "gather_part"} <= set(prefixes)  # built on the workers


def test_stages_over_more_plots_than_sorted_in_memory_are_sorted_by_duckdb_into_the_same_files(midnight, monkeypatch):
    from pipeline.stages import executor

    def in_memory(*args, **kwargs):
        raise AssertionError("the in-memory sort ran past IN_MEMORY_PLOTS")

    monkeypatch.setattr(executor, "IN_MEMORY_PLOTS", 0)  # every build over more plots than it
    monkeypatch.setattr(executor, "write_partitions", in_memory)
    stats = run_stages(midnight["warehouse"], midnight["config"], force=True)
    assert_same_tables(midnight)  # every table, and each partition's file row for row
    assert {k: v["rows"] for k, v in stats.items()} == {k: v["rows"] for k, v in midnight["stats"].items()}


def test_encounter_plots_have_the_cells_of_grid(midnight):
    # encounter_plots computes each plot's cell itself (the macro grid.sql uses), not by a join with grid:
    # the same cell for every plot, the linked primary plots (placed by their link) among them
    local = midnight["tables"]
    cells = local["encounter_plots"].select("plot_id", "cell").join(local["grid"].select("plot_id", "cell"), on="plot_id",
                                                                    how="left", suffix="_grid")
    assert cells.height == local["encounter_plots"].height and cells["cell_grid"].null_count() == 0
    assert (cells["cell"] == cells["cell_grid"]).all()
    linked = local["primary_plots"].filter(local["primary_plots"]["status"] == "linked").select("plot_id")
    assert cells.join(linked, on="plot_id").height > 100


def test_a_margin_shorter_than_the_tracks_is_widened_or_refused_never_cut(midnight, dask_client):
    local = midnight["tables"]["tracks"]
    # tracks of the first day that go on more than 2 min past midnight: a 120 s margin cuts them
    assert local.filter((local["time_start"] < MIDNIGHT) & (local["time_end"] > datetime(2026, 3, 2, 0, 4, tzinfo=timezone.utc))).height
    wh = midnight["warehouse"]
    stats = run_stages(wh, midnight["config"].override(dask__stage_day_margin_s=120.0), force=True, client=dask_client)
    assert stats["tracks"]["margin_s"] > 120.0  # widened, and the tables whole
    assert_same_tables(midnight)
    in_force = wh.stage_generation()
    generations = sorted(p.name for p in (wh.root / "stages").glob("g-*"))
    scratch = sorted(p.relative_to(wh.root) for p in (wh.root / "_tmp").rglob("*"))
    with pytest.raises(StageMarginError, match=r"goes on past 2026-03-02 00:08:00 UTC.*raise dask.stage_day_margin_s \(now 60\)"):
        run_stages(wh, midnight["config"].override(dask__stage_day_margin_s=60.0), force=True, client=dask_client)
    assert wh.stage_generation() == in_force  # nothing published
    # and nothing left behind: no half-built generation, no staging or spill folder
    assert sorted(p.name for p in (wh.root / "stages").glob("g-*")) == generations
    assert sorted(p.relative_to(wh.root) for p in (wh.root / "_tmp").rglob("*")) == scratch
    assert_same_tables(midnight)


def test_a_nightly_window_that_cuts_through_tracks_gives_the_local_tables(midnight, dask_client):
    wh, cfg = midnight["warehouse"], midnight["config"]
    # 23:50 to 00:05: tracks cut at both ends, by the window, the same way in both builds
    window = (datetime(2026, 3, 1, 23, 50, tzinfo=timezone.utc), datetime(2026, 3, 2, 0, 5, tzinfo=timezone.utc))
    local = run_stages(wh, cfg, force=True, window=window)
    expected, files = tables(wh), part_files(wh)
    assert expected["tracks"]["time_start"].min() >= window[0] and expected["tracks"]["time_end"].max() < window[1]
    assert expected["encounters"].height > 0
    by_day = run_stages(wh, cfg, force=True, window=window, client=dask_client)
    assert {k: v["rows"] for k, v in by_day.items()} == {k: v["rows"] for k, v in local.items()}
    assert_same_tables({**midnight, "tables": expected, "files": files})
