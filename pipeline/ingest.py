"""Ingest: raw plot logs -> validated, placed plots in the warehouse; every row accounted for.

``validate`` and ``place`` are pure (frames in, frames out); ``ingest`` is the edge
that reads the files and hands the results to the warehouse.
"""

from __future__ import annotations

import difflib
import hashlib
import logging
import math
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta, timezone
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import polars as pl
import pyarrow as pa
from threadpoolctl import threadpool_limits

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
    n_blank: int = 0  # CSV blank lines skipped (not rows)
    n_unplaced: int = 0  # of n_accepted: plots without a position (no altitude)
    n_mode3a_padded: int = 0  # of n_accepted: mode3a codes of 1-3 digits padded with leading zeros


@dataclass
class IngestResult:
    """What one ingest did: per file results, skipped paths, changed sites, totals."""
    files: list[FileResult] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    changed_sites: list[str] = field(default_factory=list)
    replaced: dict[str, int] = field(default_factory=dict)  # radar: plots placed again (its site moved)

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

    @property
    def n_blank(self) -> int:
        """Blank lines skipped over all files."""
        return sum(f.n_blank for f in self.files)

    @property
    def n_unplaced(self) -> int:
        """Plots accepted without a position (no altitude) over all files."""
        return sum(f.n_unplaced for f in self.files)


def _naive_time(col: pl.Expr) -> pl.Expr:
    """ISO 8601 with 'Z' or no zone (UTC): the common case, one parse."""
    return col.str.strip_chars().str.strip_suffix("Z").str.replace(" ", "T").str.to_datetime(
        "%Y-%m-%dT%H:%M:%S%.f", strict=False, time_unit="us", time_zone="UTC"
    )


def _iso_extended(text: pl.Expr) -> pl.Expr:
    """ISO 8601's common forms written as ``YYYY-MM-DDThh:mm:ss[.f][+hh:mm]``: basic format
    (``20260301T001800Z``), lower-case ``t`` / ``z``, a space for ``T``, a comma before the
    fraction, minutes without seconds (``hh:mm``), offsets ``+hhmm``, ``+hh`` and ``Z``."""
    t = text.str.to_uppercase().str.replace(" ", "T").str.replace(",", ".")
    t = t.str.replace(r"^(\d{4})(\d{2})(\d{2})T(\d{2})(\d{2})(\d{2})", "${1}-${2}-${3}T${4}:${5}:${6}")
    t = t.str.replace(r"^(\d{4}-\d{2}-\d{2})T?$", "${1}T00:00:00")
    t = t.str.replace(r"^(\d{4}-\d{2}-\d{2}T\d{2}:\d{2})([^:\d]|$)", "${1}:00$2")
    t = t.str.replace(r"Z$", "+00:00")
    t = t.str.replace(r"([+-]\d{2})(\d{2})$", "$1:$2")
    return t.str.replace(r"([+-]\d{2})$", "$1:00")


def parse_time(col: pl.Expr) -> pl.Expr:
    """ISO 8601 (Z, +hh:mm or no zone = UTC; the common forms of ``_iso_extended``) or seconds
    since the epoch -> UTC timestamp."""
    text = col.str.strip_chars()
    epoch = text.cast(pl.Float64, strict=False)
    from_epoch = pl.when(epoch.is_finite()).then(
        _epoch_time(epoch)
    )
    extended = _iso_extended(text)
    zoned = extended.str.to_datetime("%Y-%m-%dT%H:%M:%S%.f%:z", strict=False, time_unit="us", time_zone="UTC")
    naive = extended.str.to_datetime("%Y-%m-%dT%H:%M:%S%.f", strict=False, time_unit="us", time_zone="UTC")
    return pl.coalesce(_naive_time(col), from_epoch, zoned, naive)


def _epoch_time(seconds: pl.Expr) -> pl.Expr:
    """Seconds since the epoch (a float) -> UTC timestamp, to the microsecond."""
    return pl.from_epoch((seconds * 1e6).round().cast(pl.Int64, strict=False), time_unit="us").dt.replace_time_zone("UTC")


