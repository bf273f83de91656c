"""Ingest: raw plot logs -> validated, placed plots in the warehouse; every row accounted for.

``validate`` and ``place`` are pure (frames in, frames out); ``ingest`` is the edge
that reads the files and hands the results to the warehouse.
"""

from __future__ import annotations

import logging
import math
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta, timezone
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline import geometry, schemas
from pipeline.formats import rawlogs
from pipeline.config import Config, IngestConfig
from pipeline.faults import checkpoint
from pipeline.sites import Site
from pipeline.warehouse import Warehouse, utcnow

log = logging.getLogger(__name__)

REQUIRED = ("radar", "time", "range_m", "azimuth_deg")
OPTIONAL = ("altitude_ft", "address", "mode3a", "track_number", "report_type", "sensor", *schemas.PLOT_FLAGS)
# a CSV's `sensor` column, kept as the I048/020 TYP it stands for (report_type)
SENSOR_REPORT_TYPES = {"psr": "PSR", "ssr": "SSR", "combined": "SSR+PSR"}
MODE3A_CODES = ("validated", "extracted", "any")
_BOOL_TEXT = {"1": True, "0": False, "true": True, "false": False}


@dataclass
class FileResult:
    """What ingest did with one file: status, counts, batches, service messages and notes."""
    source: str
    status: str  # "ingested", "already ingested", "unreadable"
    n_read: int = 0
    n_accepted: int = 0
    n_rejected: int = 0
    message: str = ""
    n_service: int = 0  # of n_accepted: ASTERIX CAT034 service messages
    n_adsb: int = 0  # of n_accepted: ASTERIX CAT021 ADS-B reports
    notes: list = field(default_factory=list)  # advisories (CAT034 site facts against the sites file)
    n_batches: int = 0


@dataclass
class IngestResult:
    """What one ingest did: per file results, skipped paths, changed sites, totals."""
    files: list[FileResult] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    changed_sites: list[str] = field(default_factory=list)

    @property
    def n_read(self) -> int:
        """Rows read over all files."""
        return sum(f.n_read for f in self.files)

    @property
    def n_accepted(self) -> int:
        """Plots accepted over all files."""
        return sum(f.n_accepted for f in self.files)

    @property
    def n_rejected(self) -> int:
        """Rows rejected (kept in rejects with a reason) over all files."""
        return sum(f.n_rejected for f in self.files)


def _naive_time(col: pl.Expr) -> pl.Expr:
    """ISO 8601 with 'Z' or no zone (UTC): the common case, one parse."""
    return col.str.strip_chars().str.strip_suffix("Z").str.replace(" ", "T").str.to_datetime(
        "%Y-%m-%dT%H:%M:%S%.f", strict=False, time_unit="us", time_zone="UTC"
    )


def parse_time(col: pl.Expr) -> pl.Expr:
    """ISO 8601 (Z, +hh:mm or no zone = UTC) or seconds since the epoch -> UTC timestamp."""
    text = col.str.strip_chars()
    epoch = text.cast(pl.Float64, strict=False)
    from_epoch = pl.when(epoch.is_finite()).then(
        pl.from_epoch((epoch * 1e6).round().cast(pl.Int64, strict=False), time_unit="us").dt.replace_time_zone("UTC")
    )
    zoned = text.str.replace(" ", "T").str.to_datetime(
        "%Y-%m-%dT%H:%M:%S%.f%:z", strict=False, time_unit="us", time_zone="UTC"
    )
    return pl.coalesce(_naive_time(col), from_epoch, zoned)


def _times(raw: pl.DataFrame) -> pl.Series:
    """The time column parsed: the ISO parse alone when it reads every given value, else all three forms."""
    naive = raw.select(_naive_time(pl.col("time")).alias("time"))["time"]
    given = raw.select((pl.col("time").str.strip_chars().fill_null("") != "").sum()).item()
    if naive.count() == given:
        return naive
    return raw.select(parse_time(pl.col("time")).alias("time"))["time"]


