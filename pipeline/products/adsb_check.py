"""The independent check of a version against ADS-B: radar plots before and after correction against
the time-aligned ADS-B positions of the same aircraft, and the fitted height offsets against ADS-B's
geometric height minus flight level.

No estimator reads ADS-B (radar-only is the point); this is where it is used, and only here.

- **Quality filter** (``[adsb_check]``): a report is used when it is airborne (I021/040 GBS
  clear), has a position, and its quality meets the thresholds: edition 2.x NACp >= ``min_nacp``,
  NIC >= ``min_nic``, SIL >= ``min_sil``; editions 0.2x (NUCp only) NUCp >= ``min_nucp``.
- **Time alignment**: a plot of a Mode S aircraft gets the ADS-B position of the same address at
  the plot's time stamp, interpolated linearly (in ECEF) between the usable reports just before
  and just after it, when they are at most ``max_gap_s`` apart. The ADS-B time is the time of
  applicability (I021/071); an aircraft's uncompensated latency is part of what the check sees.
- **Residuals**, per plot: measured slant range minus the ADS-B position's slant range from the
  radar, measured azimuth minus its azimuth (wrapped to (-180, 180]). *Before*: the plot as
  measured. *After*: the plot corrected by the version (its time too, where the version has time
  biases), against ADS-B at the corrected time. Per radar: mean, median, sd and RMS, with
  residuals further than ``outlier_sd`` robust sds (1.4826 MAD) from the median left out and
  counted; the mean's standard error comes from the spread of the aircraft's own means (ADS-B
  errors are correlated along a flight, so plots are not independent).
- **Height check**: per encounter of the version's ``height_offsets``, at each of its plots the
  ADS-B offset of its aircraft, ``geometric height - 100 ft x flight level`` (metres, I021/140 and
  I021/145, interpolated between the usable reports that carry both), against the fitted one at
  the plot's reported altitude (``offset + slope (h - h_ref) / 1000``): the same sampling as the
  fit, since the true offset varies along a flight (QNH over the area). Their mean difference per
  encounter, in metres and in the encounter's own sd.

The maths take and return frames; ``check_version`` at the end is the one function that reads
the warehouse.
"""

from __future__ import annotations

import html
import math
import warnings
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline import geometry
from pipeline.sites import Site


@dataclass(frozen=True)
class QualityFilter:
    """Which ADS-B reports the check uses (``[adsb_check]``)."""

    min_nacp: int
    min_nic: int
    min_sil: int
    min_nucp: int

    def describe(self) -> str:
        """The filter in one line, as the report states it."""
        return (f"airborne reports with a position; edition 2.x: NACp >= {self.min_nacp}, NIC >= {self.min_nic}, "
                f"SIL >= {self.min_sil}; editions 0.2x: NUCp >= {self.min_nucp}")


def usable_reports(reports: pl.DataFrame, quality: QualityFilter) -> pl.DataFrame:
    """The reports that pass the filter (reports: address, time_s, lat_deg, lon_deg, nucp_nic, nacp, sil,
    ground, and any other columns), with their ECEF position (x_m, y_m, z_m) from WGS-84 at the
    geometric height (the reported position's height; when I021/140 is absent, the flight level: the
    slant range changes by about sin(elevation) of the difference, centimetres to metres)."""
    new = pl.col("nacp").is_not_null() & (pl.col("nacp") >= 0)
    good = pl.when(new).then((pl.col("nacp") >= quality.min_nacp) & (pl.col("nucp_nic") >= quality.min_nic)
                             & (pl.col("sil") >= quality.min_sil)).otherwise(pl.col("nucp_nic") >= quality.min_nucp)
    kept = reports.filter(good.fill_null(False) & ~pl.col("ground").fill_null(False)
                          & pl.col("lat_deg").is_not_null() & pl.col("lon_deg").is_not_null())
    h_ft = kept["geometric_height_ft"].fill_null(kept["flight_level"] * 100.0).fill_null(0.0).to_numpy()
    ecef = geometry.geodetic_to_ecef(kept["lat_deg"].to_numpy(), kept["lon_deg"].to_numpy(), h_ft * geometry.FT_TO_M)
    return kept.with_columns(pl.Series("x_m", ecef[:, 0]), pl.Series("y_m", ecef[:, 1]), pl.Series("z_m", ecef[:, 2]))


