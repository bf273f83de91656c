"""ASTERIX input (raw data-block files and captures) as the contract's plot columns.

``iter_asterix`` turns the bytes of one file, a window at a time, into: the CAT048 plots as text columns
(the same form as a CSV, so they pass the same validation), the rejects (each bad
piece and each unusable record, with its byte offset and reason), the CAT034 service
messages, and advisory notes comparing CAT034 site facts with the sites file.
Pure: bytes and sites in, frames out.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from datetime import date, datetime, timezone
from typing import Iterator

import numpy as np
import polars as pl
from pyproj import Geod

from pipeline.formats import asterix, captures, recordings
from pipeline.config import IngestConfig
from pipeline.sites import Site

DAY_S = 86400.0
_DATE_IN_NAME = re.compile(r"(?<!\d)(20\d\d|19\d\d)-?([01]\d)-?([0-3]\d)(?!\d)")


@dataclass
class AsterixRead:
    text: pl.DataFrame
    rejects: pl.DataFrame
    service: pl.DataFrame
    notes: list[str] = field(default_factory=list)
    n_records: int = 0
    n_copies: int = 0
    adsb: pl.DataFrame | None = None


def file_date(name: str, option: str) -> date | None:
    if option:
        return date.fromisoformat(option)
    m = _DATE_IN_NAME.search(name)
    if m:
        try:
            return date(int(m[1]), int(m[2]), int(m[3]))
        except ValueError:
            return None
    return None


def absolute_times(tod_s: np.ndarray, reference_s: np.ndarray, start_day: date | None,
                   previous_s: float | None = None) -> np.ndarray:
    """Unix seconds from time of day. With a reference time (a capture's time stamp) the day
    is the one that puts the time nearest it; without, times in file order are unwrapped
    over midnight from ``previous_s`` (the time of the record before, when the file is read
    in windows), else from ``start_day``. NaN where neither is known."""
    out = np.full(tod_s.size, np.nan)
    ref_ok = np.isfinite(reference_s) & np.isfinite(tod_s)
    if ref_ok.any():
        day = np.floor(reference_s[ref_ok] / DAY_S) * DAY_S
        t = day + tod_s[ref_ok]
        t = np.where(t - reference_s[ref_ok] > DAY_S / 2, t - DAY_S, t)
        out[ref_ok] = np.where(reference_s[ref_ok] - t > DAY_S / 2, t + DAY_S, t)
    rest = ~ref_ok & np.isfinite(tod_s)
    if rest.any() and previous_s is not None:
        unwrapped = np.unwrap(np.concatenate([[previous_s % DAY_S], tod_s[rest]]), period=DAY_S)
        out[rest] = previous_s - previous_s % DAY_S + unwrapped[1:]
    elif rest.any() and start_day is not None:
        day0 = datetime(start_day.year, start_day.month, start_day.day, tzinfo=timezone.utc).timestamp()
        out[rest] = day0 + np.unwrap(tod_s[rest], period=DAY_S)
    return out


def iter_asterix(data, name: str, sites: list[Site], config: IngestConfig, window_bytes: int) -> Iterator[AsterixRead]:
    """The file decoded about ``window_bytes`` at a time (whole data blocks or whole UDP
    payloads), so that memory is bounded by the window, not the file."""
    start_day = file_date(name, config.asterix_date)
    if captures.is_capture(data[:4]):
        cap = captures.read_capture(data, config.copy_window_s)
        payloads = cap.payloads()
        times, copy_of = np.asarray(cap.times, float), np.asarray(cap.copy_of, np.int64)
        windows = _windows(np.asarray(cap.lengths, np.int64), window_bytes) or [(0, 0)]
        for k, (lo, hi) in enumerate(windows):
            read, _ = _read_window(data, payloads[lo:hi], times[lo:hi], copy_of[lo:hi], cap.rejects if k == 0 else [],
                                   sites, config, start_day, None)
            yield read
        return
    fmt, start = recordings.recognise(data)
    if fmt != "raw":
        yield from _framed(data, recordings.frames(data, fmt, start), sites, config, start_day, window_bytes)
        return
    previous = None
    for lo, hi in _block_windows(data, window_bytes):
        read, previous = _read_window(data, [(lo, hi - lo)], np.full(1, np.nan), np.full(1, -1), [], sites, config,
                                      start_day, previous)
        yield read


def recording_times(tod_s: np.ndarray, start_day: date | None) -> np.ndarray:
    """A recorder's times of day (s) as Unix seconds, unwrapped over midnight from ``start_day``
    (NaN without a day): the reference that dates the records' own times of day."""
    out = np.full(tod_s.size, np.nan)
    ok = np.isfinite(tod_s)
    if start_day is not None and ok.any():
        day0 = datetime(start_day.year, start_day.month, start_day.day, tzinfo=timezone.utc).timestamp()
        out[ok] = day0 + np.unwrap(tod_s[ok], period=DAY_S)
    return out


def _framed(data, framed: recordings.Framed, sites, config, start_day, window_bytes) -> Iterator[AsterixRead]:
    """A wrapped recording (GPS, FINAL, IOSS, ORADIS, HDLC, RFF): its frames' payloads decoded a
    window at a time, dated by the recorder's time stamps where it has them."""
    payloads = framed.payloads()
    times = recording_times(np.asarray(framed.tod_s, float), start_day)
    copy_of = np.full(len(payloads), -1, np.int64)
    windows = _windows(np.asarray(framed.lengths, np.int64), window_bytes) or [(0, 0)]
    previous = None
    for k, (lo, hi) in enumerate(windows):
        read, previous = _read_window(data, payloads[lo:hi], times[lo:hi], copy_of[lo:hi],
                                      framed.rejects if k == 0 else [], sites, config, start_day, previous)
        yield read


def _windows(lengths: np.ndarray, window_bytes: int) -> list[tuple[int, int]]:
    """Runs of consecutive payloads of about ``window_bytes`` together."""
    if lengths.size == 0:
        return []
    group = np.cumsum(lengths) // max(1, window_bytes)
    cuts = np.flatnonzero(np.diff(group)) + 1
    edges = [0, *cuts.tolist(), int(lengths.size)]
    return list(zip(edges[:-1], edges[1:]))


def _block_windows(data, window_bytes: int) -> list[tuple[int, int]]:
    """Cuts at data-block starts about every ``window_bytes``, found by walking the block
    lengths; where a length is implausible the cut falls ``window_bytes`` later (the
    decoder resynchronises after a cut inside garbage)."""
    n, p, start, out = len(data), 0, 0, []
    while p < n:
        length = (data[p + 1] << 8) | data[p + 2] if n - p >= 3 else 0
        if length < 3 or p + length > n:
            p = min(n, max(p + 1, start + window_bytes))
        else:
            p += length
        if p - start >= window_bytes or p >= n:
            out.append((start, p))
            start = p
    return out or [(0, 0)]


def _read_window(data, payloads, payload_time, copy_of, capture_rejects, sites, config, start_day, previous):
    """One window: (what it holds, the time of its last record for the next window)."""
    decoded = asterix.decode(data, payloads)
    piece_rejects = capture_rejects + decoded.rejects
    f48 = asterix.cat048_fields(data, decoded)
    f34 = asterix.cat034_fields(data, decoded)
    f21 = asterix.cat021_fields(data, decoded)
    # one time base for all categories, in file order (so a roll-over is followed across them)
    offsets = np.concatenate([f48["offset"], f34["offset"], f21["offset"]])
    order = np.argsort(offsets, kind="stable")
    tod = np.concatenate([f48["tod_s"], f34["tod_s"], f21["tod_s"]])[order]
    ref = np.concatenate([payload_time[f48["payload"]], payload_time[f34["payload"]], payload_time[f21["payload"]]])[order]
    in_order = absolute_times(tod, ref, start_day, previous)
    times = np.empty(offsets.size)
    times[order] = in_order
    known = in_order[np.isfinite(in_order)]
    last = float(known[-1]) if known.size else previous
    n48, n34 = f48["offset"].size, f34["offset"].size
    t48, t34, t21 = times[:n48], times[n48:n48 + n34], times[n48 + n34:]
    by_code = {(s.sac, s.sic): s.id for s in sites if s.sac is not None and s.sic is not None}
    no_date = "time of day cannot be dated: give --date YYYY-MM-DD (ingest.asterix_date) or put the date in the file name"

    plots, rejected48 = _cat048(f48, t48, copy_of, by_code, no_date)
    service, rejected34 = _cat034(f34, t34, copy_of, by_code, no_date)
    adsb, rejected21 = _cat021(f21, t21, copy_of, no_date)
    pieces = pl.DataFrame(
        {"location": [f"byte {o}" for o, _ in piece_rejects], "reason": [r for _, r in piece_rejects]},
        schema={"location": pl.Utf8, "reason": pl.Utf8},
    ).with_columns(pl.lit(None, pl.Utf8).alias("raw"))
    rejects = pl.concat([pieces, rejected48, rejected34, rejected21], how="vertical_relaxed")
    n_copies = int(sum((copy_of[f["payload"]] >= 0).sum() for f in (f48, f34, f21)))
    notes = compare_with_sites(service, sites, config)
    return AsterixRead(plots, rejects, service, notes, int(offsets.size), n_copies, adsb), last


def _reasons(checks: list[tuple[np.ndarray, object]], bad: np.ndarray) -> list[str]:
    """The reasons of the rows in ``bad``, in order; a reason is text or a function of the row."""
    found: dict[int, list[str]] = {}
    for mask, reason in checks:
        for i in np.flatnonzero(mask).tolist():
            found.setdefault(i, []).append(reason if isinstance(reason, str) else reason(i))
    return ["; ".join(found[i]) for i in np.flatnonzero(bad).tolist()]


def _common_checks(f, t, copy_of, by_code, no_date) -> tuple[list, np.ndarray]:
    copy = copy_of[f["payload"]] if f["offset"].size else np.zeros(0, np.int64)
    known = np.array([(a, b) in by_code for a, b in zip(f["sac"].tolist(), f["sic"].tolist())], bool)
    has_source = f["sac"] >= 0
    checks = [
        (copy >= 0, lambda i: f"identical copy of the UDP payload at byte {copy[i]} (second LAN of a dual-LAN feed)"),
        ((copy < 0) & ~has_source, "no data source identifier (I010)"),
        ((copy < 0) & has_source & ~known, lambda i: f"SAC/SIC {f['sac'][i]}/{f['sic'][i]} matches no site in the sites file"),
        ((copy < 0) & np.isnan(f["tod_s"]), "no time of day"),
        ((copy < 0) & np.isfinite(f["tod_s"]) & np.isnan(t), no_date),
    ]
    return checks, known


def _cat048(f, t, copy_of, by_code, no_date) -> tuple[pl.DataFrame, pl.DataFrame]:
    n = f["offset"].size
    checks, _ = _common_checks(f, t, copy_of, by_code, no_date)
    fresh = copy_of[f["payload"]] < 0 if n else np.zeros(0, bool)
    checks.append((fresh & np.isnan(f["range_m"]), "no measured position (I048/040 absent)"))
    bad = np.zeros(n, bool)
    for mask, _ in checks:
        bad |= mask
    loc = pl.Series([f"byte {o}" for o in f["offset"].tolist()], dtype=pl.Utf8)
    good = ~bad
    radar = [by_code.get((a, b)) for a, b in zip(f["sac"][good].tolist(), f["sic"][good].tolist())]
    alt = np.where(f["fl_valid"], f["fl"] * 100.0, np.nan)[good]
    addr = f["address"][good].tolist()
    code = f["mode3a_code"][good].tolist()  # every code; validation (ingest.mode3a_codes) decides by the bits
    track = f["track_number"][good].tolist()
    typ = f["typ"][good].tolist()
    plots = pl.DataFrame({
        "location": loc.filter(pl.Series(good)),
        "radar": pl.Series(radar, dtype=pl.Utf8),
        "time": pl.Series((t[good] * 1e6).round().astype(np.int64)).cast(pl.Datetime("us")).dt.strftime("%Y-%m-%dT%H:%M:%S%.6fZ"),
        "range_m": pl.Series(f["range_m"][good]).cast(pl.Utf8),
        "azimuth_deg": pl.Series(f["azimuth_deg"][good]).cast(pl.Utf8),
        "altitude_ft": pl.Series(alt, nan_to_null=True).cast(pl.Utf8),
        "address": pl.Series([f"{a:06X}" if a >= 0 else None for a in addr], dtype=pl.Utf8),
        "mode3a": pl.Series([f"{c:04o}" if c >= 0 else None for c in code], dtype=pl.Utf8),
        "track_number": pl.Series([str(k) if k >= 0 else None for k in track], dtype=pl.Utf8),
        "report_type": pl.Series([asterix.REPORT_TYPES.get(k) for k in typ], dtype=pl.Utf8),
        **_bits(f["mode3a_vgl"][good], {"mode3a_v": 4, "mode3a_g": 2, "mode3a_l": 1}),
        **_bits(f["fl_vg"][good], {"fl_v": 2, "fl_g": 1}),
    })
    reasons = _reasons(checks, bad)
    rejects = pl.DataFrame({"location": loc.filter(pl.Series(bad)), "reason": pl.Series(reasons, dtype=pl.Utf8)}).with_columns(
        pl.struct(
            sac=pl.Series(f["sac"][bad]), sic=pl.Series(f["sic"][bad]), tod_s=pl.Series(f["tod_s"][bad], nan_to_null=True),
            range_m=pl.Series(f["range_m"][bad], nan_to_null=True), azimuth_deg=pl.Series(f["azimuth_deg"][bad], nan_to_null=True),
        ).struct.json_encode().alias("raw")
    )
    return plots, rejects


def _bits(value: np.ndarray, masks: dict[str, int]) -> dict[str, pl.Series]:
    """Flag bits as text columns "1" / "0", NULL where the item is absent (value -1)."""
    return {name: pl.Series(np.where(value < 0, None, np.where(value & mask, "1", "0")).tolist(), dtype=pl.Utf8)
            for name, mask in masks.items()}


def _cat034(f, t, copy_of, by_code, no_date) -> tuple[pl.DataFrame, pl.DataFrame]:
    n = f["offset"].size
    checks, known = _common_checks(f, t, copy_of, by_code, no_date)
    checks = [c for i, c in enumerate(checks) if i != 2]  # a service message of an unlisted radar is kept
    bad = np.zeros(n, bool)
    for mask, _ in checks:
        bad |= mask
    good = ~bad
    loc = pl.Series([f"byte {o}" for o in f["offset"].tolist()], dtype=pl.Utf8)
    service = pl.DataFrame({
        "location": loc.filter(pl.Series(good)),
        "sac": f["sac"][good], "sic": f["sic"][good],
        "radar": pl.Series([by_code.get((a, b)) for a, b in zip(f["sac"][good].tolist(), f["sic"][good].tolist())], dtype=pl.Utf8),
        "time": pl.Series((t[good] * 1e6).round().astype(np.int64)).cast(pl.Datetime("us", "UTC")),
        "message_type": pl.Series([asterix.SERVICE_MESSAGES.get(k, f"type {k}" if k >= 0 else None) for k in f["message_type"][good].tolist()], dtype=pl.Utf8),
        **{k: pl.Series(f[k][good], nan_to_null=True) for k in ("sector_deg", "rotation_s", "site_lat_deg", "site_lon_deg", "site_height_m")},
    })
    reasons = _reasons(checks, bad)
    rejects = pl.DataFrame({"location": loc.filter(pl.Series(bad)), "reason": pl.Series(reasons, dtype=pl.Utf8)}).with_columns(
        pl.lit(None, pl.Utf8).alias("raw")
    )
    return service, rejects


def _cat021(f, t, copy_of, no_date) -> tuple[pl.DataFrame, pl.DataFrame]:
    """CAT021 ADS-B reports (any ground station: no site needed) and the unusable ones."""
    n = f["offset"].size
    copy = copy_of[f["payload"]] if n else np.zeros(0, np.int64)
    checks = [
        (copy >= 0, lambda i: f"identical copy of the UDP payload at byte {copy[i]} (second LAN of a dual-LAN feed)"),
        ((copy < 0) & (f["sac"] < 0), "no data source identifier (I021/010)"),
        ((copy < 0) & np.isnan(f["tod_s"]), "no time of applicability or reception (I021/071, /073, /030)"),
        ((copy < 0) & np.isfinite(f["tod_s"]) & np.isnan(t), no_date),
        ((copy < 0) & (f["address"] < 0), "no target address (I021/080)"),
    ]
    bad = np.zeros(n, bool)
    for mask, _ in checks:
        bad |= mask
    good = ~bad
    loc = pl.Series([f"byte {o}" for o in f["offset"].tolist()], dtype=pl.Utf8)

    def opt(key):
        v = f[key][good]
        return pl.Series(v, nan_to_null=True) if v.dtype.kind == "f" else pl.Series(np.where(v < 0, None, v).tolist(), dtype=pl.Int64)

    adsb = pl.DataFrame({
        "location": loc.filter(pl.Series(good)), "sac": f["sac"][good], "sic": f["sic"][good],
        "time": pl.Series((t[good] * 1e6).round().astype(np.int64)).cast(pl.Datetime("us", "UTC")),
        "address": pl.Series([f"{a:06X}" for a in f["address"][good].tolist()], dtype=pl.Utf8),
        "lat_deg": opt("lat_deg"), "lon_deg": opt("lon_deg"), "flight_level": opt("fl"),
        "geometric_height_ft": opt("geometric_height_ft"), "nucp_nic": opt("nucp_nic"), "nacp": opt("nacp"),
        "sil": opt("sil"), "ground": pl.Series(np.where(f["ground"][good] < 0, None, f["ground"][good] == 1).tolist(), dtype=pl.Boolean),
        "edition": pl.Series(f["edition"][good].tolist(), dtype=pl.Utf8),
    })
    rejects = pl.DataFrame({"location": loc.filter(pl.Series(bad)), "reason": pl.Series(_reasons(checks, bad), dtype=pl.Utf8)}).with_columns(
        pl.lit(None, pl.Utf8).alias("raw")
    )
    return adsb, rejects


def compare_with_sites(service: pl.DataFrame, sites: list[Site], config: IngestConfig) -> list[str]:
    """CAT034 rotation period and site position, per radar, against the sites file: notes on disagreement."""
    notes = []
    geod = Geod(ellps="WGS84")
    by_id = {s.id: s for s in sites}
    facts = service.filter(pl.col("radar").is_not_null()).group_by("radar").agg(
        pl.col("rotation_s").drop_nulls().median().alias("rotation_s"),
        pl.col("site_lat_deg").drop_nulls().median().alias("lat"),
        pl.col("site_lon_deg").drop_nulls().median().alias("lon"),
        pl.col("site_height_m").drop_nulls().median().alias("height"),
    ).sort("radar")
    for row in facts.iter_rows(named=True):
        site = by_id[row["radar"]]
        if row["rotation_s"] is not None and abs(row["rotation_s"] / site.rotation_s - 1) > config.rotation_tolerance:
            notes.append(f"{site.id}: CAT034 rotation period {row['rotation_s']:.3f} s, the sites file says {site.rotation_s:g} s")
        if row["lat"] is not None:
            _, _, dist = geod.inv(site.lon_deg, site.lat_deg, row["lon"], row["lat"])
            if dist > config.site_tolerance_m:
                notes.append(
                    f"{site.id}: CAT034 site position {row['lat']:.6f}, {row['lon']:.6f} is {dist:.0f} m from the sites file's"
                )
    return notes
