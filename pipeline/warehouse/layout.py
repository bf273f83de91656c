"""Where the warehouse keeps its files, how it writes them, and its locks.

The layout under the root (the rest of the package writes only through these paths):

    network.json                          the network reference point (set once)
    sites/sites.parquet                   site records (a changed site is a new record)
    placement.json                        the site position each radar's plots were placed with
    manifest.parquet                      ingested files by content hash (the ingest commit record)
    plots/day=D/radar=R/part-<sha>.parquet
    rejects/part-<sha>.parquet
    resolved/part-<sha>.parquet           rejects taken in by a later ingest (visible with <sha>'s manifest row)
    service/part-<sha>.parquet            ASTERIX CAT034 service messages
    stages/<generation>/<stage>/...       stage tables, one generation of all of them built aside
    stages/_generation.json               the generation in force: replaced whole, so all stage tables change at once
    stages/_state.json                    what the stages were last built from
    bias/radar_bias/version=N/part-0.parquet
    bias/bias_field/version=N/part-0.parquet
    bias/versions.parquet                 the catalog: a version exists once it is listed here
    corrected/version=N/part-*.parquet    corrected plots of a version
    runs/<time>-<command>-<pid>.json      a record of every ingest, estimate and correct
    nightly.jsonl, nightly_state.json     the nightly job's run records and resume state
    .lock, .nightly.lock                  the warehouse lock and the nightly job's lock
    _tmp/                                 staging folders and DuckDB's spill files (duckdb-<pid>/, removed when the command ends)

Writes are all-or-nothing: a file is replaced by ``os.replace`` of a complete file,
a folder by a rename of a complete folder.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
import time
import uuid
from datetime import datetime, timezone
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.parquet as pq

DUCKDB_MEMORY_LIMIT = "2GB"  # default per connection (warehouse.duckdb_memory_limit); beyond it queries spill to disk

# JSON state files (read and replaced whole) and JSON-lines run records (appended), by name
STATE_FILES = {"stages": Path("stages") / "_state.json", "nightly": Path("nightly_state.json"),
               "placement": Path("placement.json")}
RECORD_FILES = {"nightly": Path("nightly.jsonl")}


def spill_dir(root: Path) -> Path:
    """This process's DuckDB spill folder under a warehouse ``root`` (removed when a command ends)."""
    return Path(root) / "_tmp" / f"duckdb-{os.getpid()}"


def close_duckdb(con: duckdb.DuckDBPyConnection) -> None:
    """Close a warehouse DuckDB (``Warehouse._duckdb``) and remove its spill folder."""
    spill = con.execute("SELECT current_setting('temp_directory')").fetchone()[0]
    con.close()
    if spill and Path(spill).parent.name.startswith("duckdb-"):
        shutil.rmtree(spill, ignore_errors=True)


class WarehouseError(RuntimeError):
    """A warehouse that cannot be used as asked; the message says what to do."""


def utcnow() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(timezone.utc)


def sql_str(text: str) -> str:
    """``text`` escaped for a single-quoted SQL string literal."""
    return text.replace("'", "''")


def write_parquet(table: pa.Table, path, compression: str = "zstd", store_schema: bool = True) -> None:
    """Parquet as the warehouse writes it: dictionaries for text columns only (and for columns that
    are dictionaries already), zstd level 1 (or ``compression``, at its default level);
    ``store_schema``: with the Arrow schema (pyarrow reads the columns back as their Arrow types).

    A failed write (a full disk, a file size limit) is a WarehouseError naming the file."""
    text = [f.name for f in table.schema if pa.types.is_string(f.type) or pa.types.is_dictionary(f.type)]
    try:
        pq.write_table(table, path, use_dictionary=text, compression=compression,
                       compression_level=1 if compression == "zstd" else None, store_schema=store_schema)
    except OSError as exc:
        raise WarehouseError(
            f"cannot write {path}: {exc.strerror or exc} (disk full?); this step made nothing visible, re-run it when there is room"
        ) from None


def read_snapshot(path: Path) -> pa.Table:
    """A Parquet file read through one open: a consistent snapshot even while a writer replaces it."""
    return pq.read_table(pa.BufferReader(path.read_bytes()))