def interpolated(left: pl.DataFrame, reports: pl.DataFrame, columns: tuple[str, ...], max_gap_s: float) -> pl.DataFrame:
    """``left`` (row, address, time_s, ...) with ``columns`` of ``reports`` (address, time_s, ...) of
    the same address interpolated linearly to time_s between the report just before and just after
    it, and ``adsb_span_s`` (their distance in time); rows without such a pair at most ``max_gap_s``
    apart are left out. Each interpolated column keeps its name; ``<column>_rate`` is its change per
    second between the two reports (NaN where they share a time)."""
    key = pl.col("address").str.to_integer(base=16, strict=False).alias("_key")  # sorting integers, not text
    right = reports.select(key, pl.col("time_s").alias("t_adsb"), *columns).drop_nulls("_key").sort("_key", "t_adsb")
    left = left.filter(pl.col("address").is_not_null()).with_columns(key).drop_nulls("_key").sort("_key", "time_s")
    # both sides sorted by (address, time): in time within each address, as the join needs (polars
    # cannot check that with groups and warns)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Sortedness of columns cannot be checked")
        before = left.join_asof(right, left_on="time_s", right_on="t_adsb", by="_key", strategy="backward")
        after = left.select("row", "_key", "time_s").join_asof(right, left_on="time_s", right_on="t_adsb",
                                                              by="_key", strategy="forward")
    later = after.select("row", *(pl.col(c).alias(c + "_1") for c in ("t_adsb", *columns)))
    both = before.join(later, on="row").filter(
        pl.col("t_adsb").is_not_null() & pl.col("t_adsb_1").is_not_null() & (pl.col("t_adsb_1") - pl.col("t_adsb") <= max_gap_s))
    span = (both["t_adsb_1"] - both["t_adsb"]).to_numpy()
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(span > 0, (both["time_s"].to_numpy() - both["t_adsb"].to_numpy()) / span, 0.0)
        values = {}
        for c in columns:
            v0, v1 = both[c].to_numpy(), both[c + "_1"].to_numpy()
            values[c] = v0 * (1 - w) + v1 * w
            values[c + "_rate"] = np.where(span > 0, (v1 - v0) / span, np.nan)
    return both.drop("_key", "t_adsb", "t_adsb_1", *columns, *(c + "_1" for c in columns)).with_columns(
        pl.Series("adsb_span_s", span), *(pl.Series(k, v) for k, v in values.items()))


def aligned(plots: pl.DataFrame, usable: pl.DataFrame, max_gap_s: float) -> pl.DataFrame:
    """plots (row, address, time_s, ...) with the ADS-B position of the same address at time_s
    (adsb_x_m, adsb_y_m, adsb_z_m: ECEF), interpolated between the usable reports just before and
    after (``interpolated``), and the ADS-B velocity between the two (adsb_vx_mps, adsb_vy_mps,
    adsb_vz_mps; NaN where they share a time)."""
    got = interpolated(plots, usable, ("x_m", "y_m", "z_m"), max_gap_s)
    return got.rename({"x_m": "adsb_x_m", "y_m": "adsb_y_m", "z_m": "adsb_z_m", "x_m_rate": "adsb_vx_mps",
                       "y_m_rate": "adsb_vy_mps", "z_m_rate": "adsb_vz_mps"})


def residuals(matched: pl.DataFrame, sites: list[Site]) -> pl.DataFrame:
    """matched (``aligned``'s output: radar, range_m, azimuth_deg, the ADS-B position and velocity)
    with range_residual_m (measured minus ADS-B slant range), azimuth_residual_deg (wrapped to
    (-180, 180]) and the ADS-B track's range_rate_mps and azimuth_rate_deg_s as this radar sees it."""
    by_id = {s.id: s for s in sites}
    n = matched.height
    rng, az, rng1, az1 = (np.full(n, np.nan) for _ in range(4))
    radar = matched["radar"].to_numpy()
    ecef = matched.select("adsb_x_m", "adsb_y_m", "adsb_z_m").to_numpy()
    ahead = ecef + matched.select("adsb_vx_mps", "adsb_vy_mps", "adsb_vz_mps").to_numpy()  # one second on
    for rid in np.unique(radar):
        sel = radar == rid
        frame = by_id[rid].frame
        rng[sel], az[sel], _ = geometry.ecef_to_plot(frame.origin_ecef, frame.rotation, ecef[sel])
        rng1[sel], az1[sel], _ = geometry.ecef_to_plot(frame.origin_ecef, frame.rotation, np.nan_to_num(ahead[sel]))
    still = ~np.isfinite(ahead).all(axis=1)
    return matched.with_columns(
        pl.Series("range_residual_m", matched["range_m"].to_numpy() - rng),
        pl.Series("azimuth_residual_deg", geometry.wrap_difference_deg(matched["azimuth_deg"].to_numpy() - az)),
        pl.Series("range_rate_mps", np.where(still, np.nan, rng1 - rng)),
        pl.Series("azimuth_rate_deg_s", np.where(still, np.nan, geometry.wrap_difference_deg(az1 - az))),
    )


