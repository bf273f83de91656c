"""The SQL stages per day partition, as Dask tasks, each with its own DuckDB (``--scheduler``).

The same ``sql/*.sql`` files as the local build (``executor``; a partitioned stage's day pieces
without their final ``ORDER BY``, as they are sorted once when put together); each task runs them
over the plots of one UTC day and of ``dask.stage_day_margin_s`` either side, and keeps the rows
the day **owns** (``OWNED``): tracks and encounters cross midnight, so a day keeps those that
start on it, and everything made from them. Three passes, each a set of tasks:

1. ``tracks`` per day, over [day - margin, day + 1 day + margin). A track owned by the day
   starts at least ``margin >= gap_limit_s`` after the window's start, so its start is the true
   one; its end is checked: an owned track that ends within ``gap_limit_s`` of the window's end
   *and* has a plot of its key after that within ``gap_limit_s`` (the track goes on) makes the
   task widen its margin (doubling, up to 8x) and build again, never keep a cut track.
2. the stages that are global by nature (``WHOLE``: ``primary_plots``, whose association votes
   one bias per primary radar over all its links) once, as one task over the whole span.
3. the other stages per day, over the **whole** tracks of pass 1 that reach the day (ending on or
   after its start, starting before its window's end) and their plots. An encounter is owned by
   the day of its first track's start; its island of overlapping tracks is whole when its last
   track ends before the window's end (else the margin is widened as in pass 1).

Why three passes rather than every stage over one window per day: with the whole tracks of pass
1, no later stage sees a track cut by its window (a partner, a primary link, a track of the same
island at the edge), so one check of each pass is enough; in one pass each of those would need
its own. Within a task the stages that others read are built into a scratch file of the task;
the rest (``encounter_plots``, ``epochs``, ``segment_plots``) are written at once, owned rows only.

Each task writes its owned rows into the new stage generation (unpublished: readers see the
generation in force); the partitioned tables (``part``, read one partition per estimator task)
are then put together, one task per partition, into one file per partition in the order of the
stage's own ``ORDER BY``; the driver publishes the generation once all are done. Only counts
and seconds come back to the driver. Rows equal the local build's (ids are hashes of radar, key
and start time): ``tests/stages/test_by_day.py``.
"""

from __future__ import annotations

import os
import shutil
import time
from datetime import datetime, timedelta, timezone
from pathlib import Path

import distributed

from pipeline.config import Config
from pipeline.faults import checkpoint
from pipeline.stages.executor import build_stage
from pipeline.stages.registry import STAGES, Stage
from pipeline.warehouse import Warehouse, WarehouseError
from pipeline.warehouse.layout import close_duckdb, sql_str

DAY = timedelta(days=1)
MAX_WIDENING = 8  # a day's margin doubles up to this many times the configured one

_DAY_BOUNDS = "getvariable('day_start') AND {col} < getvariable('day_end')"
_OWNED_TRACKS = f"SELECT track_id FROM tracks WHERE time_start >= {_DAY_BOUNDS.format(col='time_start')}"
_OWNED_ENCOUNTERS = (
    "SELECT encounter_id FROM encounters GROUP BY encounter_id "
    f"HAVING min(time_start) >= {_DAY_BOUNDS.format(col='min(time_start)')}"
)

# the rows of each stage table a day owns: a condition on the table's rows, in the day's DuckDB
# (its views are the stages as the day's task built them; day_start <= t < day_end is the day)
OWNED: dict[str, str] = {
    "tracks": f"time_start >= {_DAY_BOUNDS.format(col='time_start')}",  # a track: the day it starts
    "track_plots": f"track_id IN ({_OWNED_TRACKS})",  # its track's day
    "segments": f"track_id IN ({_OWNED_TRACKS})",
    # a plot's cell: the plot's own day (a function of the plot and cell_size_m alone)
    "grid": f"plot_id IN (SELECT plot_id FROM plots WHERE time >= {_DAY_BOUNDS.format(col='time')})",
    "encounters": f"encounter_id IN ({_OWNED_ENCOUNTERS})",  # an encounter: its first track's start
    "encounter_plots": f"encounter_id IN ({_OWNED_ENCOUNTERS})",  # its encounter's day
    "epochs": f"encounter_id IN ({_OWNED_ENCOUNTERS})",
    "segment_plots": f"encounter_id IN ({_OWNED_ENCOUNTERS})",
}
_READ_BY_RULES = ("tracks", "encounters")  # the stage tables OWNED and _beyond_window read
FIRST = ("tracks",)  # pass 1: from the plots alone
WHOLE = ("primary_plots",)  # pass 2: once over the whole span


