"""The Parquet warehouse: layout, locks, atomic writes, DuckDB views, and versions.

Only this module (and ``jobs/``) reads or writes warehouse files. Layout:

    network.json                          the network reference point (set once)
    sites/sites.parquet                   site records (a changed site is a new record)
    manifest.parquet                      ingested files by content hash (the ingest commit record)
    plots/day=D/radar=R/part-<sha>.parquet
    rejects/part-<sha>.parquet
    service/part-<sha>.parquet            ASTERIX CAT034 service messages
    stages/<stage>/...                    SQL stage outputs, each replaced whole by a rename
    bias/radar_bias/version=N/part-0.parquet
    bias/bias_field/version=N/part-0.parquet
    bias/versions.parquet                 the catalog: a version exists once it is listed here

Visibility rules that make every write all-or-nothing: a plot file is visible only
when its source hash is in the manifest; a version only when it is in the catalog;
the manifest and the catalog are replaced by ``os.replace`` of a complete file.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import duckdb
import polars as pl
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.parquet as pq

from pipeline import schemas
from pipeline.faults import checkpoint
from pipeline.geometry import Frame
from pipeline.sites import Site


DUCKDB_MEMORY_LIMIT = "2GB"  # default per connection (warehouse.duckdb_memory_limit); beyond it queries spill to disk


class WarehouseError(RuntimeError):
    """A warehouse that cannot be used as asked; the message says what to do."""


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def write_parquet(table: pa.Table, path) -> None:
    """Parquet as the warehouse writes it: dictionaries for text columns only, zstd level 1.

    A failed write (a full disk, a file size limit) is a WarehouseError naming the file."""
    text = [f.name for f in table.schema if pa.types.is_string(f.type)]
    try:
        pq.write_table(table, path, use_dictionary=text, compression="zstd", compression_level=1)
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


@dataclass(frozen=True)
class Warehouse:
    root: Path
    memory_limit: str = DUCKDB_MEMORY_LIMIT  # per DuckDB connection over the warehouse

    @classmethod
    def from_config(cls, config, create: bool = False) -> "Warehouse":
        """The warehouse at ``warehouse.path``, its DuckDB connections bounded by ``warehouse.duckdb_memory_limit``."""
        return cls.open(config.warehouse.path, create, config.warehouse.duckdb_memory_limit)

    @classmethod
    def open(cls, path: str | Path, create: bool = False, memory_limit: str = DUCKDB_MEMORY_LIMIT) -> "Warehouse":
        root = Path(path).resolve()
        if not root.exists():
            if not create:
                raise WarehouseError(f"no warehouse at {root}: run `radar-bias ingest ... --warehouse {path}` first")
            root.mkdir(parents=True)
        elif not root.is_dir():
            raise WarehouseError(f"{root} is not a directory")
        return cls(root, memory_limit)

    # ---- paths -------------------------------------------------------------
    @property
    def plots_dir(self) -> Path:
        return self.root / "plots"

    @property
    def rejects_dir(self) -> Path:
        return self.root / "rejects"

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.parquet"

    @property
    def sites_path(self) -> Path:
        return self.root / "sites" / "sites.parquet"

    @property
    def catalog_path(self) -> Path:
        return self.root / "bias" / "versions.parquet"

    def stage_dir(self, name: str) -> Path:
        return self.root / "stages" / name

    def version_dir(self, table: str, version: int) -> Path:
        return self.root / "bias" / table / f"version={version}"

    def tmp_dir(self) -> Path:
        d = self.root / "_tmp" / uuid.uuid4().hex
        d.mkdir(parents=True)
        return d

    # ---- lock ----------------------------------------------------------------
    @contextlib.contextmanager
    def lock(self, what: str, wait_s: float = 600.0):
        """An exclusive lock on the warehouse (ingest, stages, publish)."""
        path = self.root / ".lock"
        with open(path, "a+") as fh:
            deadline = time.monotonic() + wait_s
            while True:
                try:
                    fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        fh.seek(0)
                        raise WarehouseError(f"warehouse {self.root} is locked by: {fh.read().strip()}") from None
                    time.sleep(0.2)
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

    # ---- network frame and sites ---------------------------------------------
    def network_frame(self) -> Frame:
        path = self.root / "network.json"
        if not path.exists():
            raise WarehouseError(f"warehouse {self.root} has no network frame yet: ingest plots first")
        data = json.loads(path.read_text())
        return Frame(data["lat_deg"], data["lon_deg"], 0.0)

    def set_network_frame(self, frame: Frame) -> Frame:
        """Store the network reference point once; later calls return the stored one."""
        path = self.root / "network.json"
        if path.exists():
            return self.network_frame()
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"lat_deg": frame.lat_deg, "lon_deg": frame.lon_deg}))
        os.replace(tmp, path)
        return frame

    def read_sites(self) -> list[Site]:
        """The site record in force (the newest) for every radar."""
        if not self.sites_path.exists():
            return []
        rows = read_snapshot(self.sites_path).to_pylist()
        newest: dict[str, dict] = {}
        for row in rows:
            if row["radar"] not in newest or row["recorded_at"] >= newest[row["radar"]]["recorded_at"]:
                newest[row["radar"]] = row
        out = []
        for radar in sorted(newest):
            r = newest[radar]
            out.append(
                Site(
                    radar, r["lat_deg"], r["lon_deg"], r["alt_m"], r["rotation_s"], r["sigma_range_m"],
                    r["sigma_azimuth_deg"], r["sac"], r["sic"],
                )
            )
        return out

    def record_sites(self, sites: list[Site]) -> list[str]:
        """Append a record for each new or changed site; returns the ids that changed."""
        existing = read_snapshot(self.sites_path).to_pylist() if self.sites_path.exists() else []
        in_force = {s.id: s for s in self.read_sites()}
        now = utcnow()
        changed, rows = [], list(existing)
        for site in sites:
            values = site.to_dict()
            values.pop("name", None)
            sha = hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()
            old = in_force.get(site.id)
            if old is not None and old == Site(**{**values, "name": None}):
                continue
            changed.append(site.id)
            rows.append(
                {
                    "radar": site.id, "lat_deg": site.lat_deg, "lon_deg": site.lon_deg, "alt_m": site.alt_m,
                    "rotation_s": site.rotation_s, "sigma_range_m": site.sigma_range_m,
                    "sigma_azimuth_deg": site.sigma_azimuth_deg, "sac": site.sac, "sic": site.sic,
                    "recorded_at": now, "site_sha256": sha,
                }
            )
        if changed:
            write_table_atomic(pa.Table.from_pylist(rows, schema=schemas.SITES.schema), self.sites_path)
        return changed

    # ---- manifest ------------------------------------------------------------
    def read_manifest(self) -> pa.Table:
        if not self.manifest_path.exists():
            return schemas.MANIFEST.schema.empty_table()
        return read_snapshot(self.manifest_path)

    def commit_files(self, entries: list[dict]) -> None:
        """Append ingested files to the manifest: from now on their plots are visible."""
        table = pa.concat_tables(
            [self.read_manifest(), pa.Table.from_pylist(entries, schema=schemas.MANIFEST.schema)]
        )
        write_table_atomic(table, self.manifest_path)

    @property
    def service_dir(self) -> Path:
        return self.root / "service"

    def write_ingested(
        self, raw_file, plots: pa.Table | None, rejects: pa.Table | None, service: pa.Table | None = None, part: int = 0
    ) -> None:
        """Write one batch of an input file: its plots (by day and radar), rejects and service
        messages, invisible until the file is committed. File names carry the source hash and
        the batch number; ``remove_ingested`` clears a killed run's leftovers before a re-run."""
        name = f"part-{raw_file.sha256[:16]}-{part:05d}.parquet"
        if plots is not None and plots.num_rows:
            frame = pl.from_arrow(plots).with_columns(pl.col("time").dt.date().alias("_day"))
            for (day, radar), piece in frame.partition_by(["_day", "radar"], as_dict=True).items():
                path = self.plots_dir / f"day={day.isoformat()}" / f"radar={radar}" / name
                write_table_atomic(piece.drop("_day").to_arrow().cast(schemas.PLOTS.schema), path)
        if rejects is not None and rejects.num_rows:
            write_table_atomic(schemas.check(rejects, schemas.REJECTS), self.rejects_dir / name)
        if service is not None and service.num_rows:
            write_table_atomic(schemas.check(service, schemas.SERVICE_MESSAGES), self.service_dir / name)

    def _ingested_parts(self, raw_file) -> list[Path]:
        pattern = f"part-{raw_file.sha256[:16]}-*.parquet"
        return sorted(self.plots_dir.glob(f"day=*/radar=*/{pattern}"))

    def _duckdb(self, memory_limit: str) -> duckdb.DuckDBPyConnection:
        """An in-memory DuckDB in UTC whose memory is bounded: beyond the limit it spills to _tmp/duckdb."""
        con = duckdb.connect(":memory:")
        spill = self.root / "_tmp" / "duckdb"
        spill.mkdir(parents=True, exist_ok=True)
        con.execute("SET TimeZone = 'UTC'")
        con.execute(f"SET memory_limit = '{memory_limit}'")
        con.execute(f"SET temp_directory = '{_sql_str(str(spill))}'")
        con.execute("SET enable_progress_bar = false")
        return con

    def _query(self, sql: str, **tables):
        """A short-lived DuckDB for a warehouse-internal query, memory bounded, spilling to _tmp."""
        con = self._duckdb("512MB")
        try:
            for name, table in tables.items():
                con.register(name, table)
            return con.execute(sql).fetchall()
        finally:
            con.close()

    def duplicates_of_ingested(self, raw_file, key: list[str], within_file: bool) -> list[tuple[int, int, str | None, str]]:
        """Plots of a not yet committed file equal on ``key`` to a committed plot, or (with
        ``within_file``) to an earlier plot of the same file: (plot_id, earlier plot_id, earlier
        source or None for this file, the part file holding it), cross-file ones first. Read
        from disk by DuckDB: bounded memory."""
        parts = self._ingested_parts(raw_file)
        if not parts:
            return []
        listed = ", ".join(f"'{_sql_str(str(p))}'" for p in parts)
        keys = ", ".join(key)
        found = []
        if within_file:  # keys seen more than once (rare, so cheap to look up again), then their plots
            new = f"read_parquet([{listed}], filename = true, hive_partitioning = false)"
            found = self._query(
                f"WITH again AS (SELECT {keys} FROM {new} GROUP BY ALL HAVING count(*) > 1) "
                f"SELECT plot_id, first_id, NULL, filename FROM (SELECT plot_id, filename, "
                f"min(plot_id) OVER (PARTITION BY {keys}) AS first_id FROM {new} SEMI JOIN again USING ({keys})) "
                f"WHERE plot_id <> first_id"
            )
        dirs = sorted({p.parent for p in parts})
        committed = [q for d in dirs for q in d.glob("*.parquet") if not q.name.startswith(f"part-{raw_file.sha256[:16]}-")]
        manifest = self.read_manifest()
        if committed and manifest.num_rows:
            old = ", ".join(f"'{_sql_str(str(q))}'" for q in committed)
            on = " AND ".join(f"p.{k} = n.{k}" for k in key)
            found += self._query(
                f"SELECT n.plot_id, min(p.plot_id), first(m.source ORDER BY p.plot_id), first(n.filename) "
                f"FROM read_parquet([{listed}], filename = true, hive_partitioning = false) n "
                f"JOIN read_parquet([{old}], hive_partitioning = false) p ON {on} "
                f"JOIN _manifest m ON m.source_sha256 = p.source_sha256 GROUP BY n.plot_id",
                _manifest=manifest.select(["source_sha256", "source"]),
            )
        return sorted(found, key=lambda row: (row[0], row[2] is None))

    def drop_ingested_plots(self, part_files: dict[str, set[int]]) -> None:
        """Remove plots (by id) from parts of a not yet committed file: {part file: plot ids}."""
        for name, ids in part_files.items():
            table = pq.read_table(name)
            kept = table.filter(pa.compute.invert(pa.compute.is_in(table.column("plot_id"), pa.array(sorted(ids), pa.int64()))))
            if kept.num_rows:
                write_table_atomic(kept, Path(name))
            else:
                Path(name).unlink()

    def remove_ingested(self, raw_file) -> None:
        """Remove every part of a not yet committed file (a killed run's leftovers, or to rewrite it)."""
        pattern = f"part-{raw_file.sha256[:16]}*.parquet"
        for path in [*self.plots_dir.glob(f"day=*/radar=*/{pattern}"), *self.rejects_dir.glob(pattern),
                     *self.service_dir.glob(pattern)]:
            path.unlink(missing_ok=True)

    def input_fingerprint(self) -> str:
        hashes = sorted(self.read_manifest().column("source_sha256").to_pylist())
        return hashlib.sha256("\n".join(hashes).encode()).hexdigest()

    def record_run(self, command: str, config_json: str, summary: dict) -> Path:
        """A JSON record of one run (command, configuration, what it did) under runs/."""
        now = utcnow()
        path = self.root / "runs" / f"{now.strftime('%Y%m%dT%H%M%S.%fZ')}-{command}-{os.getpid()}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        record = {"command": command, "at": now.isoformat(), "config": json.loads(config_json), "summary": summary}
        path.write_text(json.dumps(record, indent=1, default=str))
        return path

    # ---- stages ----------------------------------------------------------------
    def replace_stage(self, name: str, built: Path) -> None:
        """Swap a freshly built stage folder in place of the old one."""
        target = self.stage_dir(name)
        target.parent.mkdir(parents=True, exist_ok=True)
        old = target.with_name(f".{name}.old.{uuid.uuid4().hex}")
        if target.exists():
            os.replace(target, old)
        os.replace(built, target)
        shutil.rmtree(old, ignore_errors=True)

    def has_stage(self, name: str) -> bool:
        return self.stage_dir(name).exists()

    def write_stage_table(self, name: str, table: pa.Table, partition_by: str | None = None) -> None:
        """Write a whole stage table (one file, or one per value of ``partition_by``) and swap it in."""
        built = self.tmp_dir() / name
        built.mkdir(parents=True)
        table = schemas.check(table, schemas.TABLES[name])
        if partition_by is None:
            write_parquet(table, built / "part-0.parquet")
        else:
            frame = pl.from_arrow(table)
            for (value,), part in frame.partition_by(partition_by, as_dict=True, maintain_order=True).items():
                (built / f"{partition_by}={value}").mkdir()
                write_parquet(part.to_arrow().cast(table.schema), built / f"{partition_by}={value}" / "part-0.parquet")
        with self.lock(f"stage {name}"):
            self.replace_stage(name, built)
        shutil.rmtree(built.parent, ignore_errors=True)

    def stage_view(self, name: str) -> str:
        files = list(self.stage_dir(name).rglob("*.parquet")) if self.stage_dir(name).exists() else []
        if not files:
            return f"CREATE OR REPLACE VIEW {name} AS {_empty_select(schemas.TABLES[name])}"
        glob = _sql_str(str(self.stage_dir(name) / "**" / "*.parquet"))
        cols = ", ".join(schemas.TABLES[name].names)
        return f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM read_parquet('{glob}', hive_partitioning = false)"

    def run_stages(self, stages, config, progress=None, window=None) -> dict[str, dict]:
        """Run the SQL stages in order; each output replaces its table whole. Returns rows and seconds.

        ``window`` (start, end) restricts the stages to the plots of that time span.
        """
        stats = {}
        with self.lock("stages"):
            con = self.connect()
            try:
                if window is not None:
                    con.execute("ALTER VIEW plots RENAME TO all_plots")
                    con.execute(
                        f"CREATE VIEW plots AS SELECT * FROM all_plots WHERE time >= '{window[0].isoformat()}' "
                        f"AND time < '{window[1].isoformat()}'"
                    )
                for stage in stages:
                    if progress:
                        progress(stage.name)
                    start = time.perf_counter()
                    for key, value in stage.parameters(config).items():
                        con.execute(f"SET VARIABLE {key} = {value!r}")
                    built = self.tmp_dir() / stage.name
                    options = "FORMAT parquet"
                    if stage.partition_by:
                        options += f", PARTITION_BY ({stage.partition_by}), WRITE_PARTITION_COLUMNS true"
                        built.mkdir(parents=True)
                        target = _sql_str(str(built))
                    else:
                        built.mkdir(parents=True)
                        target = _sql_str(str(built / "part-0.parquet"))
                    query = stage.sql().strip().rstrip(";")
                    con.execute(f"COPY ({query}) TO '{target}' ({options})")
                    checkpoint(f"stage-{stage.name}-before-swap")
                    self.replace_stage(stage.name, built)
                    shutil.rmtree(built.parent, ignore_errors=True)
                    con.execute(self.stage_view(stage.name))
                    rows = con.execute(f"SELECT count(*) FROM {stage.name}").fetchone()[0]
                    stats[stage.name] = {"rows": rows, "seconds": time.perf_counter() - start}
            finally:
                con.close()
        return stats

    # ---- corrected plots ---------------------------------------------------
    def corrected_path(self, version: int) -> Path:
        return self.root / "corrected" / f"version={version}"

    def write_corrected_part(self, staging: Path, name: str, table: pa.Table) -> None:
        write_table_atomic(table, staging / "corrected" / f"part-{name}.parquet")

    def swap_corrected(self, version: int, staging: Path) -> Path:
        """Make a version's corrected plots (written part by part under ``staging``) visible whole:
        a rename of the folder; an earlier correction of the version is replaced (it is the same)."""
        target = self.corrected_path(version)
        target.parent.mkdir(parents=True, exist_ok=True)
        built = staging / "corrected"
        built.mkdir(parents=True, exist_ok=True)
        if target.exists():
            old = staging / "replaced"
            os.replace(target, old)
        os.replace(built, target)
        return target

    # ---- versions ----------------------------------------------------------
    def read_catalog(self) -> pa.Table:
        if not self.catalog_path.exists():
            return schemas.VERSIONS.schema.empty_table()
        return read_snapshot(self.catalog_path)

    def publish(self, radar_bias: pa.Table, bias_field: pa.Table, version_row: dict) -> int:
        """Publish a new immutable version; returns its number. All or nothing."""
        staging = self.tmp_dir()
        try:
            with self.lock("publish"):
                catalog = self.read_catalog()
                listed = catalog.column("version").to_pylist()
                on_disk = [
                    int(p.name.split("=", 1)[1])
                    for t in ("radar_bias", "bias_field")
                    for p in (self.root / "bias" / t).glob("version=*")
                ]
                version = max(listed + on_disk + [0]) + 1
                for name, table, spec in (
                    ("radar_bias", radar_bias, schemas.RADAR_BIAS),
                    ("bias_field", bias_field, schemas.BIAS_FIELD),
                ):
                    table = table.set_column(
                        table.column_names.index("version"), "version", pa.array([version] * table.num_rows, pa.int64())
                    )
                    part = staging / name / "part-0.parquet"
                    part.parent.mkdir(parents=True)
                    write_parquet(schemas.check(table, spec), part)
                for name in ("radar_bias", "bias_field"):
                    target = self.version_dir(name, version)
                    target.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(staging / name, target)
                    checkpoint("publish-before-catalog")
                row = {**version_row, "version": version, "created_at": utcnow()}
                new_catalog = pa.concat_tables([catalog, pa.Table.from_pylist([row], schema=schemas.VERSIONS.schema)])
                write_table_atomic(new_catalog, self.catalog_path)
                return version
        finally:
            shutil.rmtree(staging, ignore_errors=True)

    # ---- DuckDB ------------------------------------------------------------
    def connect(self, read_only_sql: bool = False) -> duckdb.DuckDBPyConnection:
        """An in-memory DuckDB with the contract's views over the warehouse files."""
        con = self._duckdb(self.memory_limit)
        # the time alignment's ASOF joins: always the ASOF operator; the nested-loop rewrite that
        # DuckDB picks when it expects a small left side costs O(n m) when the estimate is wrong
        con.execute("SET asof_loop_join_threshold = 0")
        # the manifest and the catalog are read once, as snapshots: every view of this connection
        # sees the same files and versions, whatever an ingest or a publish does meanwhile
        manifest, catalog = self.read_manifest(), self.read_catalog()
        con.register("_manifest_snapshot", manifest)
        con.register("_catalog_snapshot", catalog)
        for statement in self.view_statements(catalog.column("version").to_pylist()):
            con.execute(statement)
        if read_only_sql:
            con.execute(f"SET allowed_directories = ['{_sql_str(str(self.root))}/']")
            con.execute("SET enable_external_access = false")
            con.execute("SET lock_configuration = true")
        return con

    def view_statements(self, listed_versions: list[int]) -> list[str]:
        """The views, over the snapshots _manifest_snapshot and _catalog_snapshot registered by connect()."""
        out = []

        empty = _empty_select
        plots_files = list(self.plots_dir.glob("day=*/radar=*/*.parquet")) if self.plots_dir.exists() else []
        if plots_files and self.manifest_path.exists():
            glob = _sql_str(str(self.plots_dir / "*" / "*" / "*.parquet"))
            cols = ", ".join(f"p.{n}" for n in schemas.PLOTS.names)
            out.append(
                f"CREATE VIEW plots AS SELECT {cols} FROM read_parquet('{glob}', hive_partitioning = false) p "
                "WHERE p.source_sha256 IN (SELECT source_sha256 FROM _manifest_snapshot)"
            )
        else:
            out.append(f"CREATE VIEW plots AS {empty(schemas.PLOTS)}")
        for spec, folder in ((schemas.REJECTS, self.rejects_dir), (schemas.SERVICE_MESSAGES, self.service_dir)):
            if any(folder.glob("*.parquet")) and self.manifest_path.exists():
                glob = _sql_str(str(folder / "*.parquet"))
                out.append(
                    f"CREATE VIEW {spec.name} AS SELECT * FROM read_parquet('{glob}') r "
                    "WHERE r.source_sha256 IN (SELECT source_sha256 FROM _manifest_snapshot)"
                )
            else:
                out.append(f"CREATE VIEW {spec.name} AS {empty(spec)}")
        # --- adsb_reports (ASTERIX CAT021, written by pipeline.ingest into <root>/adsb/) ---
        adsb = self.root / "adsb"
        if any(adsb.glob("*.parquet")) and self.manifest_path.exists():
            out.append(f"CREATE VIEW adsb_reports AS SELECT * FROM read_parquet('{_sql_str(str(adsb / '*.parquet'))}') r "
                       "WHERE r.source_sha256 IN (SELECT source_sha256 FROM _manifest_snapshot)")
        else:
            out.append(f"CREATE VIEW adsb_reports AS {empty(schemas.ADSB_REPORTS)}")
        # --- end adsb_reports ---
        out.append("CREATE VIEW manifest AS SELECT * FROM _manifest_snapshot")
        out.append(
            f"CREATE VIEW sites AS SELECT * FROM read_parquet('{_sql_str(str(self.sites_path))}')"
            if self.sites_path.exists()
            else f"CREATE VIEW sites AS {empty(schemas.SITES)}"
        )
        for name in STAGE_TABLES:
            out.append(self.stage_view(name))
        corrected = sorted(self.root.glob("corrected/version=*/part-*.parquet"))
        if corrected:
            files = ", ".join(f"'{_sql_str(str(p))}'" for p in corrected)
            out.append(f"CREATE VIEW corrected_plots AS SELECT * FROM read_parquet([{files}], hive_partitioning = false)")
        else:
            out.append("CREATE VIEW corrected_plots AS SELECT NULL::BIGINT AS version, NULL::BIGINT AS plot_id WHERE false")
        listed = listed_versions
        out.append("CREATE VIEW versions AS SELECT * FROM _catalog_snapshot")
        if listed:
            for name in ("radar_bias", "bias_field"):
                files = ", ".join(
                    f"'{_sql_str(str(self.version_dir(name, v) / 'part-0.parquet'))}'" for v in sorted(listed)
                )
                cols = ", ".join(n for n in schemas.TABLES[name].names)
                out.append(f"CREATE VIEW {name} AS SELECT {cols} FROM read_parquet([{files}], hive_partitioning = false)")
        else:
            for name in ("radar_bias", "bias_field"):
                out.append(f"CREATE VIEW {name} AS {empty(schemas.TABLES[name])}")
        for name in ("radar_bias", "bias_field"):
            out.append(
                f"CREATE VIEW {name}_latest AS SELECT t.* FROM {name} t JOIN "
                f"(SELECT algorithm, max(version) AS version FROM versions GROUP BY algorithm) v USING (algorithm, version)"
            )
        return out


STAGE_TABLES = (
    "tracks", "grid", "encounters", "encounter_plots", "epochs", "segments", "segment_plots", "tuples", "cell_sets",
    "segment_pairs", "cross_track_sets",
)


def _empty_select(spec: schemas.Table) -> str:
    cols = ", ".join(f"NULL::{_duck_type(kind)} AS {name}" for name, kind, _ in spec.columns)
    return f"SELECT {cols} WHERE false"


def _sql_str(text: str) -> str:
    return text.replace("'", "''")


def _duck_type(kind: pa.DataType) -> str:
    if pa.types.is_timestamp(kind):
        return "TIMESTAMPTZ"
    if pa.types.is_list(kind):
        return _duck_type(kind.value_type) + "[]"
    return {
        pa.int64(): "BIGINT",
        pa.float64(): "DOUBLE",
        pa.string(): "VARCHAR",
        pa.bool_(): "BOOLEAN",
    }[kind]