def _stats(values: np.ndarray, aircraft: np.ndarray, outlier_sd: float) -> dict:
    if values.size == 0:
        return {"n": 0}
    keep, _ = _inliers(values, outlier_sd)
    v, who = values[keep], aircraft[keep]
    means = pl.DataFrame({"a": who, "v": v}).group_by("a", maintain_order=True).agg(pl.col("v").mean())["v"].to_numpy()
    se = float(np.std(means, ddof=1) / np.sqrt(means.size)) if means.size > 1 else math.nan
    return {"n": int(v.size), "n_outliers": int((~keep).sum()), "n_aircraft": int(means.size), "mean": float(v.mean()),
            "mean_se": se, "median": float(np.median(v)), "sd": float(v.std(ddof=1)) if v.size > 1 else math.nan,
            "rms": float(np.sqrt(np.mean(v ** 2)))}


def _inliers(values: np.ndarray, outlier_sd: float) -> tuple[np.ndarray, float]:
    median = np.median(values)
    sd = 1.4826 * float(np.median(np.abs(values - median)))
    return (np.abs(values - median) <= outlier_sd * sd if sd > 0 else np.ones(values.size, bool)), sd


def offset_fit(g: pl.DataFrame, outlier_sd: float) -> dict:
    """One radar's residuals (``residuals``' columns) as constant offsets plus a time offset: weighted
    least squares of ``range_residual = a_range + tau range_rate`` and ``azimuth_residual = a_azimuth
    + tau azimuth_rate`` with one ``tau`` (s): the ADS-B positions' lag behind the radar's time stamps
    (the aircraft's uncompensated ADS-B latency minus the radar's time bias), which a plain mean
    mistakes for a range or azimuth offset when the traffic has a net radial or tangential motion.
    Weights: the robust sds; outliers as in ``_stats``. Standard errors clustered by aircraft."""
    g = g.filter(pl.col("range_rate_mps").is_not_nan() & pl.col("azimuth_rate_deg_s").is_not_nan())
    if g.height < 10:
        return {}
    r, a = g["range_residual_m"].to_numpy(), g["azimuth_residual_deg"].to_numpy()
    keep_r, sd_r = _inliers(r, outlier_sd)
    keep_a, sd_a = _inliers(a, outlier_sd)
    keep = keep_r & keep_a
    who = g["address"].str.to_integer(base=16, strict=False).fill_null(-1).to_numpy()
    r, a, who = r[keep], a[keep], who[keep]
    rr, ar = g["range_rate_mps"].to_numpy()[keep], g["azimuth_rate_deg_s"].to_numpy()[keep]
    m = r.size
    sd_r, sd_a = max(sd_r, 1e-9), max(sd_a, 1e-12)
    x = np.zeros((2 * m, 3))
    x[:m, 0], x[m:, 1], x[:m, 2], x[m:, 2] = 1.0 / sd_r, 1.0 / sd_a, rr / sd_r, ar / sd_a
    y = np.r_[r / sd_r, a / sd_a]
    bread = np.linalg.inv(x.T @ x)
    beta = bread @ x.T @ y
    e = y - x @ beta
    _, groups = np.unique(np.r_[who, who], return_inverse=True)
    scores = np.stack([np.bincount(groups.ravel(), weights=x[:, j] * e) for j in range(3)], axis=1)  # X_g' e_g per aircraft
    meat = scores.T @ scores
    se = np.sqrt(np.diag(bread @ meat @ bread))
    return {"n": int(m), "range_offset_m": float(beta[0]), "range_offset_se_m": float(se[0]),
            "azimuth_offset_deg": float(beta[1]), "azimuth_offset_se_deg": float(se[1]),
            "time_offset_s": float(beta[2]), "time_offset_se_s": float(se[2])}


