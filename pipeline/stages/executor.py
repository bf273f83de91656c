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
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from pipeline.config import Config
from pipeline.faults import checkpoint
from pipeline.stages.registry import Stage
from pipeline.stages.row_order import order_of, sort_keys
from pipeline.warehouse import Warehouse
from pipeline.warehouse.layout import sql_str, write_parquet

# the partitioned stage files' codec: they are rewritten by every ingest and read by every estimator
# pass, so speed before size (encounter_plots, network-day: snappy 215 MB, written in 0.8 s CPU and
# read in 0.7; the warehouse's zstd 191 MB, 1.2 and 1.0)
STAGE_COMPRESSION = "snappy"

# a partitioned stage's rows are sorted in memory (``write_partitions``) while the plots it is built
# over are at most this many (the network-day, 3.2M plots: encounter_plots' rows about 0.5 GB, and as
# much again while they are written; 4 days took the stages to a 4.4 GiB peak); over more, DuckDB
# sorts them, within its memory limit and spilling past it (``write_partitions_spilling``)
IN_MEMORY_PLOTS = 4_000_000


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
        if stage.partition_by and stage.transform is None and _plots(con) > IN_MEMORY_PLOTS:
            write_partitions_spilling(con, query, stage.partition_by, built)
        elif stage.partition_by and stage.transform is None:
            write_partitions(con, stage.unordered_sql(), stage.partition_by, built, stage.order_by())
        elif stage.partition_by:  # a Python step's rows, in the order it made them
            write_partitions(con, query, stage.partition_by, built)
        else:
            con.execute(f"COPY ({query}) TO '{sql_str(str(built / 'part-0.parquet'))}' (FORMAT parquet)")
        if stage.transform is not None:
            con.unregister("_stage_made")
        checkpoint(f"stage-{stage.name}-before-swap")
        warehouse.replace_stage(stage.name, built, generation)
    con.execute(warehouse.stage_view(stage.name, generation))
    return con.execute(f"SELECT count(*) FROM {stage.name}").fetchone()[0]


def _plots(con) -> int:
    """The plots the stages are built over (the window's, when restricted)."""
    return con.execute("SELECT count(*) FROM plots").fetchall()[0][0]


def write_partitions_spilling(con, query: str, partition_by: str, folder: Path) -> None:
    """As ``write_partitions``, the sort DuckDB's (``query`` with its ORDER BY), within the
    connection's memory limit and spilling past it: the rows kept in a temporary table in the
    query's order, each partition copied from it (its rows stay in order; not ``COPY ...
    PARTITION_BY``, whose threads write a file's row groups in whatever order they finish them,
    duckdb/duckdb#14349). Slower than the in-memory sort (encounter_plots on the network-day: 6.2 s
    of CPU against 3.9), for stages over more than ``IN_MEMORY_PLOTS`` plots."""
    con.execute(f"CREATE OR REPLACE TEMP TABLE _stage_rows AS {query}")
    try:
        values = [v for (v,) in con.execute(f"SELECT DISTINCT {partition_by} FROM _stage_rows ORDER BY 1").fetchall()]
        for value in values:
            literal = f"'{sql_str(value)}'" if isinstance(value, str) else repr(value)
            target = folder / f"{partition_by}={value}"
            target.mkdir()
            con.execute(f"COPY (SELECT * FROM _stage_rows WHERE {partition_by} = {literal}) "
                        f"TO '{sql_str(str(target / 'data_0.parquet'))}' "
                        f"(FORMAT parquet, COMPRESSION {STAGE_COMPRESSION})")
    finally:
        con.execute("DROP TABLE IF EXISTS _stage_rows")


def write_partitions(con, query: str, partition_by: str, folder: Path, order_by: str | None = None) -> None:
    """The rows of ``query`` as one file per value of ``partition_by`` (``folder/<column>=<value>/
    data_0.parquet``, the column kept in the files), each file's rows in the order of ``order_by``
    (a stage's final ``ORDER BY`` columns; None: as ``query`` gives them).

    ``query`` is the stage's SELECT without its ORDER BY: its rows come to Arrow unsorted, and are
    sorted here by their keys alone (``row_order``, DuckDB's order), partition by partition on the
    connection's threads, each partition's columns gathered once and written by pyarrow. DuckDB's
    own sort moved every column of the wide rows through it, and its writer cost more than the
    sort (encounter_plots on the network-day: 6.2 s of CPU before, 3.9 after). Not ``COPY ...
    PARTITION_BY`` either: its threads write a file's row groups in whatever order they finish
    them (duckdb/duckdb#14349). The rows are held in memory while they are written (the network-
    day's encounter_plots, 3.1M rows: about 0.5 GB; DuckDB's sort of them took 1.1 GB of its
    buffer) and, unlike DuckDB's sort, do not spill: they grow with the table, so stages over more
    than ``IN_MEMORY_PLOTS`` plots are written by ``write_partitions_spilling``."""
    table = con.sql(query).to_arrow_table()
    keys = sort_keys(table, [c.strip() for c in order_by.split(",")]) if order_by else []
    by = sort_keys(table, [partition_by])
    rows = order_of(by, np.arange(table.num_rows))  # grouped by partition, in the query's order within each
    changes = np.zeros(max(len(rows) - 1, 0), bool)
    for key in by:
        changes |= key[rows[1:]] != key[rows[:-1]]
    groups = np.split(rows, np.flatnonzero(changes) + 1) if len(rows) else []
    # text as dictionaries (gathering their indices, not the strings; Parquet writes them so anyway),
    # each column in one piece (a take from many pieces joins them all again, per partition)
    table = pa.table({f.name: pc.dictionary_encode(table.column(f.name)) if pa.types.is_string(f.type)
                      else table.column(f.name) for f in table.schema}).combine_chunks()
    column = table.column(partition_by)

    def write(group: np.ndarray) -> None:
        value = column[int(group[0])].as_py()
        target = folder / f"{partition_by}={value}"
        target.mkdir()
        # without the Arrow schema: readers see text as text, not as the dictionaries written here
        write_parquet(table.take(order_of(keys, group)), target / "data_0.parquet", compression=STAGE_COMPRESSION,
                      store_schema=False)

    threads = int(con.execute("SELECT current_setting('threads')").fetchone()[0])
    with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
        list(pool.map(write, groups))
