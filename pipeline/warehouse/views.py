"""The DuckDB views over the warehouse files, and the one way to open a connection with them.

``connection()`` (a context manager) and ``query()`` (one read, as a polars frame) are
what callers use; ``connect()`` returns an open connection that the caller closes.
Every connection is in-memory, in UTC, memory bounded (spilling to ``_tmp/duckdb``),
and reads the manifest and the catalog once, as snapshots: all its views see the same
files and versions whatever an ingest or a publish does meanwhile.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import duckdb
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import schemas
from pipeline.grid import SQL_MACROS
from pipeline.warehouse.layout import close_duckdb, sql_str


# the reasons of rows rejected for a radar the sites file did not know (ingest, formats.asterix_input),
# as regular expressions: a later ingest takes such rows in once the radar is known
RADAR_REASON = r"unknown radar '([A-Za-z0-9][A-Za-z0-9_-]*)'"
CODE_REASON = r"SAC/SIC (\d+)/(\d+) matches no site in the sites file"


def stage_names() -> list[str]:
    """Every stage table, SQL stages and the estimators' own, as ``pipeline.schemas`` names them."""
    return [t.name for t in schemas.TABLES.values() if t.stage]


class Views:
    """DuckDB connections with the contract's views (a mixin of ``Warehouse``)."""

    memory_limit: str

    @contextlib.contextmanager
    def connection(self, read_only_sql: bool = False) -> Iterator[duckdb.DuckDBPyConnection]:
        """``with warehouse.connection() as con:`` a DuckDB with every view defined, closed on exit.

        Parameters
        ----------
        read_only_sql
            Lock the connection for user SQL (``radar-bias sql``): no file access outside the
            warehouse, no change of configuration.
        """
        con = self.connect(read_only_sql)
        try:
            yield con
        finally:
            close_duckdb(con)

    def query(self, sql: str, params: list | dict | None = None) -> pl.DataFrame:
        """One read over the views: the result of ``sql`` (with ``?`` or ``$name`` parameters) as a frame."""
        with self.connection() as con:
            return con.sql(sql, params=params).pl()

    def connect(self, read_only_sql: bool = False) -> duckdb.DuckDBPyConnection:
        """An open in-memory DuckDB with the views; the caller closes it (prefer ``connection()``)."""
        con = self._duckdb(self.memory_limit)
        # the time alignment's ASOF joins: always the ASOF operator; the nested-loop rewrite that
        # DuckDB picks when it expects a small left side costs O(n m) when the estimate is wrong
        con.execute("SET asof_loop_join_threshold = 0")
        for macro in SQL_MACROS:  # the grid's cell ids (pipeline/grid.py), for the stages' SQL
            con.execute(macro)
        manifest, catalog = self.read_manifest(), self.read_catalog()
        con.register("_manifest_snapshot", manifest)
        con.register("_catalog_snapshot", catalog)
        for statement in self.view_statements(catalog.column("version").to_pylist()):
            con.execute(statement)
        if read_only_sql:
            con.execute(f"SET allowed_directories = ['{sql_str(str(self.root))}/']")
            con.execute("SET enable_external_access = false")
            con.execute("SET lock_configuration = true")
        return con

    def view_statements(self, listed_versions: list[int]) -> list[str]:
        """The views, over the snapshots _manifest_snapshot and _catalog_snapshot registered by connect()."""
        generation = self.stage_generation()  # read once: every stage view of one generation
        return [
            *self._ingest_views(),
            *(self.stage_view(name, generation) for name in stage_names()),
            self._corrected_view(),
            *self._version_views(listed_versions),
        ]

    def stage_view(self, name: str, generation: str | None = None) -> str:
        """The view of stage table ``name`` (of ``generation``, default the one in force): its
        files as built, or an empty table of its schema."""
        spec = schemas.TABLES[name]
        folder = self.stage_dir(name, generation)
        files = list(folder.rglob("*.parquet")) if folder.exists() else []
        if not files:
            return f"CREATE OR REPLACE VIEW {name} AS {empty_select(spec)}"
        glob = sql_str(str(folder / "**" / "*.parquet"))
        # a stage built before a column was added has none: NULL in it until the stage is built again
        built = set(pq.read_schema(files[0]).names)
        cols = ", ".join(n if n in built else f"NULL::{_duck_type(k)} AS {n}" for n, k, _ in spec.columns)
        return f"CREATE OR REPLACE VIEW {name} AS SELECT {cols} FROM read_parquet('{glob}', hive_partitioning = false)"

    def _ingest_views(self) -> list[str]:
        """plots, rejects, service_messages, adsb_reports (committed files only), manifest and sites."""
        out = []
        plots_files = list(self.plots_dir.glob("day=*/radar=*/*.parquet")) if self.plots_dir.exists() else []
        if plots_files and self.manifest_path.exists():
            glob = sql_str(str(self.plots_dir / "*" / "*" / "*.parquet"))
            cols = ", ".join(f"p.{n}" for n in schemas.PLOTS.names)
            out.append(
                f"CREATE VIEW plots AS SELECT {cols} FROM read_parquet('{glob}', hive_partitioning = false) p "
                "WHERE p.source_sha256 IN (SELECT source_sha256 FROM _manifest_snapshot)"
            )
        else:
            out.append(f"CREATE VIEW plots AS {empty_select(schemas.PLOTS)}")
        out.append(self._resolved_view())
        out.append(self._rejects_view())
        for spec, folder in ((schemas.SERVICE_MESSAGES, self.service_dir), (schemas.ADSB_REPORTS, self.adsb_dir)):
            if any(folder.glob("*.parquet")) and self.manifest_path.exists():
                glob = sql_str(str(folder / "*.parquet"))
                out.append(
                    f"CREATE VIEW {spec.name} AS SELECT * FROM read_parquet('{glob}') r "
                    "WHERE r.source_sha256 IN (SELECT source_sha256 FROM _manifest_snapshot)"
                )
            else:
                out.append(f"CREATE VIEW {spec.name} AS {empty_select(spec)}")
        out.append("CREATE VIEW manifest AS SELECT * FROM _manifest_snapshot")
        out.append(
            f"CREATE VIEW sites AS SELECT * FROM read_parquet('{sql_str(str(self.sites_path))}')"
            if self.sites_path.exists()
            else f"CREATE VIEW sites AS {empty_select(schemas.SITES)}"
        )
        return out

    def _resolved_view(self) -> str:
        """resolved: rejects taken in by a later, committed ingest."""
        if any(self.resolved_dir.glob("*.parquet")):
            glob = sql_str(str(self.resolved_dir / "*.parquet"))
            return (f"CREATE VIEW resolved AS SELECT * FROM read_parquet('{glob}') "
                    "WHERE resolved_by IN (SELECT source_sha256 FROM _manifest_snapshot)")
        return f"CREATE VIEW resolved AS {empty_select(schemas.RESOLVED)}"

    def _rejects_view(self) -> str:
        """rejects of committed files, with ``resolved`` (NULL, or how a later ingest took the row in)."""
        if any(self.rejects_dir.glob("*.parquet")) and self.manifest_path.exists():
            glob = sql_str(str(self.rejects_dir / "*.parquet"))
            cols = ", ".join(f"r.{n}" for n in schemas.REJECTS.names)
            return (f"CREATE VIEW rejects AS SELECT {cols}, v.resolution AS resolved FROM read_parquet('{glob}') r "
                    "LEFT JOIN resolved v ON v.source_sha256 = r.source_sha256 AND v.location = r.location "
                    "WHERE r.source_sha256 IN (SELECT source_sha256 FROM _manifest_snapshot)")
        return f"CREATE VIEW rejects AS SELECT *, NULL::VARCHAR AS resolved FROM ({empty_select(schemas.REJECTS)})"

    def _corrected_view(self) -> str:
        """corrected_plots: every corrected version."""
        corrected = sorted(self.root.glob("corrected/version=*/part-*.parquet"))
        if not corrected:
            return "CREATE VIEW corrected_plots AS SELECT NULL::BIGINT AS version, NULL::BIGINT AS plot_id WHERE false"
        files = ", ".join(f"'{sql_str(str(p))}'" for p in corrected)
        return f"CREATE VIEW corrected_plots AS SELECT * FROM read_parquet([{files}], hive_partitioning = false)"

    def _version_views(self, listed: list[int]) -> list[str]:
        """versions, radar_bias, bias_field, height_offsets and radar_bias_blocks (the listed versions only; a version
        published before a table existed has no file of it), their *_latest views, and
        height_offsets_by_cell_hour."""
        out = ["CREATE VIEW versions AS SELECT * FROM _catalog_snapshot"]
        names = ("radar_bias", "bias_field", "height_offsets", "radar_bias_blocks")
        for name in names:
            spec = schemas.TABLES[name]
            paths = [self.version_dir(name, v) / "part-0.parquet" for v in sorted(listed)]
            paths = [p for p in paths if p.exists()]
            if paths:
                files = ", ".join(f"'{sql_str(str(p))}'" for p in paths)
                out.append(
                    f"CREATE VIEW {name} AS SELECT {', '.join(spec.names)} FROM read_parquet([{files}], hive_partitioning = false)"
                )
            else:
                out.append(f"CREATE VIEW {name} AS {empty_select(spec)}")
        for name in names:
            out.append(
                f"CREATE VIEW {name}_latest AS SELECT t.* FROM {name} t JOIN "
                f"(SELECT algorithm, max(version) AS version FROM versions GROUP BY algorithm) v USING (algorithm, version)"
            )
        out.append(
            "CREATE VIEW height_offsets_by_cell_hour AS SELECT version, algorithm, cell, "
            "date_trunc('hour', time_from) AS hour, avg(offset_m) AS mean_offset_m, "
            "stddev_samp(offset_m) AS spread_m, count(*) AS n_encounters, sum(n_plots)::BIGINT AS n_plots "
            "FROM height_offsets GROUP BY ALL"
        )
        out.append(bias_history_view())
        out.append(self._changes_view(listed))
        return out

    def _changes_view(self, listed: list[int]) -> str:
        """bias_changes: the changes found by the listed versions (one file each, written after the
        version's publish; a version without a file found none or was published before the alarm)."""
        paths = [p for p in (self.changes_path(v) for v in sorted(listed)) if p.exists()]
        spec = schemas.BIAS_CHANGES
        if not paths:
            return f"CREATE VIEW bias_changes AS {empty_select(spec)}"
        files = ", ".join(f"'{sql_str(str(p))}'" for p in paths)
        return f"CREATE VIEW bias_changes AS SELECT {', '.join(spec.names)} FROM read_parquet([{files}], hive_partitioning = false)"


TERM_UNITS = {"range": "m", "gain": "ppm", "azimuth": "deg", "time": "s"}


def bias_history_view() -> str:
    """bias_history: radar_bias unpivoted to one row per radar, term and version, with the window."""
    from pipeline.estimators.base import TERM_COLUMNS

    parts = [
        f"SELECT rb.version, rb.algorithm, v.variant, rb.radar, '{term}' AS term, '{TERM_UNITS.get(term, '')}' AS unit, "
        f"v.time_from, v.time_to, v.created_at, rb.{col} AS estimate, rb.{sd_col} AS sd, rb.n_plots "
        f"FROM radar_bias rb JOIN versions v USING (version) WHERE rb.{col} IS NOT NULL"
        for term, (col, sd_col) in TERM_COLUMNS.items()
    ]
    return "CREATE VIEW bias_history AS " + " UNION ALL ".join(parts)


def empty_select(spec: schemas.Table) -> str:
    """A SELECT of no rows with the columns and types of ``spec``."""
    cols = ", ".join(f"NULL::{_duck_type(kind)} AS {name}" for name, kind, _ in spec.columns)
    return f"SELECT {cols} WHERE false"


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