def validate(raw: pl.DataFrame, sites: list[Site], ing: IngestConfig) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Typed accepted rows (with ``location``) and rejected rows (``location``, ``reason``, ``raw``),
    by the plausibility limits of the ``[ingest]`` settings ``ing``."""
    missing = [c for c in REQUIRED if c not in raw.columns]
    if missing:
        reason = f"file lacks required column(s) {', '.join(missing)} (has: {', '.join(c for c in raw.columns if c != 'location') or 'none'})"
        rejects = raw.select(
            "location", pl.lit(reason).alias("reason"), _raw_json(raw).alias("raw")
        )
        return pl.DataFrame(), rejects
    for c in OPTIONAL:
        if c not in raw.columns:
            raw = raw.with_columns(pl.lit(None, pl.Utf8).alias(c))
    known = [s.id for s in sites]
    earliest = pl.lit(datetime.fromisoformat(ing.min_time).replace(tzinfo=timezone.utc)).dt.cast_time_unit("us")
    latest = pl.lit(datetime.now(timezone.utc) + timedelta(seconds=ing.max_future_s)).dt.cast_time_unit("us")
    flags = [(pl.col(c).str.strip_chars().fill_null("") != "").alias(f"_given_{c}") for c in (*REQUIRED, *OPTIONAL)]
    typed = raw.with_columns(*flags, pl.col("time").str.slice(0, 40).alias("_time_text")).with_columns(
        pl.col("radar").str.strip_chars().alias("radar"),
        _times(raw).alias("time"),
        pl.col("range_m").str.strip_chars().cast(pl.Float64, strict=False).alias("range_m"),
        pl.col("azimuth_deg").str.strip_chars().cast(pl.Float64, strict=False).alias("azimuth_deg"),
        pl.col("altitude_ft").str.strip_chars().cast(pl.Float64, strict=False).alias("altitude_ft"),
        pl.col("address").str.strip_chars().str.to_uppercase().alias("address"),
        pl.col("mode3a").str.strip_chars().alias("mode3a"),
        pl.col("track_number").str.strip_chars().cast(pl.Int64, strict=False).alias("track_number"),
        pl.col("report_type").str.strip_chars().alias("report_type"),
        pl.col("sensor").str.strip_chars().str.to_lowercase().alias("sensor"),
        *[pl.col(c).str.strip_chars().str.to_lowercase().replace_strict(_BOOL_TEXT, default=None, return_dtype=pl.Boolean).alias(c)
          for c in schemas.PLOT_FLAGS],
    )
    given = {c: pl.col(f"_given_{c}") for c in (*REQUIRED, *OPTIONAL)}
    r, a, alt = pl.col("range_m"), pl.col("azimuth_deg"), pl.col("altitude_ft")
    checks = [
        (~given["radar"], "radar is empty"),
        (given["radar"] & ~pl.col("radar").is_in(known), pl.format("unknown radar '{}'", pl.col("radar"))),
        (~given["time"], "time is empty"),
        (given["time"] & pl.col("time").is_null(), pl.format("unparseable time '{}'", pl.col("_time_text"))),
        (
            pl.col("time").is_not_null() & ((pl.col("time") < earliest) | (pl.col("time") > latest)),
            f"time outside [{ing.min_time}, ingest time + {ing.max_future_s:g} s]",
        ),
        (~given["range_m"], "range_m is empty"),
        (given["range_m"] & r.is_null(), "range_m is not a number"),
        (r.is_not_null() & ~r.is_finite(), "range_m is not finite"),
        (r.is_finite() & ((r <= 0) | (r > ing.max_range_m)), f"range_m outside (0, {ing.max_range_m:g}]"),
        (~given["azimuth_deg"], "azimuth_deg is empty"),
        (given["azimuth_deg"] & a.is_null(), "azimuth_deg is not a number"),
        (a.is_not_null() & ~a.is_finite(), "azimuth_deg is not finite"),
        (a.is_finite() & ((a < 0) | (a >= 360)), "azimuth_deg outside [0, 360)"),
        (given["altitude_ft"] & alt.is_null(), "altitude_ft is not a number"),
        (alt.is_not_null() & ~alt.is_finite(), "altitude_ft is not finite"),
        (
            alt.is_finite() & ((alt < ing.min_altitude_ft) | (alt > ing.max_altitude_ft)),
            f"altitude_ft outside [{ing.min_altitude_ft:g}, {ing.max_altitude_ft:g}]",
        ),
        (given["address"] & ~pl.col("address").str.contains(r"^[0-9A-F]{6}$"), "address is not 6 hex digits"),
        (given["mode3a"] & ~pl.col("mode3a").str.contains(r"^[0-7]{4}$"), "mode3a is not 4 octal digits"),
        (given["track_number"] & pl.col("track_number").is_null(), "track_number is not an integer"),
        (given["sensor"] & ~pl.col("sensor").is_in(list(SENSOR_REPORT_TYPES)), "sensor is not psr, ssr or combined"),
        *[(given[c] & pl.col(c).is_null(), f"{c} is not 0 or 1 (or true / false)") for c in schemas.PLOT_FLAGS],
    ]
    bad = typed.select(pl.any_horizontal([cond.fill_null(False) for cond, _ in checks]).alias("bad"))["bad"]
    reasons = pl.concat_list(
        [pl.when(cond.fill_null(False)).then(pl.lit(m) if isinstance(m, str) else m) for cond, m in checks]
    ).list.drop_nulls()
    # the reasons are spelt out only for the rows that have one
    rejects = pl.concat([raw.filter(bad), typed.filter(bad).select(reasons.alias("_reasons"))], how="horizontal").select(
        "location", pl.col("_reasons").list.join("; ").alias("reason"), _raw_json(raw).alias("raw")
    )
    accepted = typed.filter(~bad).select(
        "location", "radar", "time", "range_m", "azimuth_deg", "altitude_ft",
        pl.when(given["address"]).then(pl.col("address")).alias("address"),
        pl.when(given["mode3a"] & mode3a_allowed(ing.mode3a_codes)).then(pl.col("mode3a")).alias("mode3a"),
        "track_number",
        pl.when(given["report_type"]).then(pl.col("report_type"))
        .when(given["sensor"]).then(pl.col("sensor").replace_strict(SENSOR_REPORT_TYPES, default=None))
        .alias("report_type"),
        *schemas.PLOT_FLAGS,
    )
    return accepted, rejects


def mode3a_allowed(codes: str) -> pl.Expr:
    """Whether a plot's Mode 3/A code is kept (and so links tracks), by ``ingest.mode3a_codes``
    and the I048/070 bits (NULL bits, as from a CSV without them, count as 0): "validated"
    (default) drops codes not validated (V) or garbled (G) and keeps the radar's smoothed
    codes (L, not extracted this scan); "extracted" drops those too; "any" keeps every code."""
    v, g, l = (pl.col(c).fill_null(False) for c in ("mode3a_v", "mode3a_g", "mode3a_l"))
    if codes == "any":
        return pl.lit(True)
    if codes == "extracted":
        return ~(v | g | l)
    return ~(v | g)


def _raw_json(raw: pl.DataFrame) -> pl.Expr:
    cols = [c for c in raw.columns if c != "location"]
    if not cols:
        return pl.lit("{}")
    return pl.struct([pl.col(c).cast(pl.Utf8) for c in cols]).struct.json_encode()


def aircraft_key() -> pl.Expr:
    """S:<address>; else A:<mode3a>:<radar>:<track>; else T:<radar>:<track>; else NULL."""
    track = pl.col("track_number").cast(pl.Utf8)
    return (
        pl.when(pl.col("address").is_not_null())
        .then(pl.format("S:{}", pl.col("address")))
        .when(pl.col("mode3a").is_not_null() & pl.col("track_number").is_not_null())
        .then(pl.format("A:{}:{}:{}", pl.col("mode3a"), pl.col("radar"), track))
        .when(pl.col("track_number").is_not_null())
        .then(pl.format("T:{}:{}", pl.col("radar"), track))
    )


def place(accepted: pl.DataFrame, sites: list[Site], frame: geometry.Frame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Add positions; plots whose range cannot reach their altitude are returned as rejects.

    A plot without altitude (primary only) is kept with NULL positions: without a
    height its elevation, and so its position, is unknown.
    """
    if accepted.height == 0:
        return accepted, pl.DataFrame()
    by_id = {s.id: s for s in sites}
    masks = {r: (accepted["radar"] == r).to_numpy() for r in accepted["radar"].unique().sort().to_list()}
    rng = accepted["range_m"].to_numpy()
    az = accepted["azimuth_deg"].to_numpy()
    height = accepted["altitude_ft"].to_numpy(allow_copy=True).astype(float) * geometry.FT_TO_M
    site_alt = np.zeros(rng.size)
    for radar_id, mask in masks.items():
        site_alt[mask] = by_id[radar_id].alt_m
    has_alt = np.isfinite(height)
    reachable = ~has_alt | (rng > np.abs(height - site_alt) + 1.0)
    ok = has_alt & reachable
    lat = np.full(rng.size, np.nan)
    lon, enu = lat.copy(), np.full((rng.size, 3), np.nan)
    for radar_id, mask in masks.items():  # one site frame per radar: plain matrix products
        sel = ok & mask
        if not sel.any():
            continue
        site = by_id[radar_id].frame
        ecef = geometry.plot_to_ecef(site.origin_ecef, site.rotation, rng[sel], az[sel], height[sel])
        lat[sel], lon[sel], _ = geometry.ecef_to_geodetic(ecef)
        enu[sel] = frame.to_enu(ecef)
    placed = accepted.with_columns(
        pl.Series("lat_deg", lat, nan_to_null=True),
        pl.Series("lon_deg", lon, nan_to_null=True),
        pl.Series("height_m", np.where(ok, height, np.nan), nan_to_null=True),
        pl.Series("east_m", enu[:, 0], nan_to_null=True),
        pl.Series("north_m", enu[:, 1], nan_to_null=True),
        pl.Series("up_m", enu[:, 2], nan_to_null=True),
    )
    rejects = placed.filter(~pl.Series(reachable)).select(
        "location",
        pl.lit("range shorter than the height difference between site and reported altitude").alias("reason"),
        pl.struct(["radar", "range_m", "azimuth_deg", "altitude_ft"]).struct.json_encode().alias("raw"),
    )
    return placed.filter(pl.Series(reachable)), rejects


