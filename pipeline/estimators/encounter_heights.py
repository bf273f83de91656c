"""Each encounter's fitted heights: the field estimators' height pass, its cache, the height_offsets rows.

Reported altitudes are pressure altitudes (README, "Heights"). The field estimators place
every plot at its encounter's fitted true height before they smooth tracks or fit segment
lines. The height unknowns of an encounter (``trajectory.HeightProfile``) come from one
linearised fit with the encounter's own constants free (``encounter_fit.fit_encounter``, compiled
unless ``parametric.compiled_fits = false``: ``height_batch.own_heights``);
both field estimators fit them with the same settings (``field_height_settings``), so the
first to run keeps them in the stage table ``encounter_heights`` and the next takes them
from there, encounter by encounter, as long as the encounter's plots and the settings are
the ones they were fitted from.

With ``heights.pooled_prior`` (the default) the field estimators place the plots at the
second pass of the pooled height prior (``pooled_heights``, applied by ``pooled``): each
encounter's offset held toward the leave-one-out mean of its neighbours' first-pass offsets.
The kept rows stay the first pass's; the second follows from them in closed form, each estimate.

``height_offset_rows`` makes the published ``height_offsets`` rows of any estimator from its
per-encounter heights (the parametric estimator's, fitted with the global constants, and
the field estimators' of this pass).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline import geometry
from pipeline.estimators.base import Prepare
from pipeline.estimators.encounter_fit import EncounterData, FitSettings, height_fit_settings
from pipeline.estimators.height_batch import OwnHeights, own_heights
from pipeline.estimators.measurement import NetworkGeometry
from pipeline.estimators.partitions import encounters_from_table
from pipeline.estimators.pooled_heights import PoolSettings, pooled_offsets, replace_prior
from pipeline.estimators.trajectory import HeightProfile
from pipeline.grid import cell_id_expr, cell_index_exprs

# the constants each encounter's height fit leaves free in the field estimators: what they allow to
# vary locally (a range error growing with range; an azimuth error) and the time stamps they do not trust
FIELD_HEIGHT_TERMS = ("range", "gain", "azimuth", "time")

# per encounter: its span, mean position and reported height (the height_offsets rows), and a
# checksum of its plots (whether heights fitted before are still those of its plots)
ENCOUNTER_SPANS_SQL = """
    SELECT encounter_id, min(time_s) AS time_from_s, max(time_s) AS time_to_s, avg(time_s) AS mean_time_s,
           avg(lat_deg) AS mean_lat_deg,
           avg(lon_deg) AS mean_lon_deg, avg(east_m) AS mean_east_m, avg(north_m) AS mean_north_m, count(*) AS n_plots,
           (bit_xor(hash(plot_id, time_s, range_m, azimuth_deg, east_m, north_m, height_m)) >> 1)::BIGINT AS plots_checksum
    FROM encounter_plots GROUP BY encounter_id
