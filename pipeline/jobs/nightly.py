"""The nightly batch: new files of an archive in, versions and a report out, resumable.

One run: take the nightly lock (a second run exits at once, saying who holds it); find
the archive's files not yet ingested (by content hash); ingest them; rebuild the SQL
stages over the rolling window of days ending with the newest plot; run the configured
estimators; write a report of each version published (and the index of the reports);
append a run record to ``nightly.jsonl``.

Resume: every step is all-or-nothing (files by the manifest, stages by a folder swap,
versions by the catalog), and ``nightly_state.json`` remembers the input fingerprint
the last complete run estimated, so a run killed after ingest is finished by the next
one even though it finds no new file. A night with nothing new publishes nothing.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path

from pipeline.formats import rawlogs
from pipeline.config import Config
from pipeline.faults import checkpoint
from pipeline.run import run_change_alarm, run_estimate, run_reports
from pipeline.stages import run_stages
from pipeline.sites import load_sites
from pipeline.ingest import ingest
from pipeline.warehouse import Warehouse, utcnow
from pipeline.warehouse.cluster import dask_client

EXIT_OK, EXIT_FAILED, EXIT_NOTHING_NEW, EXIT_LOCKED, EXIT_CHANGED = 0, 1, 2, 3, 4


@dataclass
class NightlyResult:
    """What a nightly run did: its exit code (``EXIT_*``), a one-line message, its run record."""

    exit_code: int
    message: str
    record: dict = field(default_factory=dict)


def nightly_lock(warehouse: Warehouse):
    """The nightly lock (``.nightly.lock``), non-blocking: yields None when taken, else who holds it."""
    return warehouse.try_lock("nightly", "nightly run")


def _window(warehouse: Warehouse, days: int):
    """The ``days`` whole UTC days ending with the newest plot's day, as (start, end); None without plots."""
    with warehouse.connection() as con:
        newest = con.execute("SELECT max(time) FROM plots").fetchone()[0]
    if newest is None:
        return None
    end_day = datetime(newest.year, newest.month, newest.day, tzinfo=timezone.utc) + timedelta(days=1)
    return end_day - timedelta(days=days), end_day


def plan(archive: str | Path, warehouse: Warehouse) -> tuple[list[rawlogs.RawFile], list[Path]]:
    """The archive's files whose content is not in the manifest yet, and the files skipped for their format."""
    files, skipped = rawlogs.discover([archive], exclude=warehouse.root)
    known = set(warehouse.read_manifest().column("source_sha256").to_pylist())
    seen: set[str] = set()
    new = []
    for path in files:
        raw = rawlogs.describe(path)
        if raw.sha256 not in known and raw.sha256 not in seen:
            seen.add(raw.sha256)
            new.append(raw)
    return new, skipped


