"""What ingest writes: the network frame, the sites, the plot parts and the manifest that commits them.

Visibility: a plot, reject or service-message part is visible only when its source hash
is in the manifest, and the manifest is replaced whole; so a file is ingested all or
nothing, and a killed ingest leaves only invisible parts, which ``remove_ingested``
clears before the file is ingested again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.compute  # noqa: F401  (pa.compute)
import pyarrow.parquet as pq

from pipeline import schemas
from pipeline.geometry import Frame
from pipeline.sites import Site
from pipeline.warehouse.layout import WarehouseError, read_snapshot, sql_str, utcnow, write_table_atomic


class Manifest:
    """The network frame, sites, manifest and ingest parts of a warehouse (a mixin of ``Warehouse``)."""

    # ---- network frame and sites ---------------------------------------------
    def network_frame(self) -> Frame:
        """The network reference point stored by the first ingest."""
        if not self.network_path.exists():
            raise WarehouseError(f"warehouse {self.root} has no network frame yet: ingest plots first")
        data = json.loads(self.network_path.read_text())
        return Frame(data["lat_deg"], data["lon_deg"], 0.0)

    def set_network_frame(self, frame: Frame, radars: list[str] | None = None, replace: bool = False) -> Frame:
        """Store the network reference point once (``radars``: the sites it is the mean of); later
        calls return the stored one, unless ``replace`` (those sites' records were corrected)."""
        path = self.network_path
        if path.exists() and not replace:
            return self.network_frame()
        record = {"lat_deg": frame.lat_deg, "lon_deg": frame.lon_deg}
        if radars is not None:
            record["radars"] = list(radars)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record))
        os.replace(tmp, path)
        return frame

    def network_radars(self) -> list[str] | None:
        """The radars whose sites' mean is the network reference point; None when it was fixed
        otherwise (``grid.origin_*``, or a warehouse from before the record)."""
        if not self.network_path.exists():
            return None
        return json.loads(self.network_path.read_text()).get("radars")

    def read_sites(self) -> list[Site]:
        """The site record in force (the newest) for every radar."""
        if not self.sites_path.exists():
            return []
        newest: dict[str, dict] = {}
        for row in read_snapshot(self.sites_path).to_pylist():
            if row["radar"] not in newest or row["recorded_at"] >= newest[row["radar"]]["recorded_at"]:
                newest[row["radar"]] = row
        return [
            Site(radar, r["lat_deg"], r["lon_deg"], r["alt_m"], r["rotation_s"], r["sigma_range_m"],
                 r["sigma_azimuth_deg"], r["sac"], r["sic"],
                 altitude_reference=r.get("altitude_reference") or "pressure")  # records before the key: pressure
            for radar, r in sorted(newest.items())
        ]

    def record_sites(self, sites: list[Site]) -> list[str]:
        """Append a record for each new or changed site; returns the ids that changed."""
        rows = read_snapshot(self.sites_path).to_pylist() if self.sites_path.exists() else []
        in_force = {s.id: s for s in self.read_sites()}
        now = utcnow()
        changed = []
        for site in sites:
            values = site.to_dict()
            values.pop("name", None)
            old = in_force.get(site.id)
            if old is not None and old == Site(**{**values, "name": None}):
                continue
            changed.append(site.id)
            rows.append(
                {
                    "radar": site.id, "lat_deg": site.lat_deg, "lon_deg": site.lon_deg, "alt_m": site.alt_m,
                    "rotation_s": site.rotation_s, "sigma_range_m": site.sigma_range_m,
                    "sigma_azimuth_deg": site.sigma_azimuth_deg, "sac": site.sac, "sic": site.sic,
                    "altitude_reference": site.altitude_reference, "recorded_at": now,
                    "site_sha256": hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest(),
                }
            )
        if changed:
            write_table_atomic(pa.Table.from_pylist(rows, schema=schemas.SITES.schema), self.sites_path)
        return changed

    # ---- manifest ------------------------------------------------------------
    def read_manifest(self) -> pa.Table:
        """The manifest as a snapshot (an empty table before the first ingest)."""
        if not self.manifest_path.exists():
            return schemas.MANIFEST.schema.empty_table()
        return read_snapshot(self.manifest_path)

    def commit_files(self, entries: list[dict]) -> None:
        """Append ingested files to the manifest: from now on their plots are visible."""
        table = pa.concat_tables(
            [self.read_manifest(), pa.Table.from_pylist(entries, schema=schemas.MANIFEST.schema)]
        )
        write_table_atomic(table, self.manifest_path)

    def input_fingerprint(self) -> str:
        """A hash of the content hashes of every ingested file: what the warehouse holds."""
        hashes = sorted(self.read_manifest().column("source_sha256").to_pylist())
        return hashlib.sha256("\n".join(hashes).encode()).hexdigest()

    # ---- ingest parts ----------------------------------------------------------
    def write_ingested(
        self, raw_file, plots: pa.Table | None, rejects: pa.Table | None, service: pa.Table | None = None, part: int = 0,
        adsb: pa.Table | None = None,
    ) -> None:
        """Write one batch of an input file: its plots (by day and radar), rejects, service
        messages and ADS-B reports, invisible until the file is committed. File names carry the source hash and
        the batch number; ``remove_ingested`` clears a killed run's leftovers before a re-run."""
        name = f"part-{raw_file.sha256[:16]}-{part:05d}.parquet"
        if plots is not None and plots.num_rows:
            for (day, radar), piece in _by_day_and_radar(plots):
                path = self.plots_dir / f"day={day.isoformat()}" / f"radar={radar}" / name
                write_table_atomic(piece, path)
        if rejects is not None and rejects.num_rows:
            write_table_atomic(schemas.check(rejects, schemas.REJECTS), self.rejects_dir / name)
        if service is not None and service.num_rows:
            write_table_atomic(schemas.check(service, schemas.SERVICE_MESSAGES), self.service_dir / name)
        if adsb is not None and adsb.num_rows:
            write_table_atomic(schemas.check(adsb, schemas.ADSB_REPORTS), self.adsb_dir / name)

    def plot_parts(self, radar: str) -> list[Path]:
        """Every plot part file of a radar, committed or not."""
        return sorted(self.plots_dir.glob(f"day=*/radar={radar}/*.parquet"))

    def read_plot_part(self, path: Path) -> pa.Table:
        """One plot part file."""
        return read_snapshot(path)

    def rewrite_plot_part(self, path: Path, table: pa.Table) -> None:
        """Replace one plot part file whole (positions derived again): readers see it old or new."""
        write_table_atomic(schemas.check(table, schemas.PLOTS), path)

    def ingested_plot_ids(self, raw_file) -> list[int]:
        """The plot ids in the not yet committed parts of ``raw_file``."""
        return sorted(i for p in self._ingested_parts(raw_file) for i in pq.read_table(p, columns=["plot_id"]).column(0).to_pylist())

    def write_resolved(self, raw_file, table: pa.Table) -> None:
        """Record rejects taken in by ``raw_file`` (a re-ingest), invisible until it is committed."""
        if table.num_rows:
            write_table_atomic(schemas.check(table, schemas.RESOLVED), self.resolved_dir / f"part-{raw_file.sha256[:16]}-00000.parquet")

    def resolvable_rejects(self, hashes: list[str], known_radars: set[str], known_codes: set[tuple[int, int]]) -> dict[str, set[str]]:
        """Of the committed files ``hashes``, the rejects not yet resolved whose only reason is a
        radar the sites file did not know and now knows: {source_sha256: {location}}."""
        if not hashes or not any(self.rejects_dir.glob("*.parquet")):
            return {}
        from pipeline.warehouse.views import RADAR_REASON, CODE_REASON  # one place for the two reasons' forms
        with self.connection() as con:
            rows = con.execute(
                "SELECT source_sha256, location, regexp_extract(reason, ?, 1), regexp_extract(reason, ?, 1), "
                "regexp_extract(reason, ?, 2) FROM rejects WHERE resolved IS NULL AND source_sha256 IN (SELECT unnest(?)) "
                "AND (regexp_full_match(reason, ?) OR regexp_full_match(reason, ?))",
                [RADAR_REASON, CODE_REASON, CODE_REASON, hashes, RADAR_REASON, CODE_REASON],
            ).fetchall()
        found: dict[str, set[str]] = {}
        for sha, location, radar, sac, sic in rows:
            if (radar and radar in known_radars) or (sac and (int(sac), int(sic)) in known_codes):
                found.setdefault(sha, set()).add(location)
        return found

    def _ingested_parts(self, raw_file) -> list[Path]:
        pattern = f"part-{raw_file.sha256[:16]}-*.parquet"
        return sorted(self.plots_dir.glob(f"day=*/radar=*/{pattern}"))

    def _query(self, sql: str, **tables) -> list[tuple]:
        """A short-lived DuckDB for a warehouse-internal query, memory bounded, spilling to _tmp."""
        with contextlib.closing(self._duckdb("512MB")) as con:
            for name, table in tables.items():
                con.register(name, table)
            return con.execute(sql).fetchall()

    def duplicates_of_ingested(self, raw_file, key: list[str], within_file: bool) -> list[tuple[int, int, str | None, str]]:
        """Plots of a not yet committed file equal on ``key`` to a committed plot, or (with
        ``within_file``) to an earlier plot of the same file: (plot_id, earlier plot_id, earlier
        source or None for this file, the part file holding it), cross-file ones first. Read
        from disk by DuckDB: bounded memory."""
        parts = self._ingested_parts(raw_file)
        if not parts:
            return []
        # equal keys have equal times, so only parts whose time ranges meet can share a plot
        spans = {p: _time_span(p) for p in parts}
        by_dir: dict[Path, list[Path]] = {}
        for p in parts:
            by_dir.setdefault(p.parent, []).append(p)
        found = []
        if within_file:
            meeting = [p for d in by_dir.values() if _any_overlap([spans[p] for p in d]) for p in d]
            if meeting:
                found += self._duplicates_within(_read_parts(meeting, filename=True), ", ".join(key))
        manifest = self.read_manifest()
        old, new = [], []
        if manifest.num_rows:
            for d, mine in by_dir.items():
                theirs = [(q, _time_span(q)) for q in d.glob("*.parquet") if not q.name.startswith(f"part-{raw_file.sha256[:16]}-")]
                hits = {q for q, span in theirs if any(_overlap(span, spans[p]) for p in mine)}
                if hits:
                    old += sorted(hits)
                    new += [p for p in mine if any(_overlap(spans[p], span) for q, span in theirs if q in hits)]
        if old:
            on = " AND ".join(f"p.{k} = n.{k}" for k in key)
            found += self._query(
                f"SELECT n.plot_id, min(p.plot_id), first(m.source ORDER BY p.plot_id), first(n.filename) "
                f"FROM {_read_parts(new, filename=True)} n "
                f"JOIN {_read_parts(old)} p ON {on} "
                f"JOIN _manifest m ON m.source_sha256 = p.source_sha256 GROUP BY n.plot_id",
                _manifest=manifest.select(["source_sha256", "source"]),
            )
        return sorted(found, key=lambda row: (row[0], row[2] is None))

    def _duplicates_within(self, new: str, keys: str) -> list[tuple]:
        """Plots of ``new`` (a read_parquet expression) equal on ``keys`` to an earlier plot of it:
        the keys seen more than once (rare, so cheap to look up again), then their plots."""
        return self._query(
            f"WITH again AS (SELECT {keys} FROM {new} GROUP BY ALL HAVING count(*) > 1) "
            f"SELECT plot_id, first_id, NULL, filename FROM (SELECT plot_id, filename, "
            f"min(plot_id) OVER (PARTITION BY {keys}) AS first_id FROM {new} SEMI JOIN again USING ({keys})) "
            f"WHERE plot_id <> first_id"
        )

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
                     *self.resolved_dir.glob(pattern),
                     *self.service_dir.glob(pattern), *self.adsb_dir.glob(pattern)]:
            path.unlink(missing_ok=True)