def write_table_atomic(table: pa.Table, path: Path) -> None:
    """Write a Parquet file so that readers see the old file or the new one, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        write_parquet(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise WarehouseError(f"cannot write {path}: {exc.strerror or exc}; this step made nothing visible") from None
    finally:
        tmp.unlink(missing_ok=True)


def _try_flock(fh) -> bool:
    """Take an exclusive flock on an open file without waiting; False if another process holds it."""
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def _holder(fh) -> str:
    """What the holder of a lock file wrote into it."""
    fh.seek(0)
    return fh.read().strip()


@contextlib.contextmanager
def _holding(fh, what: str):
    """With the flock on ``fh`` taken: say who holds it while inside, then clear and release it."""
    fh.seek(0)
    fh.truncate()
    fh.write(f"{what} (pid {os.getpid()}, since {utcnow().isoformat()})\n")
    fh.flush()
    try:
        yield
    finally:
        fh.seek(0)
        fh.truncate()
        fcntl.flock(fh, fcntl.LOCK_UN)


class Layout:
    """Paths, locks, state files and the bounded DuckDB of a warehouse (a mixin of ``Warehouse``)."""

    root: Path

    # ---- paths -------------------------------------------------------------
    @property
    def plots_dir(self) -> Path:
        """Folder of the plot parts, ``day=D/radar=R/part-*.parquet``."""
        return self.root / "plots"

    @property
    def rejects_dir(self) -> Path:
        """Folder of the rejects parts."""
        return self.root / "rejects"

    @property
    def resolved_dir(self) -> Path:
        """Folder of the records of rejects taken in later (table resolved)."""
        return self.root / "resolved"

    @property
    def service_dir(self) -> Path:
        """Folder of the ASTERIX CAT034 service message parts."""
        return self.root / "service"

    @property
    def adsb_dir(self) -> Path:
        """Folder of the ASTERIX CAT021 ADS-B report parts."""
        return self.root / "adsb"

    @property
    def manifest_path(self) -> Path:
        """The manifest: the ingested files, the commit record of ingest."""
        return self.root / "manifest.parquet"

    @property
    def sites_path(self) -> Path:
        """The site records."""
        return self.root / "sites" / "sites.parquet"

    @property
    def network_path(self) -> Path:
        """The network reference point (JSON)."""
        return self.root / "network.json"

    @property
    def catalog_path(self) -> Path:
        """The catalog of published versions."""
        return self.root / "bias" / "versions.parquet"

    @property
    def stage_generation_path(self) -> Path:
        """The pointer to the stage generation in force (JSON)."""
        return self.root / "stages" / "_generation.json"

    def stage_generation(self) -> str | None:
        """The stage generation in force (a folder under ``stages/``); None in a warehouse whose
        stages were never built, or were built before generations (``stages/<name>/``)."""
        path = self.stage_generation_path
        return json.loads(path.read_text())["generation"] if path.exists() else None

    def stage_dir(self, name: str, generation: str | None = None) -> Path:
        """Folder of stage table ``name`` in ``generation`` (default: the one in force)."""
        generation = generation or self.stage_generation()
        return self.root / "stages" / generation / name if generation else self.root / "stages" / name

    def version_dir(self, table: str, version: int) -> Path:
        """Folder of one version of bias table ``table`` (radar_bias, bias_field)."""
        return self.root / "bias" / table / f"version={version}"

    def changes_path(self, version: int) -> Path:
        """The bias_changes rows a version found (written after its publish)."""
        return self.root / "bias" / "bias_changes" / f"version={version}" / "part-0.parquet"

    def corrected_path(self, version: int) -> Path:
        """Folder of a version's corrected plots."""
        return self.root / "corrected" / f"version={version}"

    def tmp_dir(self) -> Path:
        """A new, empty staging folder under ``_tmp/``; the caller removes it."""
        d = self.root / "_tmp" / uuid.uuid4().hex
        d.mkdir(parents=True)
        return d

    # ---- locks ---------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self, what: str, wait_s: float = 600.0):
        """An exclusive lock on the warehouse (ingest, stages, publish), waiting up to ``wait_s``.

        ``what`` is written into the lock file, so that a waiter that gives up can say who holds it."""
        with open(self.root / ".lock", "a+") as fh:
            deadline = time.monotonic() + wait_s
            while not _try_flock(fh):
                if time.monotonic() > deadline:
                    raise WarehouseError(f"warehouse {self.root} is locked by: {_holder(fh)}") from None
                time.sleep(0.2)
            with _holding(fh, what):
                yield

    @contextlib.contextmanager
    def try_lock(self, name: str, what: str):
        """A named lock (file ``.<name>.lock``) taken without waiting.

        Yields None when taken (held until the block ends), else who holds it (``what`` of the holder)."""
        with open(self.root / f".{name}.lock", "a+") as fh:
            if not _try_flock(fh):
                yield _holder(fh) or f"another {what}"
                return
            with _holding(fh, what):
                yield None

    # ---- state files and run records ------------------------------------------
    def read_state(self, name: str) -> dict:
        """The JSON state file ``name`` (one of ``STATE_FILES``); {} when it was never written."""
        path = self.root / STATE_FILES[name]
        return json.loads(path.read_text()) if path.exists() else {}

    def write_state(self, name: str, state: dict) -> None:
        """Replace the JSON state file ``name`` whole (readers see the old state or the new one)."""
        path = self.root / STATE_FILES[name]
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
        tmp.write_text(json.dumps(state, indent=1, default=str))
        os.replace(tmp, path)

    def append_record(self, name: str, record: dict) -> None:
        """Append one JSON line to the run-record file ``name`` (one of ``RECORD_FILES``)."""
        with open(self.root / RECORD_FILES[name], "a") as fh:
            fh.write(json.dumps(record, default=str) + "\n")

    def record_run(self, command: str, config_json: str, summary: dict) -> Path:
        """A JSON record of one run (command, configuration, what it did) under runs/."""
        now = utcnow()
        path = self.root / "runs" / f"{now.strftime('%Y%m%dT%H%M%S.%fZ')}-{command}-{os.getpid()}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"command": command, "at": now.isoformat(), "config": json.loads(config_json), "summary": summary}
        path.write_text(json.dumps(record, indent=1, default=str))
        return path

    # ---- DuckDB --------------------------------------------------------------
    def _duckdb(self, memory_limit: str) -> duckdb.DuckDBPyConnection:
        """An in-memory DuckDB in UTC whose memory is bounded: beyond the limit it spills to a folder
        of its own under this process's spill folder (``spill_dir``; DuckDBs sharing one clash over
        their temporary files). Close it with ``close_duckdb``, which removes that folder."""
        con = duckdb.connect(":memory:")
        spill = spill_dir(self.root) / uuid.uuid4().hex[:12]
        spill.mkdir(parents=True, exist_ok=True)
        con.execute("SET TimeZone = 'UTC'")
        con.execute(f"SET memory_limit = '{memory_limit}'")
        con.execute(f"SET temp_directory = '{sql_str(str(spill))}'")
        con.execute("SET enable_progress_bar = false")
        return con