"""


@dataclass(frozen=True)
class FittedHeights:
    """One encounter's height unknowns: the profile (terms, the slope's origin), their values and
    covariance (metres, metres per km), and the prior mean they were fitted under (None: not known)."""
    encounter_id: str
    profile: HeightProfile
    values: np.ndarray
    cov: np.ndarray
    prior_mean: np.ndarray | None = None

    def correction_m(self, reported_height_m: np.ndarray) -> np.ndarray:
        """True height minus reported altitude at each of ``reported_height_m``."""
        return self.profile.basis(reported_height_m) @ self.values


def field_height_settings(config) -> FitSettings | None:
    """The one height fit of both field estimators (None when ``heights.terms`` is empty)."""
    return height_fit_settings(config, FIELD_HEIGHT_TERMS)


def settings_key(settings: FitSettings, geom: NetworkGeometry) -> str:
    """A hash of everything the fitted heights depend on besides the plots: the fit settings, the
    sites (their sigmas weight the fit, their altitude reference says which plots get height
    unknowns) and the weather table (its source and observations)."""
    fields = {k: v for k, v in settings.__dict__.items() if k != "met"}  # compiled too: ~1e-13 apart
    fields["sites"] = [list(geom.radars), geom.sigma_range_m.tolist(), geom.sigma_azimuth_deg.tolist(),
                       np.asarray(geom.geometric_heights).tolist(), np.asarray(geom.position).tolist()]
    met = settings.met
    if met is not None:
        fields["met"] = [met.source, met.length_m, met.time_scale_s, hashlib.sha256(np.concatenate(
            [met.time_s, met.lat_deg, met.lon_deg, met.qnh_hpa, met.temperature_deviation_k, met.geoid_undulation_m]
        ).tobytes()).hexdigest()]
    return hashlib.sha256(json.dumps(fields, sort_keys=True, default=str).encode()).hexdigest()[:16]


def fit_heights(encounters: list[EncounterData], geom: NetworkGeometry, settings: FitSettings,
                skip: frozenset[str] = frozenset()) -> list[dict]:
    """One encounter_plots partition, split into encounters (``partitions.encounters_from_table``):
    each encounter's height unknowns (except those in ``skip``), from one linearised fit at zero
    biases with the encounter's own constants free under their weak priors, as ``encounter_heights``
    rows (without the key columns): ``heights_row``."""
    encounters = [d for d in encounters if d.encounter_id not in skip]
    fits = own_heights(encounters, geom, settings) if encounters else []  # compiled or plain: settings.compiled
    return [row for row in (heights_row(d.encounter_id, f) for d, f in zip(encounters, fits)) if row is not None]


def heights_row(encounter_id: str, fit: OwnHeights) -> dict | None:
    """An ``encounter_heights`` row (without the key columns) of one encounter's fitted heights; None
    without height unknowns. Their covariance, with the own constants free: the heights' covariance
    given the constants plus the constants' own covariance carried through the heights' dependence
    on them; in units of the site sigmas (not scaled by the fit's residuals, which at zero biases
    hold the biases)."""
    h = fit.heights
    if h.own.size == 0:
        return None
    cov = h.cov + h.gain @ fit.own_cov @ h.gain.T
    return {"encounter_id": encounter_id, "reference_m": fit.model.heights.reference_m, "values": h.own.tolist(),
            "cov": (0.5 * (cov + cov.T)).ravel().tolist(), "prior_mean": fit.model.height_prior_mean.tolist()}


@dataclass
class HeightCache:
    """What ``encounter_heights`` keeps for one estimate's settings: the encounters' spans
    (``ENCOUNTER_SPANS_SQL``), the kept rows and those of them still valid (same settings key,
    plot count and checksum)."""
    settings: FitSettings
    key: str
    spans: pl.DataFrame
    kept: pl.DataFrame
    same: pl.DataFrame

    @classmethod
    def read(cls, source, settings: FitSettings, kept: pl.DataFrame | None = None) -> "HeightCache":
        """The kept heights of ``source`` (the estimator's PartSource) for ``settings`` (``kept``: the
        ``encounter_heights`` rows, if read already)."""
        key = settings_key(settings, source.geometry)
        spans = source.query(ENCOUNTER_SPANS_SQL)
        kept = _kept(source) if kept is None else kept
        same = kept.filter(pl.col("settings_key") == key).join(
            spans.select("encounter_id", "n_plots", "plots_checksum"), on=["encounter_id", "n_plots", "plots_checksum"],
            how="semi")
        return cls(settings, key, spans, kept, same)

    @property
    def valid_ids(self) -> frozenset[str]:
        """The encounters whose kept heights hold."""
        return frozenset(self.same["encounter_id"].to_list())

    @property
    def complete(self) -> bool:
        """Every encounter of the plots has kept heights."""
        return set(self.spans["encounter_id"].to_list()) <= self.valid_ids

    def known(self) -> dict[str, np.ndarray]:
        """The valid kept heights' values, by encounter id (``at_fitted_heights``'s ``known``)."""
        return {e: np.array(v) for e, v in zip(self.same["encounter_id"].to_list(), self.same["values"].to_list())}

    def add(self, source, new: list[dict]) -> tuple[dict[str, FittedHeights], int]:
        """Keep the heights fitted now (``heights_row`` rows, written to ``encounter_heights`` with the
        kept ones); every encounter's heights by encounter id, and how many were fitted now."""
        same = self.same
        if new:
            fresh = pl.DataFrame(new, schema={"encounter_id": pl.Utf8, "reference_m": pl.Float64,
                                              "values": pl.List(pl.Float64), "cov": pl.List(pl.Float64),
                                              "prior_mean": pl.List(pl.Float64)})
            fresh = fresh.join(self.spans.select("encounter_id", "n_plots", "plots_checksum"), on="encounter_id",
                               how="left").with_columns(pl.lit(self.key).alias("settings_key"))
            # other settings' rows only for the encounters still there: a nightly weather table changes
            # the key every night, and the table holds at most one row per key for the window's encounters
            wanted = sorted(set(self.spans["encounter_id"].to_list()))
            kept = self.kept
            others = kept.filter((pl.col("settings_key") != self.key) & pl.col("encounter_id").is_in(wanted))
            table = pl.concat([others, same, fresh.select(kept.columns)], how="vertical")
            source.write_stage("encounter_heights", table.to_arrow())
            same = pl.concat([same, fresh.select(kept.columns)])
        return fitted_from_rows(same.iter_rows(named=True), self.settings), len(new)


