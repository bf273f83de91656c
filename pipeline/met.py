"""The day's weather as the prior mean of each aircraft's height offset (``--met FILE``).

Reported altitudes are pressure altitudes (contract, section 1); each encounter's true height
is the report plus unknowns (``[heights]``) under a weak prior. Without a weather table that
prior is centred on 0 (the standard atmosphere). With one (METAR-like observations: QNH and
temperature by time and position) it is centred on what that weather predicts: at each plot
the true height of an aircraft reporting that pressure altitude
(``atmosphere.true_height_m``) minus the report, projected on the encounter's height unknowns.

The table (CSV or Parquet), one row per observation:

* ``time``: ISO 8601 (UTC unless zoned) or seconds since the epoch;
* ``lat_deg``, ``lon_deg``: WGS-84 position of the observation;
* ``qnh_hpa``: sea-level pressure, 900-1100 hPa;
* ``temperature_deviation_k`` (ISA+dT, -60..60 K), or instead ``temperature_c`` with the
  station's ``elevation_m`` (dT = T - (15 - 6.5 K/km x elevation));
* optionally ``geoid_undulation_m`` (N, height of the geoid above the ellipsoid, default 0).

A row that cannot be used is left out with a reason (``MetTable.rejects``), as for any input.
The weather at an encounter is a Gaussian-weighted mean of the observations, with length
``met_length_km`` and time ``met_hours`` scales (``[heights]``); an encounter farther than
three scales from every observation keeps the standard-atmosphere prior.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import polars as pl

from pipeline import atmosphere

REQUIRED = ("time", "lat_deg", "lon_deg", "qnh_hpa")
EARTH_RADIUS_M = 6_371_000.0
QNH_LIMITS_HPA = (900.0, 1100.0)
DT_LIMITS_K = (-60.0, 60.0)


class MetError(ValueError):
    """A weather table that cannot be used at all; the message says what to fix."""


@dataclass(frozen=True)
class Weather:
    """The weather at one place and time: QNH (hPa), ISA+dT (K), geoid undulation N (m)."""
    qnh_hpa: float = atmosphere.P0_HPA
    temperature_deviation_k: float = 0.0
    geoid_undulation_m: float = 0.0

    def height_offsets_m(self, pressure_altitude_m: np.ndarray) -> np.ndarray:
        """True height minus pressure altitude (m) of aircraft reporting these altitudes."""
        h = np.asarray(pressure_altitude_m, float)
        return atmosphere.true_height_m(h, self.temperature_deviation_k, self.qnh_hpa, self.geoid_undulation_m) - h


@dataclass(frozen=True)
class MetTable:
    """Usable weather observations (arrays of equal length) and the rows left out."""
    time_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    qnh_hpa: np.ndarray
    temperature_deviation_k: np.ndarray
    geoid_undulation_m: np.ndarray
    length_m: float = 150_000.0
    time_scale_s: float = 5400.0
    source: str = ""
    rejects: pl.DataFrame = field(default_factory=pl.DataFrame)  # line, reason

    @property
    def n(self) -> int:
        """Number of usable observations."""
        return int(self.time_s.size)

    def at(self, time_s: float, lat_deg: float, lon_deg: float) -> Weather | None:
        """The weather at one place and time (Gaussian-weighted mean of the observations), or
        None when every observation is more than three scales away."""
        lat0, lat1 = np.radians(lat_deg), np.radians(self.lat_deg)
        cos_c = np.sin(lat0) * np.sin(lat1) + np.cos(lat0) * np.cos(lat1) * np.cos(np.radians(self.lon_deg - lon_deg))
        d = EARTH_RADIUS_M * np.arccos(np.clip(cos_c, -1.0, 1.0))
        z2 = (d / self.length_m) ** 2 + ((self.time_s - time_s) / self.time_scale_s) ** 2
        if self.n == 0 or z2.min() > 9.0:
            return None
        w = np.exp(-0.5 * (z2 - z2.min()))
        w /= w.sum()
        return Weather(float(w @ self.qnh_hpa), float(w @ self.temperature_deviation_k), float(w @ self.geoid_undulation_m))


def _read_frame(path: Path) -> pl.DataFrame:
    """The file's columns as text (CSV) or as stored (Parquet)."""
    if not path.is_file():
        raise MetError(f"weather table {path}: no such file (give a CSV or Parquet file; README, 'Weather prior')")
    try:
        if path.read_bytes()[:4] == b"PAR1":
            return pl.read_parquet(path)
        return pl.read_csv(path, infer_schema=False)
    except (pl.exceptions.PolarsError, OSError) as exc:
        raise MetError(f"weather table {path}: cannot be read as CSV or Parquet ({exc})") from None


