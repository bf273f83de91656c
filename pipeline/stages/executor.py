"""Build SQL stages: COPY each stage's SELECT into a staging folder, move it into a new
generation of the stage tables, define its view; publish the generation at the end.

One DuckDB connection over the warehouse for the whole run, under the warehouse lock, so
that every stage reads the tables its inputs just made. Readers see the generation in
force until the run publishes the new one, all its tables at once: never new ``tracks``
beside old ``encounter_plots``. A killed run leaves the previous generation visible.
"""

from __future__ import annotations

import shutil
import time
from datetime import datetime
from pathlib import Path

from pipeline.config import Config
from pipeline.faults import checkpoint
from pipeline.stages.registry import Stage
from pipeline.warehouse import Warehouse
from pipeline.warehouse.layout import sql_str


def execute_stages(warehouse: Warehouse, stages: tuple[Stage, ...], config: Config, progress=None,
                   window: tuple[datetime, datetime] | None = None) -> dict[str, dict]:
    """Build ``stages`` in the order given; each replaces its table whole.

    Parameters
    ----------
    progress
        Called with each stage's name before it is built.
    window
        (start, end), UTC: the stages see only the plots with start <= time < end.

    Returns {stage: {"rows": rows made, "seconds": time taken}}.
    """
    stats = {}
    with warehouse.lock("stages"), warehouse.connection() as con:
        if window is not None:
            restrict_plots(con, *window)
        generation = warehouse.new_stage_generation()
        try:
            for stage in stages:
                if progress:
                    progress(stage.name)
                start = time.perf_counter()
                rows = build_stage(warehouse, con, stage, config, generation)
                stats[stage.name] = {"rows": rows, "seconds": time.perf_counter() - start}
            checkpoint("stages-before-publish")
        except BaseException:
            shutil.rmtree(warehouse.root / "stages" / generation, ignore_errors=True)
            raise
        warehouse.publish_stage_generation(generation)
    return stats


def restrict_plots(con, start: datetime, end: datetime) -> None:
    """Make ``plots`` of connection ``con`` the plots with start <= time < end (SQL variables
    ``window_start``, ``window_end``); the whole view stays readable as ``all_plots``."""
    con.execute("SET VARIABLE window_start = ?::TIMESTAMPTZ", [start])
    con.execute("SET VARIABLE window_end = ?::TIMESTAMPTZ", [end])
    con.execute("ALTER VIEW plots RENAME TO all_plots")
    con.execute(
        "CREATE VIEW plots AS SELECT * FROM all_plots "
        "WHERE time >= getvariable('window_start') AND time < getvariable('window_end')"
    )


def build_stage(warehouse: Warehouse, con, stage: Stage, config: Config, generation: str | None = None) -> int:
    """Build one stage over connection ``con``, swap it into ``generation`` (default: the one in
    force) and redefine its view; returns its rows."""
    for key, value in stage.parameters(config).items():
        con.execute(f"SET VARIABLE {key} = {value!r}")
    query = stage.sql().strip().rstrip(";")
    with warehouse.building_stage(stage.name) as built:
        if stage.transform is not None:  # a stage in two steps: its SELECT's rows through its Python step
            made = stage.transform(con.sql(query).pl(), warehouse, config)
            con.register("_stage_made", made.to_arrow())
            query = "SELECT * FROM _stage_made"
        if stage.partition_by:
            write_partitions(con, query, stage.partition_by, built)
        else:
            con.execute(f"COPY ({query}) TO '{sql_str(str(built / 'part-0.parquet'))}' (FORMAT parquet)")
        if stage.transform is not None:
            con.unregister("_stage_made")
        checkpoint(f"stage-{stage.name}-before-swap")
        warehouse.replace_stage(stage.name, built, generation)
    con.execute(warehouse.stage_view(stage.name, generation))
    return con.execute(f"SELECT count(*) FROM {stage.name}").fetchone()[0]


def write_partitions(con, query: str, partition_by: str, folder: Path) -> None:
    """The rows of ``query``, in its order, as one file per value of ``partition_by``
    (``folder/<column>=<value>/data_0.parquet``, the column kept in the files).

    Not ``COPY ... PARTITION_BY``: its threads write a file's row groups in whatever order they
    finish them, so a sorted query's partitions come out unsorted (duckdb/duckdb#14349; on a 6-hour
    network, 101,256 of encounter_plots' 718,982 rows out of place), and the per-day build, which
    sorts each partition, wrote other files than the local one. The rows are kept in a temporary
    table instead, in the query's order, and each partition copied from it (its rows stay in order)."""
    con.execute(f"CREATE OR REPLACE TEMP TABLE _stage_rows AS {query}")
    try:
        values = [v for (v,) in con.execute(f"SELECT DISTINCT {partition_by} FROM _stage_rows ORDER BY 1").fetchall()]
        for value in values:
            literal = f"'{sql_str(value)}'" if isinstance(value, str) else repr(value)
            target = folder / f"{partition_by}={value}"
            target.mkdir()
            con.execute(f"COPY (SELECT * FROM _stage_rows WHERE {partition_by} = {literal}) "
                        f"TO '{sql_str(str(target / 'data_0.parquet'))}' (FORMAT parquet)")
    finally:
        con.execute("DROP TABLE IF EXISTS _stage_rows")