def run_nightly(
    archive: str | Path, sites_file: str | Path, warehouse: Warehouse, config: Config, *, window_days: int,
    algorithms: tuple[str, ...], scheduler: str | None = None, dry_run: bool = False, client=None, say=print,
    report: bool = True,
) -> NightlyResult:
    """One nightly run over ``archive`` (see the module docstring). A failed ingest, stage build,
    estimate or report is recorded in ``nightly.jsonl`` and returned as EXIT_FAILED, not raised.

    Parameters
    ----------
    window_days
        The stages and estimates cover this many days, ending with the newest plot's day.
    algorithms
        The estimators to run; each version published gets its report (the run record's
        ``report`` is the first one's), and the warehouse's report index is rewritten.
    dry_run
        Only say what would be done (``say`` prints each new file).
    report
        Write the reports (False, ``--no-report``: the record's report is None).
    """
    started = utcnow()
    t0 = time.perf_counter()
    record: dict = {"started_at": started.isoformat(), "archive": str(archive), "algorithms": list(algorithms),
                    "window_days": window_days, "dry_run": dry_run}
    with nightly_lock(warehouse) as held_by:
        if held_by:
            return NightlyResult(EXIT_LOCKED, f"another nightly run is in progress: {held_by}")
        sites = load_sites(sites_file)
        new, skipped = plan(archive, warehouse)
        state = warehouse.read_state("nightly")
        pending = state.get("estimated_fingerprint") != warehouse.input_fingerprint() and warehouse.manifest_path.exists()
        record.update(found=[str(r.path) for r in new], skipped=[str(p) for p in skipped])
        if dry_run:
            days = sorted({d for r in new for d in _days(r, sites, config)})
            message = (f"plan: ingest {len(new)} new file(s) ({sum(r.size_bytes for r in new):,} bytes), days "
                       f"{', '.join(days) or '-'}; then rebuild the stages over the last {window_days} day(s) and run "
                       f"{', '.join(algorithms)}" if new or pending else "plan: nothing new, nothing to do")
            for r in new:
                say(f"  new: {r.path}")
            return NightlyResult(EXIT_OK, message, record)
        if not new and not pending:
            record.update(status="nothing new", seconds=time.perf_counter() - t0)
            warehouse.append_record("nightly", record)
            return NightlyResult(EXIT_NOTHING_NEW, "nothing new in the archive: nothing ingested, nothing published", record)
        timings = {}
        try:
            t = time.perf_counter()
            with contextlib.ExitStack() as stack:  # on the cluster when there is one, else in threads here
                # with --scheduler the files are converted and the stages built (per day) on its workers
                cluster = client or (stack.enter_context(dask_client(config, scheduler)) if scheduler else None)
                result = ingest([r.path for r in new], sites, warehouse, config, client=cluster) if new else None
                timings["ingest_s"] = time.perf_counter() - t
                record["ingested"] = [] if result is None else [
                    {"file": f.source, "status": f.status, "read": f.n_read, "accepted": f.n_accepted, "rejected": f.n_rejected}
                    for f in result.files
                ]
                checkpoint("nightly-after-ingest")
                window = _window(warehouse, window_days)
                record["window"] = None if window is None else [w.isoformat() for w in window]
                t = time.perf_counter()
                run_stages(warehouse, config, window=window, client=cluster if scheduler else None)
                timings["stages_s"] = time.perf_counter() - t
            checkpoint("nightly-after-stages")
            versions, changes = {}, []
            with contextlib.ExitStack() as stack:
                # without a scheduler, one local cluster for every estimate: one each would start and close
                # its own (seconds each), and the partitions the parametric split would not serve the
                # first field estimate (a field estimate's last read lets them go)
                shared = client if client is not None or scheduler else stack.enter_context(dask_client(config))
                for algorithm in algorithms:
                    t = time.perf_counter()
                    outcome = run_estimate(warehouse, config, algorithm, scheduler=scheduler, client=shared,
                                           window=window)
                    timings[f"{algorithm}_s"] = time.perf_counter() - t
                    versions[algorithm] = outcome.version
                    say(f"published version {outcome.version} ({algorithm})")
                    found = run_change_alarm(warehouse, config, outcome)
                    changes += found.to_dicts()
                    for c in found.iter_rows(named=True):
                        say(f"change: {c['radar']} {c['term']} {c['delta']:+.4g} {c['unit']} (sd {c['delta_sd']:.2g}) "
                            f"at {c['change_time']:%Y-%m-%d %H:%M} UTC, found by version {c['detected_in_version']}")
            record["changes"] = changes
            t = time.perf_counter()
            reports = run_reports(warehouse, config, list(versions.values())) if report else []
            timings["report_s"] = time.perf_counter() - t
            report_path = reports[0][0] if reports else None
            record.update(versions=versions, report=None if report_path is None else str(report_path),
                          reports=[str(r[0]) for r in reports],
                          report_index=str(warehouse.root / "reports" / "index.html") if reports else None)
        except Exception as exc:  # recorded for the scheduler, then reported as a failure
            record.update(status="failed", error=f"{type(exc).__name__}: {exc}", timings=timings,
                          seconds=time.perf_counter() - t0)
            warehouse.append_record("nightly", record)
            return NightlyResult(EXIT_FAILED, f"nightly run failed: {type(exc).__name__}: {exc}", record)
        warehouse.write_state("nightly", {"estimated_fingerprint": warehouse.input_fingerprint(), "versions": versions,
                                "at": utcnow().isoformat()})
        record.update(status="done", timings=timings, seconds=time.perf_counter() - t0)
        warehouse.append_record("nightly", record)
        found = f"; {len(changes)} bias change(s) found (bias_changes)" if changes else ""
        said = (f"{len(reports)} report(s), the first {report_path}; index {warehouse.root / 'reports' / 'index.html'}"
                if reports else "no report (--no-report)")
        return NightlyResult(EXIT_CHANGED if changes else EXIT_OK, f"ingested {len(new)} new file(s); published versions "
                             f"{', '.join(f'{v} ({a})' for a, v in versions.items())}; {said}{found}", record)


def _days(raw: rawlogs.RawFile, sites, config: Config) -> list[str]:
    """The UTC days a file's plots cover (for the plan; an unreadable file has none)."""
    import polars as pl

    from pipeline.ingest import parse_time

    days: set[str] = set()
    try:
        for batch in rawlogs.iter_batches(raw, sites, config.ingest, config.ingest.batch_bytes):
            if "time" in batch.text.columns:
                found = batch.text.select(parse_time(pl.col("time")).dt.date().alias("d")).drop_nulls().unique()["d"]
                days.update(d.isoformat() for d in found)
    except rawlogs.RawLogError:
        pass
    return sorted(days)