def _by_day_and_radar(plots: pa.Table) -> list[tuple[tuple, pa.Table]]:
    """Plots split by (UTC day, radar), each piece in the PLOTS schema and in the rows' order; a
    batch of one radar and one day (the common case) is passed on whole, without a copy."""
    frame = pl.from_arrow(plots.select(["time", "radar"]))
    ends = frame.select(pl.col("time").min().dt.date().alias("a"), pl.col("time").max().dt.date().alias("b"),
                        pl.col("radar").n_unique().alias("n"), pl.col("radar").first().alias("r"))
    first_day, last_day, n_radars, radar = ends.row(0)
    if first_day == last_day and n_radars == 1:
        return [((first_day, radar), plots.cast(schemas.PLOTS.schema))]
    frame = pl.from_arrow(plots).with_columns(pl.col("time").dt.date().alias("_day"))
    return [(key, piece.drop("_day").to_arrow().cast(schemas.PLOTS.schema))
            for key, piece in frame.partition_by(["_day", "radar"], as_dict=True).items()]


def _read_parts(paths: list[Path], filename: bool = False) -> str:
    """A DuckDB read_parquet expression over part files (with their names when ``filename``)."""
    files = ", ".join(f"'{sql_str(str(p))}'" for p in paths)
    return f"read_parquet([{files}], {'filename = true, ' if filename else ''}hive_partitioning = false)"


def _time_span(path: Path) -> tuple[int, int] | None:
    """(first, last) plot time of a part file, raw microseconds, from its footer's statistics
    (no data read); None when they are missing (then it meets every other part)."""
    meta = pq.read_metadata(path)
    column = meta.schema.names.index("time")
    lo = hi = None
    for i in range(meta.num_row_groups):
        stats = meta.row_group(i).column(column).statistics
        if stats is None or not stats.has_min_max:
            return None
        lo = stats.min_raw if lo is None else min(lo, stats.min_raw)
        hi = stats.max_raw if hi is None else max(hi, stats.max_raw)
    return None if lo is None else (lo, hi)


def _overlap(a: tuple[int, int] | None, b: tuple[int, int] | None) -> bool:
    """Whether two time spans share an instant (an unknown span meets everything)."""
    return a is None or b is None or (a[0] <= b[1] and b[0] <= a[1])


def _any_overlap(spans: list) -> bool:
    """Whether any two of the spans share an instant."""
    if any(s is None for s in spans):
        return len(spans) > 1
    ordered = sorted(spans)
    return any(b[0] <= a[1] for a, b in zip(ordered, ordered[1:]))