def fitted_from_rows(rows, settings: FitSettings) -> dict[str, FittedHeights]:
    """``encounter_heights`` rows (dicts: encounter_id, reference_m, values, cov, prior_mean) of
    ``settings``' height unknowns as FittedHeights, by encounter id."""
    terms = tuple(settings.height_terms)
    out = {}
    for row in rows:
        profile = HeightProfile.of(terms, np.array([row["reference_m"]]))
        n = profile.n
        out[row["encounter_id"]] = FittedHeights(row["encounter_id"], profile, np.array(row["values"]),
                                                 np.array(row["cov"]).reshape(n, n), np.array(row["prior_mean"]))
    return out


def encounter_heights(source, settings: FitSettings | None, pool: PoolSettings | None = None, keep: bool = True
                      ) -> tuple[dict[str, FittedHeights] | None, int, pl.DataFrame | None]:
    """Every encounter's fitted heights, by encounter id: those kept in ``encounter_heights`` for
    the same settings and plots, the others fitted now (one task per encounter_plots partition)
    and kept; how many were fitted now; and the encounters' spans (``ENCOUNTER_SPANS_SQL``).
    With ``pool``, the pooled prior's second pass of them (``pooled``; the first pass is what is
    kept). (None, 0, None) without height unknowns. ``source`` is the estimator's PartSource; ``keep``:
    the partitions it splits stay cached for the caller's pass that reads them next (``Prepare``)."""
    if settings is None or not settings.height_terms:
        return None, 0, None
    # the partitions split into encounters once per process, kept with ``keep`` (the caller's next pass)
    fit = lambda skip: source.start_parts("encounter_plots", fit_heights, source.geometry, settings, skip,  # noqa: E731
                                          prepare=Prepare.of(encounters_from_table, source.geometry, source.frame,
                                                             keep=keep))
    kept = _kept(source)
    if kept.filter(pl.col("settings_key") == settings_key(settings, source.geometry)).height == 0:
        # none kept for these settings: every encounter is fitted, and the encounters' spans (to keep
        # them by) are read while the workers fit
        gather = fit(frozenset())
        cache = HeightCache.read(source, settings, kept)
        new = gather()
    else:
        cache = HeightCache.read(source, settings, kept)
        new = [] if cache.complete else fit(cache.valid_ids)()
    heights, n_new = cache.add(source, new)
    if pool is not None:
        heights = pooled(heights, cache.spans, settings, pool)
    return heights, n_new, cache.spans