def residual_summary(res: pl.DataFrame, outlier_sd: float) -> list[dict]:
    """Per radar: the range (m) and azimuth (deg) residual statistics (``_stats``) and the offsets
    with the time offset fitted (``offset_fit``), one dict per radar."""
    out = []
    for rid in sorted(res["radar"].unique().to_list()):
        g = res.filter(pl.col("radar") == rid)
        who = g["address"].str.to_integer(base=16, strict=False).fill_null(-1).to_numpy()  # aircraft as integers
        out.append({"radar": rid, "range_m": _stats(g["range_residual_m"].to_numpy(), who, outlier_sd),
                    "azimuth_deg": _stats(g["azimuth_residual_deg"].to_numpy(), who, outlier_sd),
                    "offsets": offset_fit(g, outlier_sd)})
    return out


def height_check(usable: pl.DataFrame, offsets: pl.DataFrame, encounter_plots: pl.DataFrame, encounters: pl.DataFrame,
                 max_gap_s: float) -> pl.DataFrame:
    """Per encounter of ``offsets`` (height_offsets rows) of a Mode S aircraft (``encounters``:
    encounter_id, aircraft_key "S:<address>"): at each of its plots (``encounter_plots``:
    encounter_id, time_s, height_m the reported altitude), the ADS-B offset of the same address
    (geometric height minus 100 ft x flight level, m, interpolated between its usable reports that
    carry both) against the fitted one (``offset + slope (h - h_ref) / 1000``), so that both are
    sampled as the fit was. Columns: n_plots, adsb_offset_m, fitted_offset_m (means over the
    plots), difference_m (fitted minus ADS-B), offset_sd_m, difference_sd (difference / offset_sd_m)."""
    keys = (encounters.filter(pl.col("aircraft_key").str.starts_with("S:"))
            .select("encounter_id", pl.col("aircraft_key").str.slice(2).alias("address")).unique())
    fit = offsets.select("encounter_id", "offset_m", "offset_sd_m", pl.col("slope_m_per_km").fill_null(0.0),
                         (pl.col("reported_altitude_ft") * geometry.FT_TO_M).alias("h_ref_m"))
    plots = (encounter_plots.select("encounter_id", "time_s", "height_m").join(fit, on="encounter_id").join(keys, on="encounter_id")
             .with_row_index("row"))
    reports = usable.filter(pl.col("geometric_height_ft").is_not_null() & pl.col("flight_level").is_not_null()).select(
        "address", "time_s", ((pl.col("geometric_height_ft") - pl.col("flight_level") * 100.0) * geometry.FT_TO_M).alias("observed_m"))
    both = interpolated(plots, reports, ("observed_m",), max_gap_s).with_columns(
        (pl.col("offset_m") + pl.col("slope_m_per_km") * (pl.col("height_m") - pl.col("h_ref_m")) / 1000.0).alias("fitted_m"))
    per = both.group_by("encounter_id").agg(
        pl.len().alias("n_plots"), pl.col("observed_m").mean().alias("adsb_offset_m"),
        pl.col("fitted_m").mean().alias("fitted_offset_m"), pl.col("offset_sd_m").first())
    return per.with_columns((pl.col("fitted_offset_m") - pl.col("adsb_offset_m")).alias("difference_m")).with_columns(
        (pl.col("difference_m") / pl.col("offset_sd_m")).alias("difference_sd")).sort("encounter_id")


def height_summary(per_encounter: pl.DataFrame) -> dict:
    """The height check in a few figures: encounters, median and RMS difference (m), RMS of difference / sd."""
    if per_encounter.height == 0:
        return {"n_encounters": 0}
    d = per_encounter["difference_m"].to_numpy()
    z = per_encounter["difference_sd"].to_numpy()
    return {"n_encounters": per_encounter.height, "n_plots": int(per_encounter["n_plots"].sum()),
            "mean_adsb_offset_m": float(per_encounter["adsb_offset_m"].mean()),
            "mean_difference_m": float(d.mean()), "median_abs_difference_m": float(np.median(np.abs(d))),
            "rms_difference_m": float(np.sqrt(np.mean(d ** 2))), "rms_difference_sd": float(np.sqrt(np.mean(z ** 2))),
            "within_2_sd": float(np.mean(np.abs(z) <= 2.0))}