class StageMarginError(WarehouseError):
    """A day's tracks or encounters reach beyond its widest window."""


def stage_days(warehouse: Warehouse, window: tuple[datetime, datetime] | None = None) -> list[datetime]:
    """The UTC days holding plots (from the ``plots/day=D`` folders: no scan), within ``window``."""
    days = sorted(datetime.fromisoformat(p.name.split("=", 1)[1]).replace(tzinfo=timezone.utc)
                  for p in warehouse.plots_dir.glob("day=*") if p.is_dir()) if warehouse.plots_dir.exists() else []
    if window is not None:
        days = [d for d in days if d + DAY > window[0] and d < window[1]]
    return days


def execute_stages_by_day(warehouse: Warehouse, stages: tuple[Stage, ...], config: Config, client, progress=None,
                          window: tuple[datetime, datetime] | None = None) -> dict[str, dict]:
    """Build ``stages`` as Dask tasks on ``client``: per day, with each task's own DuckDB (module docstring).

    Same arguments and the same tables as ``execute_stages``; returns {stage: {"rows", "seconds",
    "tasks"}}, seconds being the tasks' time summed (over workers), and for the first stage of each
    per-day pass also ``margin_s``, the widest margin a day of that pass needed. The generation is
    published only when every task is done; a failure publishes nothing."""
    names = [s.name for s in stages]
    if any(s not in STAGES for s in stages):  # the tasks build the project's stages by name
        raise WarehouseError("the per-day build runs the project's own SQL stages (sql/): build other stages "
                             "without --scheduler")
    unknown = [n for n in names if n not in OWNED and n not in WHOLE]
    if unknown:
        raise WarehouseError(f"stage(s) {', '.join(unknown)} have no day-ownership rule in pipeline/stages/by_day.py "
                             "(OWNED): add one, or build the stages without --scheduler")
    first = [n for n in names if n in FIRST]
    whole = [n for n in names if n in WHOLE]
    rest = [n for n in names if n not in FIRST and n not in WHOLE]
    stats: dict[str, dict] = {n: {"rows": 0, "seconds": 0.0, "tasks": 0} for n in names}
    with warehouse.lock("stages"):
        days = stage_days(warehouse, window)
        generation = warehouse.new_stage_generation()
        staging = warehouse.tmp_dir()
        futures: list = []
        try:
            for name in names:  # the generation's SQL stage tables start empty (not the linked old ones)
                shutil.rmtree(warehouse.stage_dir(name, generation), ignore_errors=True)
                warehouse.stage_dir(name, generation).mkdir(parents=True)
            partitioned = {s.name: s.partition_by for s in stages if s.partition_by}
            job = dict(warehouse=warehouse, config=config, generation=generation, staging=str(staging),
                       window=window, partitioned=partitioned)
            for group in (first, whole, rest):
                if not group:
                    continue
                if progress:
                    for name in group:
                        progress(name + ("" if group is whole else f" ({len(days)} days)"))
                if group is whole:
                    futures = [client.submit(_whole_task, group, pure=False, **job)]
                else:
                    futures = [client.submit(_day_task, group, day, pure=False, **job) for day in days]
                for result in client.gather(futures):
                    for name, st in result.items():
                        if name == "margin_s":  # the widest margin a day of this pass needed
                            stats[group[0]]["margin_s"] = max(stats[group[0]].get("margin_s", 0.0), st)
                            continue
                        stats[name]["rows"] += st["rows"]
                        stats[name]["seconds"] += st["seconds"]
                        stats[name]["tasks"] += 1
            # one task per partition number, putting together that partition of every partitioned stage
            parts: dict[str, list[str]] = {}
            for name, by in partitioned.items():
                for folder in sorted((staging / name).glob(f"{by}=*")):
                    parts.setdefault(folder.name.split("=", 1)[1], []).append(name)
            futures = [client.submit(_gather_part, warehouse, generation, str(staging), names_, part, pure=False)
                       for part, names_ in sorted(parts.items())]
            for seconds in client.gather(futures):
                for name, st in seconds.items():
                    stats[name]["seconds"] += st
            checkpoint("stages-before-publish")
        except BaseException as failure:
            if futures and isinstance(failure, Exception):
                # the other tasks end before their folders go: cancelling does not stop a running
                # task, which would write into a generation or staging folder removed under it
                distributed.wait(futures)
            elif futures:  # interrupted: the driver closes the cluster
                client.cancel(futures)
            shutil.rmtree(warehouse.root / "stages" / generation, ignore_errors=True)
            raise
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        warehouse.publish_stage_generation(generation)
    return stats