def parse_met(raw: pl.DataFrame, source: str = "weather table", length_km: float = 150.0,
              hours: float = 1.5) -> MetTable:
    """Validate observations: each row used or left out with a reason (line numbers from 2, the
    header being line 1)."""
    from pipeline.ingest import parse_time  # the one parser of input times

    raw = raw.rename({c: c.strip() for c in raw.columns})
    missing = [c for c in REQUIRED if c not in raw.columns]
    has_dt = "temperature_deviation_k" in raw.columns
    if not has_dt and not {"temperature_c", "elevation_m"} <= set(raw.columns):
        missing.append("temperature_deviation_k (or temperature_c and elevation_m)")
    if missing:
        raise MetError(f"{source}: lacks column(s) {', '.join(missing)} (has: {', '.join(raw.columns) or 'none'})")
    text = raw.with_columns(pl.all().cast(pl.Utf8))
    num = lambda c: pl.col(c).str.strip_chars().cast(pl.Float64, strict=False)  # noqa: E731
    dt = num("temperature_deviation_k") if has_dt else num("temperature_c") - (15.0 - 0.0065 * num("elevation_m"))
    geoid = num("geoid_undulation_m") if "geoid_undulation_m" in raw.columns else pl.lit(0.0)
    df = text.select(
        (pl.int_range(pl.len()) + 2).alias("line"),
        (parse_time(pl.col("time")).dt.epoch("us") / 1e6).alias("time_s"),
        num("lat_deg").alias("lat"), num("lon_deg").alias("lon"), num("qnh_hpa").alias("qnh"),
        dt.alias("dt"), geoid.fill_null(0.0).alias("geoid"),
    )
    checks = [
        (pl.col("time_s").is_null(), "time is not ISO 8601 or seconds since the epoch"),
        (~pl.col("lat").is_between(-90, 90) | pl.col("lat").is_null(), "lat_deg is not a latitude (-90..90)"),
        (~pl.col("lon").is_between(-180, 180) | pl.col("lon").is_null(), "lon_deg is not a longitude (-180..180)"),
        (~pl.col("qnh").is_between(*QNH_LIMITS_HPA) | pl.col("qnh").is_null(),
         f"qnh_hpa is not a sea-level pressure ({QNH_LIMITS_HPA[0]:.0f}-{QNH_LIMITS_HPA[1]:.0f} hPa)"),
        (~pl.col("dt").is_between(*DT_LIMITS_K) | pl.col("dt").is_null(),
         "temperature deviation from ISA is missing or beyond +-60 K"),
        (~pl.col("geoid").is_between(-120, 120), "geoid_undulation_m beyond +-120 m"),
    ]
    reason = pl.concat_str([pl.when(c).then(pl.lit(r)) for c, r in checks], separator="; ", ignore_nulls=True)
    df = df.with_columns(reason.alias("reason"))
    bad = df.filter(pl.col("reason") != "")
    good = df.filter(pl.col("reason") == "")
    return MetTable(
        good["time_s"].to_numpy(), good["lat"].to_numpy(), good["lon"].to_numpy(), good["qnh"].to_numpy(),
        good["dt"].to_numpy(), good["geoid"].to_numpy(), length_km * 1000.0, hours * 3600.0, source,
        bad.select("line", "reason"),
    )


@lru_cache(maxsize=4)
def _read_cached(path: str, mtime_ns: int, length_km: float, hours: float) -> MetTable:
    return parse_met(_read_frame(Path(path)), f"weather table {path}", length_km, hours)


def read_met(path: str | Path, length_km: float = 150.0, hours: float = 1.5) -> MetTable:
    """Read and validate a weather table (cached by path and modification time)."""
    p = Path(path)
    if not p.is_file():
        _read_frame(p)  # raises the one-line error
    table = _read_cached(str(p.resolve()), p.stat().st_mtime_ns, length_km, hours)
    if table.n == 0:
        first = table.rejects["reason"][0] if table.rejects.height else "no rows"
        raise MetError(f"{table.source}: no usable observation ({table.rejects.height} row(s) left out; first: {first})")
    return table


def beyond_reach(met: MetTable, spans: pl.DataFrame) -> np.ndarray:
    """Per encounter of ``spans`` (mean_time_s, mean_lat_deg, mean_lon_deg): whether every observation
    lies beyond three scales, so that its height prior stays the standard atmosphere's."""
    return np.array([met.at(t, lat, lon) is None for t, lat, lon in
                     spans.select("mean_time_s", "mean_lat_deg", "mean_lon_deg").iter_rows()], dtype=bool)


def reach_warning(met: MetTable, spans: pl.DataFrame) -> str | None:
    """The version's line on the encounters of ``spans`` beyond the table's reach; None if none is."""
    far = beyond_reach(met, spans)
    if not far.any():
        return None
    return (f"{int(far.sum())} of {far.size} encounter(s) lay beyond the reach of {met.source} (farther than "
            f"{3 * met.length_m / 1000:,.0f} km and {3 * met.time_scale_s / 3600:g} h from every observation): "
            "their height priors are centred on the standard atmosphere")


def prior_offsets_m(met: MetTable | None, time_s: np.ndarray, lat_deg: float, lon_deg: float,
                    pressure_altitude_m: np.ndarray) -> np.ndarray | None:
    """Per plot of one encounter (mean position ``lat_deg``, ``lon_deg``): the height offset the
    weather predicts at its reported altitude; None without a table or out of its reach."""
    if met is None:
        return None
    weather = met.at(float(np.mean(time_s)), lat_deg, lon_deg)
    return None if weather is None else weather.height_offsets_m(pressure_altitude_m)
