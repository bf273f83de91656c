"""Applying a published version to plots: the exact inverse of the constants, or the field.

Pure: frames in, frames out. Constants (README, "Conventions"):
``true_range = (measured_range - range_bias_m) / (1 + range_gain_ppm 1e-6)``,
``true_azimuth = measured_azimuth - azimuth_bias_deg``, ``true_time = measured_time - time_bias_s``.
A field (nonparametric, time-robust) is a horizontal shift per radar and cell: the plot's
horizontal position minus the shift interpolated bilinearly between the centres of the
radar's supported cells (weights renormalised over the supported corners); a plot whose
own cell has no support for its radar is left as it was, with ``corrected = false``.
Corrected range and azimuth are recomputed from the corrected position.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline import geometry
from pipeline.grid import cell_index, parse_cells
from pipeline.sites import Site


def correct_constants(plots: pl.DataFrame, radar_bias: pl.DataFrame, sites: list[Site], frame: geometry.Frame) -> pl.DataFrame:
    """plots: radar, time_s, range_m, azimuth_deg, height_m (+ anything); returns them corrected, with positions."""
    rb = radar_bias.select(
        "radar",
        pl.col("range_bias_m").fill_null(0.0).alias("_r"),
        pl.col("range_gain_ppm").fill_null(0.0).alias("_g"),
        pl.col("azimuth_bias_deg").fill_null(0.0).alias("_a"),
        pl.col("time_bias_s").fill_null(0.0).alias("_t"),
    )
    df = plots.join(rb, on="radar", how="left").with_columns(pl.col("_r").is_not_null().alias("corrected"))
    df = df.with_columns(
        ((pl.col("range_m") - pl.col("_r").fill_null(0.0)) / (1 + pl.col("_g").fill_null(0.0) * 1e-6)).alias("range_m"),
        ((pl.col("azimuth_deg") - pl.col("_a").fill_null(0.0)) % 360.0).alias("azimuth_deg"),
        (pl.col("time_s") - pl.col("_t").fill_null(0.0)).alias("time_s"),
    ).drop("_r", "_g", "_a", "_t")
    return _place(df, sites, frame)


def _place(df: pl.DataFrame, sites: list[Site], frame: geometry.Frame) -> pl.DataFrame:
    by_id = {s.id: s for s in sites}
    east, north, up = (np.full(df.height, np.nan) for _ in range(3))
    lat, lon = np.full(df.height, np.nan), np.full(df.height, np.nan)
    for radar in df["radar"].unique().to_list():
        sel = (df["radar"] == radar).to_numpy()
        site = by_id[radar].frame
        ecef = geometry.plot_to_ecef(site.origin_ecef, site.rotation, df["range_m"].to_numpy()[sel],
                                     df["azimuth_deg"].to_numpy()[sel], df["height_m"].to_numpy()[sel])
        lat[sel], lon[sel], _ = geometry.ecef_to_geodetic(ecef)
        enu = frame.to_enu(ecef)
        east[sel], north[sel], up[sel] = enu[:, 0], enu[:, 1], enu[:, 2]
    return df.with_columns(
        pl.Series("lat_deg", lat), pl.Series("lon_deg", lon), pl.Series("east_m", east), pl.Series("north_m", north),
        pl.Series("up_m", up),
    )


def interpolate_shift(field: pl.DataFrame, radar: str, east: np.ndarray, north: np.ndarray, cell_size_m: float):
    """Bilinear shift (n, 2) between the radar's cell centres, and whether the plot's own cell is supported."""
    f = field.filter(pl.col("radar") == radar)
    cols, rows = parse_cells(f["cell"])
    if f.height == 0:
        return np.zeros((east.size, 2)), np.zeros(east.size, bool)
    c_min, r_min = cols.min() - 1, rows.min() - 1
    grid = np.zeros((cols.max() - c_min + 2, rows.max() - r_min + 2, 2))
    has = np.zeros(grid.shape[:2], bool)
    grid[cols - c_min, rows - r_min] = np.stack([f["shift_east_m"].to_numpy(), f["shift_north_m"].to_numpy()], 1)
    has[cols - c_min, rows - r_min] = True

    def lookup(c, r):
        inside = (c >= 0) & (c < has.shape[0]) & (r >= 0) & (r < has.shape[1])
        cc, rr = np.where(inside, c, 0), np.where(inside, r, 0)
        return np.where(inside[:, None], grid[cc, rr], 0.0), inside & has[cc, rr]

    u = east / cell_size_m - 0.5
    v = north / cell_size_m - 0.5
    c0, r0 = np.floor(u).astype(np.int64) - c_min, np.floor(v).astype(np.int64) - r_min
    fu, fv = u - np.floor(u), v - np.floor(v)
    shift = np.zeros((east.size, 2))
    weight = np.zeros(east.size)
    for dc, dr, w in ((0, 0, (1 - fu) * (1 - fv)), (1, 0, fu * (1 - fv)), (0, 1, (1 - fu) * fv), (1, 1, fu * fv)):
        value, present = lookup(c0 + dc, r0 + dr)
        shift += np.where(present, w, 0.0)[:, None] * value
        weight += np.where(present, w, 0.0)
    own_col, own_row = cell_index(east, north, cell_size_m)
    _, own = lookup(own_col - c_min, own_row - r_min)
    ok = own & (weight > 0)
    shift[ok] /= weight[ok, None]
    shift[~ok] = 0.0
    return shift, ok


def correct_field(plots: pl.DataFrame, field: pl.DataFrame, radar_bias: pl.DataFrame | None, sites: list[Site],
                  frame: geometry.Frame, cell_size_m: float) -> pl.DataFrame:
    """plots: radar, time_s, east_m, north_m, height_m (+ anything); the field's shift removed where supported."""
    east = plots["east_m"].to_numpy().copy()
    north = plots["north_m"].to_numpy().copy()
    corrected = np.zeros(plots.height, bool)
    for radar in plots["radar"].unique().to_list():
        sel = (plots["radar"] == radar).to_numpy()
        shift, ok = interpolate_shift(field, radar, east[sel], north[sel], cell_size_m)
        east[sel] -= shift[:, 0]
        north[sel] -= shift[:, 1]
        corrected[sel] = ok
    df = plots.with_columns(pl.Series("east_m", east), pl.Series("north_m", north), pl.Series("corrected", corrected))
    if radar_bias is not None and "time_bias_s" in radar_bias.columns:
        tau = radar_bias.select("radar", pl.col("time_bias_s").fill_null(0.0).alias("_t"))
        df = df.join(tau, on="radar", how="left").with_columns(
            (pl.col("time_s") - pl.col("_t").fill_null(0.0)).alias("time_s")).drop("_t")
    # range, azimuth and geodetic position of the corrected horizontal position at the reported height
    ecef = geometry.horizontal_to_ecef(frame, df["east_m"].to_numpy(), df["north_m"].to_numpy(), df["height_m"].to_numpy())
    lat, lon, _ = geometry.ecef_to_geodetic(ecef)
    rng, az = np.empty(df.height), np.empty(df.height)
    by_id = {s.id: s for s in sites}
    for radar in df["radar"].unique().to_list():
        sel = (df["radar"] == radar).to_numpy()
        site = by_id[radar].frame
        rng[sel], az[sel], _ = geometry.ecef_to_plot(site.origin_ecef, site.rotation, ecef[sel])
    return df.with_columns(
        pl.Series("range_m", rng), pl.Series("azimuth_deg", az), pl.Series("lat_deg", lat), pl.Series("lon_deg", lon),
        pl.Series("up_m", frame.to_enu(ecef)[:, 2]),
    )