def _stage(name: str) -> Stage:
    return next(s for s in STAGES if s.name == name)


def _open(warehouse: Warehouse, generation: str, window, lo: datetime, hi: datetime):
    """A DuckDB over the warehouse whose stage views are ``generation``'s and whose ``plots`` are
    those with lo <= time < hi (within ``window``); ``window_plots`` are all of the window's."""
    con = warehouse.connect()
    try:
        _restrict(con, warehouse, generation, window, lo, hi)
    except BaseException:
        close_duckdb(con)
        raise
    return con


def _restrict(con, warehouse: Warehouse, generation: str, window, lo: datetime, hi: datetime) -> None:
    """``_open``'s views on connection ``con``."""
    for name in [s.name for s in STAGES]:
        con.execute(warehouse.stage_view(name, generation))
    con.execute("ALTER VIEW plots RENAME TO all_plots")
    w0, w1 = window if window is not None else (None, None)
    con.execute("SET VARIABLE window_start = ?::TIMESTAMPTZ", [w0])
    con.execute("SET VARIABLE window_end = ?::TIMESTAMPTZ", [w1])
    con.execute("CREATE VIEW window_plots AS SELECT * FROM all_plots WHERE "
                "(getvariable('window_start') IS NULL OR time >= getvariable('window_start')) AND "
                "(getvariable('window_end') IS NULL OR time < getvariable('window_end'))")
    con.execute("SET VARIABLE span_start = ?::TIMESTAMPTZ", [lo])
    con.execute("SET VARIABLE span_end = ?::TIMESTAMPTZ", [hi])
    con.execute("CREATE VIEW plots AS SELECT * FROM window_plots "
                "WHERE time >= getvariable('span_start') AND time < getvariable('span_end')")


def _build_local(con, stage: Stage, config: Config, scratch: Path) -> float:
    """Build ``stage`` over ``con`` into ``scratch`` (this task's, not the warehouse's) and make its view
    read it; returns the seconds taken."""
    start = time.perf_counter()
    for key, value in stage.parameters(config).items():
        con.execute(f"SET VARIABLE {key} = {value!r}")
    path = scratch / f"{stage.name}.parquet"
    con.execute(f"COPY ({stage.sql().strip().rstrip(';')}) TO '{sql_str(str(path))}' (FORMAT parquet)")
    con.execute(f"CREATE OR REPLACE VIEW {stage.name} AS SELECT * FROM read_parquet('{sql_str(str(path))}')")
    return time.perf_counter() - start


def _write_owned(con, warehouse: Warehouse, generation: str, staging: Path, name: str, day: datetime,
                 partition_by: str | None, made: str | None = None) -> int:
    """Write the day's own rows of ``name`` (of its view, or of the SELECT ``made``): into the
    generation, or (partitioned) into ``staging`` by partition, to be put together by
    ``_gather_part``. Returns the rows written."""
    query = f"SELECT * FROM {name if made is None else f'({made}) AS made'} WHERE {OWNED[name]}"
    stem = f"day-{day:%Y%m%d}"
    if partition_by is None:
        target = warehouse.stage_dir(name, generation) / f"{stem}.parquet"
        tmp = target.with_name(f".{stem}.{os.getpid()}.tmp")
        [(rows,)] = con.execute(f"COPY ({query}) TO '{sql_str(str(tmp))}' (FORMAT parquet)").fetchall()
        os.replace(tmp, target)  # a task run again (a worker lost) replaces its own file
    else:
        built = staging / f".{name}-{stem}-{os.getpid()}"
        shutil.rmtree(built, ignore_errors=True)
        [(rows,)] = con.execute(f"COPY ({query}) TO '{sql_str(str(built))}' "
                                f"(FORMAT parquet, PARTITION_BY ({partition_by}), WRITE_PARTITION_COLUMNS true)").fetchall()
        for folder in built.glob(f"{partition_by}=*"):
            (staging / name / folder.name).mkdir(parents=True, exist_ok=True)
            for k, f in enumerate(sorted(folder.glob("*.parquet"))):
                os.replace(f, staging / name / folder.name / f"{stem}-{k}.parquet")
        shutil.rmtree(built, ignore_errors=True)
    return rows