def ingest(
    paths: list[str | Path],
    sites: list[Site],
    warehouse: Warehouse,
    config: Config,
    progress: Callable[[str, int, int], None] | None = None,
) -> IngestResult:
    """Ingest files and folders; re-ingesting a file already in the manifest is a no-op.

    Files are converted in parallel (``ingest.threads``) and committed one by one, in
    order: a file's plots become visible when its manifest entry is written.
    """
    files, skipped = rawlogs.discover(paths, exclude=warehouse.root)
    result = IngestResult(skipped=[str(p) for p in skipped])
    with warehouse.lock("ingest"):
        result.changed_sites = warehouse.record_sites(sites)
        all_sites = warehouse.read_sites()
        if math.isnan(config.grid.origin_lat_deg):
            frame = geometry.network_frame([s.lat_deg for s in sites], [s.lon_deg for s in sites])
        else:
            frame = geometry.Frame(config.grid.origin_lat_deg, config.grid.origin_lon_deg, 0.0)
        frame = warehouse.set_network_frame(frame)
        manifest = warehouse.read_manifest()
        done = set(manifest.column("source_sha256").to_pylist())
        next_number = max(manifest.column("file_number").to_pylist() + [0]) + 1
        todo = []
        for path in files:
            raw_file = rawlogs.describe(path)
            if raw_file.sha256 in done:
                result.files.append(FileResult(str(path), "already ingested"))
                continue
            done.add(raw_file.sha256)
            todo.append((raw_file, next_number))
            next_number += 1
        total_bytes = sum(r.size_bytes for r, _ in todo) or 1
        bytes_done = 0
        with ThreadPoolExecutor(config.ingest.threads) as pool, ThreadPoolExecutor(config.ingest.threads) as chunks:
            futures = [
                pool.submit(_convert, _FileJob(raw, number, all_sites, frame, config.ingest, warehouse, chunks)) for raw, number in todo
            ]
            for (raw_file, number), future in zip(todo, futures):
                if progress:
                    progress(str(raw_file.path), bytes_done, total_bytes)
                file_result = future.result()
                if file_result.status == "ingested" and file_result.n_accepted > file_result.n_service + file_result.n_adsb:
                    _drop_duplicates(warehouse, raw_file, file_result)
                checkpoint("ingest-before-commit")
                warehouse.commit_files(
                    [_manifest_row(raw_file, number, file_result.n_read, file_result.n_accepted, file_result.n_rejected)]
                )
                result.files.append(file_result)
                bytes_done += raw_file.size_bytes
        if progress:
            progress("", total_bytes, total_bytes)
    return result