def pooled(heights: dict[str, FittedHeights], spans: pl.DataFrame, settings: FitSettings,
           pool: PoolSettings) -> dict[str, FittedHeights]:
    """The pooled height prior's second pass (``pooled_heights``) of the first pass's ``heights``:
    each encounter's offset prior replaced by one centred on the leave-one-out mean of the other
    encounters' offsets near it in space, time and altitude flown (their mean positions and times from
    ``spans``, their mean reported heights),
    sd ``pool.offset_sd_m`` widened by that mean's own sd; the other unknowns' priors unchanged.
    An encounter without neighbours, or without an offset unknown, keeps its first-pass heights."""
    ids = sorted(e for e, f in heights.items() if "offset" in f.profile.terms and f.values.size)
    if len(ids) < 2:
        return heights
    where = pl.DataFrame({"encounter_id": ids}).join(
        spans.select("encounter_id", "mean_time_s", "mean_east_m", "mean_north_m"), on="encounter_id", how="left")
    fitted = [heights[e] for e in ids]
    at = [f.profile.terms.index("offset") for f in fitted]
    offset = np.array([f.values[k] for f, k in zip(fitted, at)])
    var = np.array([f.cov[k, k] for f, k in zip(fitted, at)])
    mean, mean_var = pooled_offsets(offset, var, *(where[c].to_numpy() for c in ("mean_time_s", "mean_east_m",
                                                                               "mean_north_m")),
                                    pool.length_m, pool.time_scale_s,
                                    np.array([f.profile.reference_m for f in fitted]), pool.altitude_m)
    out = dict(heights)
    groups: dict[tuple[str, ...], list[int]] = {}  # the encounters with neighbours, by their unknowns
    for i, (f, m) in enumerate(zip(fitted, mean)):
        if np.isfinite(m):
            groups.setdefault(f.profile.terms, []).append(i)
    for terms, idx in groups.items():  # every encounter's prior replaced at once (stacked arrays)
        k = terms.index("offset")
        old_info = np.tile([1.0 / settings.prior_height_sd[t] ** 2 for t in terms], (len(idx), 1))
        old_mean = np.stack([np.zeros(len(terms)) if fitted[i].prior_mean is None else fitted[i].prior_mean
                             for i in idx])
        new_info, new_mean = old_info.copy(), old_mean.copy()
        new_info[:, k], new_mean[:, k] = 1.0 / (pool.offset_sd_m ** 2 + mean_var[idx]), mean[idx]
        values, cov = replace_prior(np.stack([fitted[i].values for i in idx]), np.stack([fitted[i].cov for i in idx]),
                                    old_mean, old_info, new_mean, new_info)
        for j, i in enumerate(idx):
            f = fitted[i]
            out[f.encounter_id] = FittedHeights(f.encounter_id, f.profile, values[j], cov[j], new_mean[j])
    return out


def _kept(source) -> pl.DataFrame:
    """The kept heights (the view is empty before the first height pass of the warehouse; rows kept
    before the table had its ``prior_mean`` column count as none kept: they are fitted again)."""
    from pipeline import schemas

    empty = pl.from_arrow(schemas.ENCOUNTER_HEIGHTS.schema.empty_table())
    kept = source.query("SELECT * FROM encounter_heights")
    if not set(empty.columns) <= set(kept.columns):
        return empty
    return kept.select(empty.columns).cast(dict(empty.schema))


def height_offset_rows(algorithm: str, fitted: list[FittedHeights], spans: pl.DataFrame,
                       cell_size_m: float) -> pl.DataFrame | None:
    """The ``height_offsets`` rows (version 0) of an estimate: per encounter of ``fitted`` (its height
    unknowns and their covariance, already scaled as published), with its span, mean position and
    cell from ``spans`` (``ENCOUNTER_SPANS_SQL``); None when there are none."""
    rows = []
    for f in fitted:
        if f.values.size == 0:
            continue
        terms = f.profile.terms
        value = dict(zip(terms, f.values))
        sds = dict(zip(terms, np.sqrt(np.maximum(np.diag(f.cov), 0.0))))
        rows.append({"encounter_id": f.encounter_id, "reported_altitude_ft": f.profile.reference_m / geometry.FT_TO_M,
                     "offset_m": value.get("offset"), "offset_sd_m": sds.get("offset"),
                     "slope_m_per_km": value.get("slope"), "slope_sd_m_per_km": sds.get("slope")})
    if not rows:
        return None
    frame = pl.DataFrame(rows, schema_overrides={"slope_m_per_km": pl.Float64, "slope_sd_m_per_km": pl.Float64,
                                                  "offset_m": pl.Float64, "offset_sd_m": pl.Float64})
    frame = frame.join(spans, on="encounter_id", how="left").with_columns(
        *cell_index_exprs(pl.col("mean_east_m"), pl.col("mean_north_m"), cell_size_m))
    ts = lambda c: pl.from_epoch((pl.col(c) * 1e6).round().cast(pl.Int64), time_unit="us").dt.replace_time_zone("UTC")  # noqa: E731
    return frame.select(
        pl.lit(0, pl.Int64).alias("version"), pl.lit(algorithm).alias("algorithm"), "encounter_id",
        ts("time_from_s").alias("time_from"), ts("time_to_s").alias("time_to"), cell_id_expr(cell_size_m),
        "mean_lat_deg", "mean_lon_deg", "reported_altitude_ft", "offset_m", "offset_sd_m", "slope_m_per_km",
        "slope_sd_m_per_km", pl.col("n_plots").cast(pl.Int64),
    ).sort("encounter_id")