def _day_task(names: list[str], day: datetime, *, warehouse: Warehouse, config: Config, generation: str,
              staging: str, window, partitioned: dict[str, str]) -> dict:
    """One day's stages ``names`` (pass 1: tracks from the plots; pass 3: the rest from the whole
    tracks), widening its margin until what it owns lies inside its window."""
    checkpoint("dask-task")
    staging = Path(staging)
    w0, w1 = window if window is not None else (None, None)
    day_start, day_end = max(day, w0) if w0 else day, min(day + DAY, w1) if w1 else day + DAY
    margin = config.dask.stage_day_margin_s
    gap = config.tracks.gap_limit_s
    scratch, con = warehouse.tmp_dir(), None
    try:
        con = _open(warehouse, generation, window, day, day + DAY)  # the span is set for each margin tried
        con.execute("SET VARIABLE day_start = ?::TIMESTAMPTZ", [day_start])
        con.execute("SET VARIABLE day_end = ?::TIMESTAMPTZ", [day_end])
        if FIRST[0] not in names:  # pass 3: the whole tracks that reach the day's window
            con.execute("ALTER VIEW tracks RENAME TO all_tracks")
            con.execute("CREATE VIEW tracks AS SELECT * FROM all_tracks WHERE time_end >= getvariable('day_start') "
                        "AND time_start < getvariable('reach_end')")
        # the stages that no other stage of the pass, no ownership rule and no margin check reads
        # are written at once, their owned rows only
        leaves = [n for n in names if not any(n in _stage(o).inputs for o in names) and n not in _READ_BY_RULES]
        while True:
            hi = day + DAY + timedelta(seconds=margin)
            con.execute("SET VARIABLE reach_end = ?::TIMESTAMPTZ", [hi])
            if FIRST[0] in names:  # pass 1: the plots of the window
                lo, span_end = day - timedelta(seconds=margin), hi
            else:  # pass 3: the plots of those tracks, and of the day
                first, last = con.execute("SELECT min(time_start), max(time_end) FROM tracks").fetchone()
                lo = min(day_start, first) if first is not None else day_start
                span_end = max(day_end, last + timedelta(microseconds=1)) if last is not None else day_end
            con.execute("SET VARIABLE span_start = ?::TIMESTAMPTZ", [lo])
            con.execute("SET VARIABLE span_end = ?::TIMESTAMPTZ", [span_end])
            seconds = {name: _build_local(con, _stage(name), config, scratch) for name in names if name not in leaves}
            reach = _beyond_window(con, names, gap, hi)
            if reach is None:
                break
            if margin * 2 > config.dask.stage_day_margin_s * MAX_WIDENING:
                raise StageMarginError(
                    f"{reach} goes on past {hi:%Y-%m-%d %H:%M:%S} UTC, {margin:g} s after the day {day:%Y-%m-%d}: "
                    f"raise dask.stage_day_margin_s (now {config.dask.stage_day_margin_s:g}) or build the stages "
                    "without --scheduler")
            margin *= 2
        out: dict = {"margin_s": margin}
        for name in names:
            start = time.perf_counter()
            made = None
            if name in leaves:
                for key, value in _stage(name).parameters(config).items():
                    con.execute(f"SET VARIABLE {key} = {value!r}")
                # a partitioned table's rows are sorted when its partitions are put together
                made = _stage(name).unordered_sql() if name in partitioned else _stage(name).sql().strip().rstrip(";")
            rows = _write_owned(con, warehouse, generation, staging, name, day, partitioned.get(name), made)
            out[name] = {"rows": rows, "seconds": seconds.get(name, 0.0) + time.perf_counter() - start}
        return out
    finally:
        if con is not None:
            close_duckdb(con)
        shutil.rmtree(scratch, ignore_errors=True)