@dataclass(frozen=True)
class _FileJob:
    """One file to ingest and what its conversion needs: the file and its number in the manifest,
    the sites, the network frame, the ``[ingest]`` settings, the warehouse, the chunk pool."""

    raw_file: rawlogs.RawFile
    number: int
    sites: list[Site]
    frame: object
    ingest: IngestConfig
    warehouse: Warehouse
    chunks: object


def _convert(job: _FileJob) -> FileResult:
    """Read, validate and place one file batch by batch (each in chunks on the ``chunks``
    pool), writing its not yet visible plots, rejects, service messages and ADS-B reports as it goes."""
    raw_file, warehouse = job.raw_file, job.warehouse
    path = str(raw_file.path)
    warehouse.remove_ingested(raw_file)  # leftovers of a run killed before this file's commit
    result = FileResult(path, "ingested")
    k = -1
    try:
        for k, batch in enumerate(rawlogs.iter_batches(raw_file, job.sites, job.ingest, job.ingest.batch_bytes)):
            _convert_batch(job, batch, k, result)
    except rawlogs.CutShort as exc:  # what was read stands; the unread rest is one reject
        rejects = pl.DataFrame({"location": [exc.location], "reason": [str(exc)], "raw": [None]}, schema_overrides={"raw": pl.Utf8})
        warehouse.write_ingested(raw_file, None, _rejects_table(rejects, raw_file), part=k + 1)
        result.n_read += 1
        result.n_rejected += 1
        result.message = "cut short"
    except rawlogs.RawLogError as exc:
        warehouse.remove_ingested(raw_file)
        rejects = pl.DataFrame({"location": ["file"], "reason": [str(exc)], "raw": [None]}, schema_overrides={"raw": pl.Utf8})
        warehouse.write_ingested(raw_file, None, _rejects_table(rejects, raw_file))
        return FileResult(path, "unreadable", message=str(exc))
    result.n_batches = k + 1
    result.notes = list(dict.fromkeys(result.notes))  # windows of one file may repeat a note
    for note in result.notes:
        log.warning("%s: %s", raw_file.path.name, note)
    return result