def check(plots: pl.DataFrame, corrected: pl.DataFrame, reports: pl.DataFrame, sites: list[Site], quality: QualityFilter,
          max_gap_s: float, outlier_sd: float, offsets: pl.DataFrame | None = None,
          encounter_plots: pl.DataFrame | None = None, encounters: pl.DataFrame | None = None) -> dict:
    """The whole check as a JSON-ready dict. plots: row, radar, address, time_s, range_m, azimuth_deg
    as measured (the plots of aircraft that have ADS-B reports); corrected: the same rows (row)
    corrected by the version (time_s, range_m, azimuth_deg); reports: adsb_reports rows (time as
    time_s); for the height check, the version's height_offsets rows, its encounter_plots
    (encounter_id, time_s, height_m) and encounters (encounter_id, aircraft_key)."""
    usable = usable_reports(reports, quality)
    res = {}
    for when, frame in (("before", plots), ("after", corrected)):
        res[when] = residuals(aligned(frame, usable, max_gap_s), sites)
    before = {r["radar"]: r for r in residual_summary(res["before"], outlier_sd)}
    after = {r["radar"]: r for r in residual_summary(res["after"], outlier_sd)}
    per_radar = [{"radar": rid, "before": before[rid], "after": after.get(rid)} for rid in sorted(before)]
    out = {"quality_filter": quality.describe(), "n_reports": reports.height, "n_usable_reports": usable.height,
           "n_aircraft": int(usable["address"].n_unique()), "max_gap_s": max_gap_s, "outlier_sd": outlier_sd,
           "n_plots_of_adsb_aircraft": int(plots["address"].is_not_null().sum()), "n_plots_matched": res["before"].height,
           "per_radar": per_radar}
    if offsets is not None and offsets.height and encounters is not None:
        per = height_check(usable, offsets, encounter_plots, encounters, max_gap_s)
        out["height_check"] = height_summary(per)
        out["height_check_per_encounter"] = per.to_dicts()
    return out


def adsb_html(figures: dict | None, heading: bool = True) -> str:
    """The report's ADS-B section (empty without ADS-B); ``heading``: with its own h2 title."""
    if not figures:
        return ""
    rows = []
    for r in figures["per_radar"]:
        b, a = r["before"], r["after"] or {}
        ob, oa = b.get("offsets") or {}, a.get("offsets") or {}
        cells = [html.escape(r["radar"]), f"{b['range_m']['n']:,}",
                 _fmt(b["range_m"], "mean", ".1f"), _fmt(a.get("range_m", {}), "mean", ".1f"),
                 _pm(ob, "range_offset_m", ".1f"), _pm(oa, "range_offset_m", ".1f"), _fmt(a.get("range_m", {}), "sd", ".1f"),
                 _fmt(b["azimuth_deg"], "mean", ".4f"), _fmt(a.get("azimuth_deg", {}), "mean", ".4f"),
                 _pm(ob, "azimuth_offset_deg", ".4f"), _pm(oa, "azimuth_offset_deg", ".4f"),
                 _fmt(a.get("azimuth_deg", {}), "sd", ".4f"), _pm(oa, "time_offset_s", ".3f")]
        rows.append("<tr>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    table = ("<table><tr><th rowspan=2>radar</th><th rowspan=2>plots matched</th><th colspan=5>range residual, m</th>"
             "<th colspan=5>azimuth residual, deg</th><th rowspan=2>ADS-B lag behind the radar's time stamps (after), s</th></tr>"
             "<tr>" + "<th>mean before</th><th>mean after</th><th>offset before</th><th>offset after</th><th>sd after</th>" * 2
             + "</tr>" + "".join(rows) + "</table>")
    text = ("<h2>Independent check against ADS-B</h2>" if heading else "") + (f"<p>Radar plots of Mode S aircraft against the time-aligned ADS-B "
            f"positions of the same address (interpolated between reports at most {figures['max_gap_s']:g} s apart): "
            f"{figures['n_plots_matched']:,} of {figures['n_plots_of_adsb_aircraft']:,} plots of aircraft with ADS-B reports matched, "
            f"{figures['n_usable_reports']:,} of {figures['n_reports']:,} reports used ({figures['n_aircraft']} aircraft). "
            f"Quality filter: {html.escape(figures['quality_filter'])}. Residual = radar minus ADS-B; residuals beyond "
            f"{figures['outlier_sd']:g} robust sds of the median left out. <i>Offset</i>: the constant part with a time "
            f"offset fitted beside it (the ADS-B positions' lag behind the radar's time stamps: the aircraft's uncompensated "
            f"latency minus the radar's time bias), which a plain mean takes for a range or azimuth error when the traffic "
            f"moves on average away from or round a radar; ± its standard error (clustered by aircraft). "
            f"ADS-B is not used by any estimator.</p>{table}")
    h = figures.get("height_check")
    if h and h.get("n_encounters"):
        text += (f"<h3>Height check</h3><p>ADS-B geometric height minus flight level against the fitted height offsets: "
                 f"{h['n_encounters']} encounters ({h['n_plots']:,} plots), mean ADS-B offset {h['mean_adsb_offset_m']:.0f} m; "
                 f"fitted minus ADS-B: mean {h['mean_difference_m']:.1f} m, median |difference| "
                 f"{h['median_abs_difference_m']:.1f} m, RMS {h['rms_difference_m']:.1f} m, RMS in the encounters' own sds "
                 f"{h['rms_difference_sd']:.2f} ({100 * h['within_2_sd']:.0f}% within 2 sd).</p>")
    return text