def _plain_times(text: pl.Series) -> pl.Series | None:
    """The time column when every value has the one form exporters write (all ISO 8601
    ``YYYY-MM-DDThh:mm:ss[.f]Z``, or all seconds since the epoch): one parse, the values
    ``_times`` would give; None when any value needs more (spaces, other forms, empty)."""
    if text.len() == 0 or text.null_count():
        return None
    first = text[0]
    if "T" in first and first.endswith("Z"):
        parsed = text.str.to_datetime("%Y-%m-%dT%H:%M:%S%.fZ", strict=False, time_unit="us", time_zone="UTC")
        return parsed if parsed.null_count() == 0 else None
    seconds = text.cast(pl.Float64, strict=False)
    if seconds.null_count() or not seconds.is_finite().all():
        return None
    return pl.select(_epoch_time(pl.lit(seconds)).alias("time"))["time"]


def _times(raw: pl.DataFrame) -> pl.Series:
    """The time column parsed: the ISO parse alone when it reads every given value; else the
    epoch and offset forms too, and the other ISO 8601 forms (``_iso_extended``, regular
    expressions: the slow part) only for the values still unread."""
    plain = _plain_times(raw["time"])
    if plain is not None:
        return plain
    naive = raw.select(_naive_time(pl.col("time")).alias("time"))["time"]
    given = raw.select((pl.col("time").str.strip_chars().fill_null("") != "").alias("g"))["g"]
    if naive.count() == int(given.sum()):
        return naive
    text = pl.col("time").str.strip_chars()
    epoch = text.cast(pl.Float64, strict=False)
    quick = raw.select(pl.coalesce(
        _naive_time(pl.col("time")),
        pl.when(epoch.is_finite()).then(
            _epoch_time(epoch)),
        text.str.replace(" ", "T").str.to_datetime("%Y-%m-%dT%H:%M:%S%.f%:z", strict=False, time_unit="us", time_zone="UTC"),
    ).alias("time"))["time"]
    unread = given & quick.is_null()
    if not unread.any():
        return quick
    rest = raw.filter(unread).select(parse_time(pl.col("time")).alias("time"))["time"]
    return quick.scatter(unread.arg_true(), rest)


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
        pad_mode3a(pl.col("mode3a")).alias("mode3a"),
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


def pad_mode3a(col: pl.Expr) -> pl.Expr:
    """A Mode 3/A code of 1-3 octal digits (a spreadsheet dropped its leading zeros: ``754``)
    padded to 4 (``0754``); other text stripped and left to the check."""
    text = col.str.strip_chars()
    return pl.when(text.str.contains(r"^[0-7]{1,3}$")).then(text.str.zfill(4)).otherwise(text)


def padded_mode3a(text: pl.DataFrame) -> int:
    """How many rows of raw ``text`` give a Mode 3/A code that ``pad_mode3a`` pads."""
    if "mode3a" not in text.columns:
        return 0
    return int(text.select(pl.col("mode3a").str.strip_chars().str.contains(r"^[0-7]{1,3}$").sum()).item() or 0)


# names users write for the known columns, for "did you mean" (suggestions only: never read as them)
COLUMN_ALIASES = {
    "icao": "address", "icao24": "address", "mode_s": "address", "modes": "address", "squawk": "mode3a",
    "mode_a": "mode3a", "modea": "mode3a", "alt": "altitude_ft", "altitude": "altitude_ft", "fl": "altitude_ft",
    "flight_level": "altitude_ft", "range": "range_m", "rho": "range_m", "azimuth": "azimuth_deg",
    "theta": "azimuth_deg", "az": "azimuth_deg", "timestamp": "time", "sensor_id": "radar", "site": "radar",
    "track": "track_number", "track_id": "track_number",
}