def _beyond_window(con, names: list[str], gap: float, hi: datetime) -> str | None:
    """What the day owns that may go on past its window's end ``hi`` (a description), or None.

    Pass 1: an owned track ending within ``gap`` of the end with a plot of its key after it, within
    ``gap`` and inside the nightly window: it goes on. Pass 3: an owned encounter whose last
    track ends at or after the end (a track starting later could still join its island)."""
    con.execute("SET VARIABLE reach_end = ?::TIMESTAMPTZ", [hi])
    if FIRST[0] in names:
        row = con.execute(
            f"SELECT radar, aircraft_key, time_start FROM tracks AS t WHERE {OWNED['tracks']} "
            f"AND epoch(getvariable('reach_end')) - epoch(t.time_end) <= {gap!r} "
            # only plots past the window's end can go on with it (one inside would be in the track)
            "AND EXISTS (SELECT 1 FROM window_plots AS p WHERE p.time >= getvariable('reach_end') "
            f"AND p.time <= getvariable('reach_end') + to_microseconds({int(gap * 1e6) + 1}) "
            "AND p.radar = t.radar AND p.aircraft_key = t.aircraft_key "
            f"AND p.time > t.time_end AND epoch(p.time) - epoch(t.time_end) <= {gap!r}) LIMIT 1"
        ).fetchone()
        return None if row is None else f"the track of {row[0]} {row[1]} from {row[2]:%Y-%m-%d %H:%M:%S}"
    if "encounters" not in names:
        return None
    row = con.execute(
        f"SELECT encounter_id, max(time_end) FROM encounters WHERE {OWNED['encounters']} GROUP BY encounter_id "
        "HAVING max(time_end) >= getvariable('reach_end') LIMIT 1"
    ).fetchone()
    return None if row is None else f"encounter {row[0]} (to {row[1]:%Y-%m-%d %H:%M:%S})"


def _whole_task(names: list[str], *, warehouse: Warehouse, config: Config, generation: str, staging: str, window,
                partitioned: dict[str, str]) -> dict:
    """The global stages ``names`` once over the whole span, into the generation (as the local build)."""
    checkpoint("dask-task")
    out = {}
    with warehouse.connection() as con:
        for name in [s.name for s in STAGES]:
            con.execute(warehouse.stage_view(name, generation))
        if window is not None:
            from pipeline.stages.executor import restrict_plots

            restrict_plots(con, *window)
        for name in names:
            start = time.perf_counter()
            rows = build_stage(warehouse, con, _stage(name), config, generation)
            out[name] = {"rows": rows, "seconds": time.perf_counter() - start}
    return out


def _order(name: str) -> str:
    """The order a partitioned stage's rows are written in (its SQL's final ``ORDER BY``)."""
    stage = _stage(name)
    if stage.order_by() is None:
        raise WarehouseError(f"{stage.sql_path}: a partitioned stage must end with ORDER BY (its rows' order)")
    return stage.order_by()


def _gather_part(warehouse: Warehouse, generation: str, staging: str, names: list[str], part: str) -> dict[str, float]:
    """Partition ``part`` of the partitioned stages ``names``: the days' files of each, in the stage's
    order, as one file; returns the seconds per stage."""
    checkpoint("dask-task")
    out = {}
    con = warehouse._duckdb(warehouse.memory_limit)
    try:
        for name in names:
            start = time.perf_counter()
            by = _stage(name).partition_by
            files = sorted((Path(staging) / name / f"{by}={part}").glob("*.parquet"))
            target = warehouse.stage_dir(name, generation) / f"{by}={part}"
            target.mkdir(parents=True, exist_ok=True)
            listed = ", ".join(f"'{sql_str(str(f))}'" for f in files)
            tmp = target / f".part-0.{os.getpid()}.tmp"
            con.execute(f"COPY (SELECT * FROM read_parquet([{listed}]) ORDER BY {_order(name)}) "
                        f"TO '{sql_str(str(tmp))}' (FORMAT parquet)")
            os.replace(tmp, target / "part-0.parquet")
            out[name] = time.perf_counter() - start
    finally:
        close_duckdb(con)
    return out