def _pm(fit: dict, key: str, spec: str) -> str:
    """A fitted value ± its standard error, or "-"."""
    if fit.get(key) is None:
        return "-"
    return f"{fit[key]:{spec}} ± {fit[_se_key(key)]:{spec}}"


def _se_key(key: str) -> str:
    head, unit = key.rsplit("_", 1)
    return f"{head}_se_{unit}"


def _fmt(stats: dict, key: str, spec: str) -> str:
    value = stats.get(key)
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def check_version(warehouse, config, version: int) -> dict | None:
    """The check of a published version on the warehouse's plots and ADS-B reports (None when it holds
    no ADS-B report). Reads the warehouse; the rest of this module is maths on frames."""
    from pipeline.run import corrected_frame

    (n,) = warehouse.query("SELECT count(*) AS n FROM adsb_reports").row(0)
    if n == 0:
        return None
    settings = config.adsb_check
    quality = QualityFilter(settings.min_nacp, settings.min_nic, settings.min_sil, settings.min_nucp)
    reports = warehouse.query(
        "SELECT address, epoch_us(time) / 1e6 AS time_s, lat_deg, lon_deg, geometric_height_ft, flight_level, nucp_nic, "
        "nacp, sil, ground FROM adsb_reports")
    plots = warehouse.query(
        "SELECT plot_id AS row, plot_id, radar, address, epoch_us(time) / 1e6 AS time_s, range_m, azimuth_deg, altitude_ft, "
        "height_m, east_m, north_m, up_m, lat_deg, lon_deg FROM plots "
        "WHERE height_m IS NOT NULL AND address IN (SELECT DISTINCT address FROM adsb_reports)")
    corrected = corrected_frame(plots, warehouse, config, version).select("row", "radar", "address", "time_s", "range_m",
                                                                          "azimuth_deg")
    offsets = warehouse.query("SELECT * FROM height_offsets WHERE version = ?", params=[int(version)])
    encounters = warehouse.query("SELECT DISTINCT encounter_id, aircraft_key FROM encounters")
    encounter_plots = warehouse.query("SELECT encounter_id, time_s, height_m FROM encounter_plots WHERE encounter_id IN "
                                      "(SELECT encounter_id FROM height_offsets WHERE version = ?)", params=[int(version)])
    out = check(plots.select("row", "radar", "address", "time_s", "range_m", "azimuth_deg"), corrected, reports,
                warehouse.read_sites(), quality, settings.max_gap_s, settings.outlier_sd, offsets, encounter_plots, encounters)
    out["version"] = int(version)
    return out