def unknown_columns_note(columns) -> str | None:
    """One line naming a file's columns that ingest does not read, each with the nearest known
    name ("altitude (did you mean altitude_ft?)"); None when every column is known."""
    known = (*REQUIRED, *OPTIONAL)
    unknown = [c for c in columns if c and c != "location" and c not in known]
    if not unknown:
        return None
    parts = []
    for name in unknown:
        guess = COLUMN_ALIASES.get(name.strip().lower())
        if guess is None:
            lowered = {k.lower(): k for k in known}
            close = difflib.get_close_matches(name.strip().lower(), list(lowered), n=1, cutoff=0.6)
            guess = lowered[close[0]] if close else None
        parts.append(f"{name} (did you mean {guess}?)" if guess else name)
    return f"column(s) not used: {', '.join(parts)}"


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


POSITION_COLUMNS = ("lat_deg", "lon_deg", "height_m", "east_m", "north_m", "up_m")  # derived from the site record


def positions(radar: np.ndarray, rng: np.ndarray, az: np.ndarray, altitude_ft: np.ndarray, sites: list[Site],
              frame: geometry.Frame) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """What the pipeline derives from the sites file for plots measured as (radar, range,
    azimuth, altitude): {column of ``POSITION_COLUMNS``: values, NaN without a position}, and
    which plots their range can reach (longer than the height difference to the site)."""
    by_id = {s.id: s for s in sites}
    masks = {r: radar == r for r in sorted(set(radar.tolist()))}
    height = altitude_ft.astype(float) * geometry.FT_TO_M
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
        ecef, lat[sel], lon[sel] = geometry.plot_to_geodetic(site.origin_ecef, site.rotation, rng[sel], az[sel], height[sel])
        enu[sel] = frame.to_enu(ecef)
    values = {"lat_deg": lat, "lon_deg": lon, "height_m": np.where(ok, height, np.nan),
              "east_m": enu[:, 0], "north_m": enu[:, 1], "up_m": enu[:, 2]}
    return values, reachable