def _convert_batch(job: _FileJob, batch, k: int, result: FileResult) -> None:
    """Validate and place batch ``k`` of the job's file, write it (invisible until the commit), count it."""
    raw_file, warehouse = job.raw_file, job.warehouse
    text = batch.text
    size = job.ingest.chunk_rows
    pieces = [text.slice(i, size) for i in range(0, text.height, size)] or [text]
    done = list(job.chunks.map(lambda piece: _validate_and_place(piece, job.sites, job.frame, job.ingest), pieces))
    placed = pl.concat([p for p, _ in done if p.height]) if any(p.height for p, _ in done) else done[0][0]
    early = [batch.rejects] if batch.rejects is not None and batch.rejects.height else []
    rejected = early + [r for _, r in done if r.height]
    placed, repeated = _split_repeats(placed)
    if repeated.height:
        rejected.append(repeated)
    rejects = pl.concat(rejected, how="vertical_relaxed") if rejected else done[0][1]
    plots = _plots_table(placed, job.number, raw_file)
    service = _service_table(batch.service, raw_file) if batch.service is not None and batch.service.height else None
    n_service = service.num_rows if service is not None else 0
    # --- ADS-B (CAT021): kept apart, for independent checks only ---
    adsb = _adsb_table(batch.adsb, raw_file) if batch.adsb is not None and batch.adsb.height else None
    n_adsb = adsb.num_rows if adsb is not None else 0
    n_read, n_rej = text.height + n_service + n_adsb + sum(r.height for r in early), rejects.height
    if plots.num_rows + n_service + n_adsb + n_rej != n_read:
        raise RuntimeError(f"{raw_file.path}: rows do not balance ({n_read} read, {plots.num_rows} + {n_service} + {n_adsb} + {n_rej})")
    warehouse.write_ingested(raw_file, plots, _rejects_table(rejects, raw_file) if n_rej else None, service, part=k,
                             adsb=adsb)
    checkpoint("ingest-after-batch")
    result.n_read += n_read
    result.n_accepted += plots.num_rows + n_service + n_adsb
    result.n_adsb += n_adsb
    result.n_rejected += n_rej
    result.n_service += n_service
    result.notes.extend(batch.notes)


PLOT_KEY = ["radar", "time", "range_m", "azimuth_deg"]
REPEAT_REASON = "duplicate of an earlier row of this file (same radar, time, range and azimuth)"


def _split_repeats(placed: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Rows repeating an earlier row of the same batch (same radar, time, range and azimuth) become rejects."""
    if placed.height == 0 or "radar" not in placed.columns or not placed.select(PLOT_KEY).is_duplicated().any():
        return placed, pl.DataFrame()
    marked = placed.with_columns(pl.int_range(pl.len()).over(PLOT_KEY).alias("_seen"))
    first = marked.filter(pl.col("_seen") == 0).drop("_seen")
    again = marked.filter(pl.col("_seen") > 0)
    if again.height == 0:
        return first, pl.DataFrame()
    rejects = again.select(
        "location", pl.lit(REPEAT_REASON).alias("reason"),
        pl.struct(["radar", "range_m", "azimuth_deg"]).struct.json_encode().alias("raw"),
    )
    return first, rejects


def _drop_duplicates(warehouse: Warehouse, raw_file: rawlogs.RawFile, result: FileResult) -> None:
    """Plots already in the warehouse from another file (an overlapping export), or repeating
    a plot of an earlier batch of this file, become rejects of this one.

    Files are committed one at a time, in order, so the check sees every file committed before."""
    found = warehouse.duplicates_of_ingested(raw_file, PLOT_KEY, within_file=result.n_batches > 1)
    if not found:
        return
    seen, by_part, rows = set(), {}, []
    unit = raw_file.location_unit
    for plot_id, earlier, source, part in found:
        if plot_id in seen:
            continue
        seen.add(plot_id)
        by_part.setdefault(part, set()).add(plot_id)
        reason = REPEAT_REASON if source is None else f"duplicate of plot {earlier} from {source}"
        rows.append((f"{unit} {plot_id & 0xFFFFFFFF}", reason))
    warehouse.drop_ingested_plots(by_part)
    rejects = pl.DataFrame(rows, schema={"location": pl.Utf8, "reason": pl.Utf8}, orient="row").with_columns(
        pl.lit(None, pl.Utf8).alias("raw")
    )
    warehouse.write_ingested(raw_file, None, _rejects_table(rejects, raw_file), part=result.n_batches + 1)
    result.n_accepted -= len(rows)
    result.n_rejected += len(rows)


def _validate_and_place(text: pl.DataFrame, sites, frame, ingest: IngestConfig) -> tuple[pl.DataFrame, pl.DataFrame]:
    accepted, rejects = validate(text, sites, ingest)
    placed, unreachable = place(accepted, sites, frame)
    if unreachable.height:
        rejects = pl.concat([rejects, unreachable]) if rejects.height else unreachable
    return placed, rejects


def _plots_table(placed: pl.DataFrame, file_number: int, raw_file: rawlogs.RawFile) -> pa.Table:
    if placed.height == 0:
        return schemas.PLOTS.schema.empty_table()
    row = placed["location"].str.extract(r"(\d+)$").cast(pl.Int64)
    frame = placed.with_columns(
        (pl.lit(file_number, pl.Int64) * (1 << 32) + row).alias("plot_id"),
        aircraft_key().alias("aircraft_key"),
        pl.lit(raw_file.sha256).alias("source_sha256"),
    )
    return schemas.check(frame.to_arrow(), schemas.PLOTS)


def _rejects_table(rejects: pl.DataFrame, raw_file: rawlogs.RawFile) -> pa.Table:
    frame = rejects.with_columns(
        pl.lit(str(raw_file.path)).alias("source"), pl.lit(raw_file.sha256).alias("source_sha256")
    )
    return schemas.check(frame.to_arrow(), schemas.REJECTS)


def _adsb_table(adsb: pl.DataFrame, raw_file: rawlogs.RawFile) -> pa.Table:
    frame = adsb.with_columns(
        pl.lit(str(raw_file.path)).alias("source"), pl.lit(raw_file.sha256).alias("source_sha256")
    ).select(schemas.ADSB_REPORTS.names)
    return schemas.check(frame.to_arrow(), schemas.ADSB_REPORTS)


def _service_table(service: pl.DataFrame, raw_file: rawlogs.RawFile) -> pa.Table:
    frame = service.with_columns(
        pl.lit(str(raw_file.path)).alias("source"), pl.lit(raw_file.sha256).alias("source_sha256")
    ).select(schemas.SERVICE_MESSAGES.names)
    return schemas.check(frame.to_arrow(), schemas.SERVICE_MESSAGES)


def _manifest_row(raw_file: rawlogs.RawFile, number: int, n_read: int, n_acc: int, n_rej: int) -> dict:
    return {
        "source_sha256": raw_file.sha256, "file_number": number, "source": str(raw_file.path),
        "size_bytes": raw_file.size_bytes, "ingested_at": utcnow(), "n_read": n_read,
        "n_accepted": n_acc, "n_rejected": n_rej,
    }