def place(accepted: pl.DataFrame, sites: list[Site], frame: geometry.Frame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Add positions; plots whose range cannot reach their altitude are returned as rejects.

    A plot without altitude (primary only) is kept with NULL positions: without a
    height its elevation, and so its position, is unknown.
    """
    if accepted.height == 0:
        return accepted, pl.DataFrame()
    values, reachable = positions(
        accepted["radar"].to_numpy(), accepted["range_m"].to_numpy(), accepted["azimuth_deg"].to_numpy(),
        accepted["altitude_ft"].to_numpy(allow_copy=True), sites, frame,
    )
    placed = accepted.with_columns(pl.Series(c, values[c], nan_to_null=True) for c in POSITION_COLUMNS)
    rejects = placed.filter(~pl.Series(reachable)).select(
        "location",
        pl.lit("range shorter than the height difference between site and reported altitude").alias("reason"),
        pl.struct(["radar", "range_m", "azimuth_deg", "altitude_ft"]).struct.json_encode().alias("raw"),
    )
    return placed.filter(pl.Series(reachable)), rejects


def _network_frame(warehouse: Warehouse, sites: list[Site], in_force: list[Site], config: Config) -> geometry.Frame:
    """The network frame: ``grid.origin_*`` when set, else the tangent plane at the mean of the
    sites of the first ingest, as their records now say (a corrected site moves it, and with it
    every plot's network-frame position, as if it had been right the first time)."""
    if not math.isnan(config.grid.origin_lat_deg):
        return warehouse.set_network_frame(geometry.Frame(config.grid.origin_lat_deg, config.grid.origin_lon_deg, 0.0))
    first = warehouse.network_radars()
    if first is None and warehouse.network_path.exists():  # fixed before the radars were recorded
        return warehouse.network_frame()
    ids = first if first is not None else [s.id for s in sites]
    by_id = {s.id: s for s in in_force}
    basis = [by_id[i] for i in ids if i in by_id]
    frame = geometry.network_frame([s.lat_deg for s in basis], [s.lon_deg for s in basis])
    if first is not None and frame == warehouse.network_frame():
        return frame
    return warehouse.set_network_frame(frame, ids, replace=True)


def replace_positions(plots: pa.Table, sites: list[Site], frame: geometry.Frame) -> pa.Table:
    """Stored plots with their positions derived again from ``sites`` (after a site record
    changed): the measured columns are kept; a plot its new site cannot reach keeps no position."""
    if plots.num_rows == 0:
        return plots
    alt = plots.column("altitude_ft").to_numpy(zero_copy_only=False).astype(float)
    values, reachable = positions(
        np.asarray(plots.column("radar").to_pylist(), dtype=object), plots.column("range_m").to_numpy(),
        plots.column("azimuth_deg").to_numpy(), alt, sites, frame,
    )
    for c in POSITION_COLUMNS:
        v = np.where(reachable, values[c], np.nan)
        plots = plots.set_column(plots.column_names.index(c), c, pa.array(v, pa.float64(), mask=np.isnan(v)))
    return plots


def replace_stale_positions(warehouse: Warehouse, sites: list[Site], frame: geometry.Frame,
                            before: dict[str, str]) -> dict[str, int]:
    """Re-derive the positions of every plot of a radar whose site position changed since its
    plots were placed (``warehouse`` placement state; ``before``, the positions in force before
    this ingest, for a warehouse without that state); returns {radar: plots re-placed}.

    Each part file is replaced whole; the state is written after the last, so a run killed
    half-way does it all again on the next ingest (placing is a function of the measured
    values and the site)."""
    placed_with = warehouse.read_state("placement").get("placed_with")
    legacy = placed_with is None
    placed_with = dict(placed_with or {})
    now = {s.id: f"{s.position_key} in {frame.lat_deg!r} {frame.lon_deg!r}" for s in sites}
    done = {}
    for radar, key in now.items():
        old = placed_with.get(radar, before.get(radar) if not legacy else None)
        parts = warehouse.plot_parts(radar)
        if old == key or not parts:
            placed_with[radar] = key
            continue
        n = 0
        for part in parts:
            checkpoint("replace-before-part")
            table = replace_positions(warehouse.read_plot_part(part), sites, frame)
            warehouse.rewrite_plot_part(part, table)
            n += table.num_rows
        done[radar] = n
        placed_with[radar] = key
    warehouse.write_state("placement", {"placed_with": placed_with})
    return done


def ingest(
    paths: list[str | Path],
    sites: list[Site],
    warehouse: Warehouse,
    config: Config,
    progress: Callable[[str, int, int], None] | None = None,
    client=None,
) -> IngestResult:
    """Ingest files and folders; re-ingesting a file already in the manifest is a no-op.

    Files are converted in parallel (``ingest.threads``, or one Dask task per file on
    ``client``, a distributed Client whose workers see the same files and warehouse) and
    committed one by one, in order, here: a file's plots become visible when its manifest
    entry is written. The tasks return only their counts, so the tables are the same
    whichever way the files were converted.
    """
    files, skipped = rawlogs.discover(paths, exclude=warehouse.root)
    result = IngestResult(skipped=[str(p) for p in skipped])
    # BLAS on one thread: placing is (n, 3) x (3, 3) products, which a BLAS thread pool only
    # slows down (its threads wait on each other: 20x the CPU time on a busy 2-core machine);
    # the files and chunks are in parallel already. The products are the same bits.
    with warehouse.lock("ingest"), threadpool_limits(limits=1, user_api="blas"):
        old_frame = warehouse.network_frame() if warehouse.network_path.exists() else None
        before = {s.id: f"{s.position_key} in {old_frame.lat_deg!r} {old_frame.lon_deg!r}" for s in warehouse.read_sites()
                  } if old_frame else {}
        result.changed_sites = warehouse.record_sites(sites)
        all_sites = warehouse.read_sites()
        frame = _network_frame(warehouse, sites, all_sites, config)
        result.replaced = replace_stale_positions(warehouse, all_sites, frame, before)
        manifest = warehouse.read_manifest()
        done = set(manifest.column("source_sha256").to_pylist())
        numbers = dict(zip(manifest.column("source_sha256").to_pylist(), manifest.column("file_number").to_pylist()))
        next_number = max(manifest.column("file_number").to_pylist() + [0]) + 1
        todo, again = [], []
        for path in files:
            try:
                raw_file = rawlogs.describe(path)
            except OSError as exc:  # permission denied, vanished: one reject, the other files go on
                result.files.append(_unreadable(warehouse, path, exc, next_number))
                next_number += 1
                continue
            if raw_file.sha256 in done:
                if raw_file.sha256 in numbers:
                    again.append(raw_file)
                else:
                    result.files.append(FileResult(str(path), "already ingested"))
                continue
            done.add(raw_file.sha256)
            todo.append((raw_file, next_number))
            next_number += 1
        total_bytes = sum(r.size_bytes for r, _ in todo) or 1
        bytes_done = 0
        with ThreadPoolExecutor(config.ingest.threads) as pool, ThreadPoolExecutor(config.ingest.threads) as chunks:
            if client is None:
                futures = [pool.submit(_convert, _FileJob(raw, number, all_sites, frame, config.ingest, warehouse, chunks))
                           for raw, number in todo]
            else:
                jobs = [_FileJob(raw, number, all_sites, frame, config.ingest, warehouse, None) for raw, number in todo]
                futures = client.map(_convert_on_worker, jobs, pure=False)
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
            result.files.extend(_take_in_resolved(again, numbers, all_sites, frame, config.ingest, warehouse, chunks))
        if progress:
            progress("", total_bytes, total_bytes)
    return result


def _unreadable(warehouse: Warehouse, path: Path, exc: OSError, number: int) -> FileResult:
    """A file that cannot even be opened: one ``file`` reject, committed at once under a hash of
    its path and this attempt (its content is unknown; once readable it is ingested as new)."""
    reason = f"cannot read {path}: {exc.strerror or exc}"
    stamp = utcnow()
    pseudo = rawlogs.RawFile(Path(path), hashlib.sha256(f"unreadable\0{path}\0{stamp.isoformat()}".encode()).hexdigest(), 0, "csv")
    rejects = pl.DataFrame({"location": ["file"], "reason": [reason], "raw": [None]}, schema_overrides={"raw": pl.Utf8})
    warehouse.write_ingested(pseudo, None, _rejects_table(rejects, pseudo))
    warehouse.commit_files([_manifest_row(pseudo, number, 0, 0, 0)])
    return FileResult(str(path), "unreadable", message=reason)


@dataclass(frozen=True)
class _FileJob:
    """One file to ingest and what its conversion needs: the file and its number in the manifest,
    the sites, the network frame, the ``[ingest]`` settings, the warehouse, the chunk pool (None
    for a Dask task, which makes its own)."""

    raw_file: rawlogs.RawFile
    number: int
    sites: list[Site]
    frame: object
    ingest: IngestConfig
    warehouse: Warehouse
    chunks: object


def _take_in_resolved(files: list[rawlogs.RawFile], numbers: dict[str, int], sites: list[Site], frame,
                      ing: IngestConfig, warehouse: Warehouse, chunks) -> list[FileResult]:
    """Files ingested before and given again: the rows they had rejected only for a radar the
    sites file did not know, and that it knows now, are read again and taken in (once), each
    file's as one commit (a manifest entry of its own, with the file's number, so the plots get
    the ids a first ingest would have given them); the rejects say how they were resolved."""
    known = {s.id for s in sites}
    codes = {(s.sac, s.sic) for s in sites if s.sac is not None and s.sic is not None}
    todo = warehouse.resolvable_rejects([f.sha256 for f in files], known, codes)
    out = []
    for raw_file in files:
        locations = todo.get(raw_file.sha256)
        if not locations:
            out.append(FileResult(str(raw_file.path), "already ingested"))
            continue
        stamp = utcnow()
        pseudo = rawlogs.RawFile(raw_file.path, hashlib.sha256(f"{raw_file.sha256} resolved {stamp.isoformat()}".encode()).hexdigest(),
                                 raw_file.size_bytes, raw_file.kind)
        job = _FileJob(raw_file, numbers[raw_file.sha256], sites, frame, ing, warehouse, chunks)
        result = _retake(job, pseudo, locations)
        if result.status == "unreadable":
            out.append(result)
            continue
        if result.n_accepted:
            _drop_duplicates(warehouse, pseudo, result)
        ids = warehouse.ingested_plot_ids(pseudo)
        unit = raw_file.location_unit
        resolved = pa.table({
            "source_sha256": [raw_file.sha256] * len(ids),
            "location": [f"{unit} {i & 0xFFFFFFFF}" for i in ids],
            "resolution": [f"accepted as plot {i} on {stamp:%Y-%m-%d %H:%M:%S}Z: its radar is in the sites file now" for i in ids],
            "resolved_by": [pseudo.sha256] * len(ids),
        })
        warehouse.write_resolved(pseudo, resolved)
        checkpoint("resolve-before-commit")
        warehouse.commit_files([_manifest_row(pseudo, job.number, result.n_read, result.n_accepted, result.n_rejected)])
        result.status = "already ingested; rejects taken in"
        result.message = f"{result.n_accepted:,} of {result.n_read:,} rows rejected before for an unknown radar"
        out.append(result)
    return out


def _retake(job: _FileJob, pseudo: rawlogs.RawFile, locations: set[str]) -> FileResult:
    """Read the job's file again, validate and place the rows at ``locations`` only, and write them
    as the not yet visible parts of ``pseudo``."""
    raw_file, warehouse = job.raw_file, job.warehouse
    warehouse.remove_ingested(pseudo)
    result = FileResult(str(raw_file.path), "ingested")
    wanted = pl.Series(sorted(locations), dtype=pl.Utf8)
    k = 0
    try:
        for batch in rawlogs.iter_batches(raw_file, job.sites, job.ingest, job.ingest.batch_bytes):
            text = batch.text.filter(pl.col("location").is_in(wanted.implode()))
            if text.height == 0:
                continue
            placed, rejects = _validate_and_place(text, job.sites, job.frame, job.ingest)
            placed, repeated = _split_repeats(placed)
            plots = _plots_table(placed, job.number, pseudo)
            warehouse.write_ingested(pseudo, plots, None, part=k)
            k += 1
            result.n_read += text.height
            result.n_accepted += plots.num_rows
            result.n_rejected += rejects.height + repeated.height
    except rawlogs.RawLogError as exc:
        warehouse.remove_ingested(pseudo)
        return FileResult(str(raw_file.path), "unreadable", message=str(exc))
    result.n_batches = k
    return result


def _convert_on_worker(job: _FileJob) -> FileResult:
    """``_convert`` as a Dask task: the file's chunks on a thread pool of the worker's own."""
    checkpoint("dask-task")
    with ThreadPoolExecutor(job.ingest.threads) as chunks, threadpool_limits(limits=1, user_api="blas"):
        return _convert(replace(job, chunks=chunks))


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
            if k == 0 and raw_file.kind != "asterix":
                note = unknown_columns_note(batch.columns or batch.text.columns)
                if note:
                    result.notes.append(note)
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
    if result.n_mode3a_padded:
        result.notes.append(f"{result.n_mode3a_padded:,} mode3a code(s) of 1-3 digits read with leading zeros (754 as 0754)")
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
    result.n_blank += batch.n_blank
    result.n_unplaced += plots.column("lat_deg").null_count if plots.num_rows else 0
    result.n_mode3a_padded += padded_mode3a(text) if raw_file.kind != "asterix" else 0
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

