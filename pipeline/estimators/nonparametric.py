"""Estimator 2, nonparametric: an unknown smooth bias field per radar.

Stage 1 (Dask): per encounter partition, polylines and artificial simultaneous
measurements (``tuples``); per group of cells, the uncertainty sets (``cell_sets``),
both stored in the warehouse so that stage 2 can be re-run alone. Stage 2: one sparse
solve (field_solve.py). See cell_sets.py for the mathematics.

``radar_bias`` rows summarise the field per radar: the means, weighted by the cells'
tuples, of its local slant-range and azimuth bias over the cells it is published in,
in the field's gauge (so with the default gauge they are relative to the other radars).
"""

from __future__ import annotations

import logging
import time

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline import geometry
from pipeline.config import GaugeConfig, NonparametricConfig
from pipeline.estimators.base import EstimationError, Estimator, PartSource, Prepare, gauge_reference, register
from pipeline.estimators.cell_sets import accumulate_cell, set_dimension, tuple_scores
from pipeline.estimators.encounter_fit import EncounterData, FitSettings
from pipeline.estimators.encounter_heights import (
    FittedHeights, HeightCache, encounter_heights, field_height_settings, fitted_from_rows, height_offset_rows,
    heights_row, pooled,
)
from pipeline.estimators.field_heights import fit_corrected_heights
from pipeline.estimators.smooth_field import smooth_field
from pipeline.estimators.field_solve import CellSet, solve_field, supported_keys, unknown_positions
from pipeline.estimators.measurement import NetworkGeometry, constant_shift_map, local_view
from pipeline.estimators.pooled_heights import PoolSettings
from pipeline.estimators.partitions import cell_sets_table, encounters_from_table
from pipeline.estimators.synchronised import synchronised_positions
from pipeline.estimators.within_cell import recentred_solves, tuple_changes
from pipeline.grid import cell_centres, cell_group_expr, cell_id_expr

log = logging.getLogger(__name__)

# solves with the tuples moved to their cells' centres (``within_cell.recentred_solves``), after the
# first: chosen on `position` seed 1, where a second (with the corrected field's gradient) gave
# 3.66 % against 3.68 % for one more stage 2
GRADIENT_PASSES = 1


def tuple_measurements(t: pl.DataFrame, tuple_id: np.ndarray, gradients: dict | None = None,
                       cell_size_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The tuples' rows (``t``: east_m, north_m, w_ee, w_en, w_nn, radar_idx, cell_col, cell_row;
    ``tuple_id`` one per tuple) as positions z (n, 2) and informations W (n, 2, 2). With
    ``gradients`` (``within_cell.difference_gradients`` of a first field, on cells of
    ``cell_size_m``), each tuple is moved from where it was taken to its cell's centre
    (``within_cell.tuple_changes``), where the cell's unknowns are. The cells' quadratics
    (``cells_part``) and the sandwich scores (``_tuple_scores``) are both made from these."""
    z = np.stack([t["east_m"].to_numpy(), t["north_m"].to_numpy()], axis=1)
    W = np.stack(
        [np.stack([t["w_ee"].to_numpy(), t["w_en"].to_numpy()], 1), np.stack([t["w_en"].to_numpy(), t["w_nn"].to_numpy()], 1)],
        axis=1,
    )
    if gradients is not None:
        z = z - tuple_changes(t["cell_col"].to_numpy(), t["cell_row"].to_numpy(), z, t["radar_idx"].to_numpy(),
                              tuple_id, gradients, cell_size_m)
    return z, W


def cells_part(tuples: pa.Table, n_radars: int, gradients: dict | None = None,
               cell_size_m: float | None = None) -> list[dict]:
    """One group of cells (tuples with ``radar_idx``): the uncertainty set of each cell, as a dict
    of cell, cell_col, cell_row, radar_idx, a, b, c (the quadratic), n_tuples, n_by_radar, dof,
    set_dim, mean_height_m; with ``gradients``, from the tuples moved to their cells' centres
    (``tuple_measurements``)."""
    df = pl.from_arrow(tuples).sort(["cell", "encounter_id", "epoch_s", "radar"])
    if gradients is not None:
        # the tuples moved once for the whole group (each tuple's change is its own: the same as cell by cell)
        tuple_id = df.select(pl.struct("cell", "encounter_id", "epoch_s").rank("dense"))[:, 0].to_numpy()
        z, _ = tuple_measurements(df, tuple_id, gradients, cell_size_m)
        df = df.with_columns(pl.Series("east_m", z[:, 0]), pl.Series("north_m", z[:, 1]))
    out = []
    for (cell,), g in df.group_by(["cell"], maintain_order=True):
        radar_idx = g["radar_idx"].to_numpy()
        present = np.unique(radar_idx)
        local = np.searchsorted(present, radar_idx)
        tuple_id = g.select(pl.struct("encounter_id", "epoch_s").rank("dense"))[:, 0].to_numpy()
        z, W = tuple_measurements(g, tuple_id)
        A, b, c, dof = accumulate_cell(z, W, local, tuple_id, present.size)
        out.append(
            {
                "cell": cell, "cell_col": int(g["cell_col"][0]), "cell_row": int(g["cell_row"][0]),
                "radar_idx": present.tolist(), "a": A.ravel().tolist(), "b": b.tolist(), "c": c,
                "n_tuples": int(np.unique(tuple_id).size),
                "n_by_radar": np.bincount(local, minlength=present.size).tolist(), "dof": dof,
                "set_dim": set_dimension(A), "mean_height_m": float(g["height_m"].mean()),
            }
        )
    return out


@register
class NonparametricEstimator(Estimator):
    """An unknown smooth bias field per radar, from per-cell uncertainty sets and one smoothing solve.

    Parameters
    ----------
    config : the ``[nonparametric]`` section (epochs, smoothing, cell groups, lambda choice, support).
    gauge : the ``[gauge]`` section (what fixes the shift shared by all radars of a cell).
    height_fit : how each encounter's height unknowns are fitted before its plots are smoothed
        (None: the reported altitudes are taken as true heights); ``encounter_heights``.
    compiled : the per-encounter kernels (plots raised to their heights, tracks smoothed; the
        time-robust segment pairs) in compiled loops; False: their numpy references (the
        benchmark's plain reference, ``jobs/field_reference.py``). The heights' own fits follow
        ``height_fit.compiled``.
    height_pool : the pooled height prior (``pooled_heights``: the plots placed at the second pass,
        each offset held toward its neighbours'); None: at the first pass's heights.

    Attributes
    ----------
    bias_field_ : the field rows (per radar and supported cell) with the cell Jacobians.
    solution_ : the stage-2 solution (shifts, sds, keys); ``lambda_``, ``lambda_method_``: the
        smoothing weight and how it was chosen.
    cell_rows_ : the uncertainty sets; ``n_tuples_``, ``n_encounters_``, ``used_encounters_``.
    fitted_heights_ : each encounter's fitted heights by encounter id (None without height unknowns);
        ``n_heights_fitted_``: how many of them this estimate fitted (the others were kept from the last).
    residual_sd_ : sqrt(misfit / expected misfit) of stage 2.
    sd_method_ : how the field's sds were computed (``field_solve.solve_field``: the sandwich by
        encounter with the smoothing prior, floored at the model's variance).
    constants_ : with ``constant_terms`` (the split stage 2), the radars' constants it solved for:
        terms, value and sd (n_radars, n_terms; not published); None without.
    warnings_, gauge_, timings_ : as every estimator.
    """

    name = "nonparametric"

    def __init__(self, *, config: NonparametricConfig, gauge: GaugeConfig, height_fit: FitSettings | None = None,
                 height_pool: PoolSettings | None = None, compiled: bool = True):
        self.config = config
        self.gauge = gauge
        self.height_fit = height_fit
        self.height_pool = height_pool if height_fit is not None else None
        self.compiled = compiled

    @classmethod
    def from_config(cls, config) -> "NonparametricEstimator":
        """From the ``[nonparametric]`` and ``[gauge]`` sections, and the ``[heights]`` unknowns fitted with
        the ``[parametric]`` trajectory settings (``encounter_heights.field_height_settings``), pooled as
        ``heights.pooled_prior`` says."""
        return cls(config=config.nonparametric, gauge=config.gauge, height_fit=field_height_settings(config),
                   height_pool=PoolSettings.from_config(config.heights))

    def _fit(self, source: PartSource) -> None:
        geom, cfg = source.geometry, self.config
        self.timings_ = {}
        self.warnings_: list[str] = []
        reference = gauge_reference(self.gauge, geom.radars)
        source.progress(0, 3)
        # the heights kept from the last height pass of these plots; the others are fitted in the
        # tuples tasks, which read and split the same partitions (one pass over the plots, not two).
        # The pooled prior needs every encounter's first pass before any plot is placed: its own
        # height pass first (the partitions it reads and splits stay cached for the tuples tasks)
        t0 = time.perf_counter()
        if self.height_pool is not None:
            self._fit_heights(source)
            cache, known = None, {e: f.values for e, f in self.fitted_heights_.items()}
        else:
            cache = None if self.height_fit is None else HeightCache.read(source, self.height_fit)
            known = None if cache is None else cache.known()
            self.timings_["heights_s"] = time.perf_counter() - t0
        refits = cfg.height_refits if self.height_fit is not None else 0
        solution, cell_rows, counts = self._field(source, known, reference, cache, keep=refits > 0)
        for k in range(refits):
            # the heights fitted again on the plots corrected by this field, the field again from them
            t3 = time.perf_counter()
            warnings = list(self.warnings_)
            self._store(source, solution, cell_rows, cfg.min_tuples)
            self._refit_heights(source, self._field_table())
            self.warnings_ = warnings  # the published solve's lambda warns, not this one's
            self.timings_["height_refit_s"] = self.timings_.get("height_refit_s", 0.0) + time.perf_counter() - t3
            known = {e: f.values for e, f in self.fitted_heights_.items()}
            solution, cell_rows, counts = self._field(source, known, reference, None, keep=k + 1 < refits)
        source.write_stage("cell_sets", cell_sets_table(cell_rows, geom))
        self._store(source, solution, cell_rows, cfg.min_tuples)
        self.n_tuples_, self.n_encounters_, self.used_encounters_ = counts
        self.bias_field_ = self._field_table()

    def _field(self, source: PartSource, known: dict | None, reference: int | None, cache: HeightCache | None,
               keep: bool = False):
        """The tuples of the plots placed at the heights ``known`` (the others fitted in the tuples
        tasks and kept in ``cache``), their cells' quadratics and stage 2 (with the within-cell
        gradient's solves): (solution, cell rows, the tuples' counts ``_tuple_counts``); the tuples
        written as the stage table. ``keep``: a height refit reads the partitions next (else they
        leave the cache, ``Prepare``)."""
        geom, frame, cfg = source.geometry, source.frame, self.config
        t0 = time.perf_counter()
        results = source.map_parts(("encounter_plots", "epochs"), _tuples_part, geom, cfg, source.cell_size_m,
                                   self.height_fit, known, self.compiled,
                                   prepare=Prepare.of(encounters_from_table, geom, frame, keep=keep))
        parts = [p for frames, _ in results for p in frames]
        t1 = time.perf_counter()
        if cache is not None:
            self.fitted_heights_, self.n_heights_fitted_ = cache.add(source, [r for _, rows in results for r in rows])
            self.encounter_spans_ = cache.spans
        elif self.height_pool is None and self.height_fit is None:
            self.fitted_heights_, self.n_heights_fitted_, self.encounter_spans_ = None, 0, None
        self.timings_["heights_s"] = self.timings_.get("heights_s", 0.0) + time.perf_counter() - t1
        t0 += time.perf_counter() - t1  # tuples_s: without keeping the heights
        if not parts:
            raise EstimationError(
                "no encounters: the nonparametric estimator needs aircraft seen by at least two radars over a "
                "common span (run the stages after ingesting plots of two or more radars)"
            )
        tuples = pl.concat(parts)  # with their cells and cell groups (``_tuples_part``)
        source.write_stage("tuples", tuples.to_arrow(), partition_by="cell_group")
        self.timings_["tuples_s"] = self.timings_.get("tuples_s", 0.0) + time.perf_counter() - t0
        t1 = time.perf_counter()
        source.progress(1, 3)
        cells = lambda *moved: source.start_parts("tuples", _cells_with_index, geom.radars, len(geom.radars), *moved)  # noqa: E731
        gather = cells()
        # with a gradient pass to follow, the first field is only its gradient: no sds. The tuples'
        # score rows are made while the workers build the cells' sets
        plain = cfg.gradient_radius_cells == 0
        score_rows = _score_rows(tuples, geom.radars)
        counts = _tuple_counts(tuples)
        cell_rows = sorted(gather(), key=lambda r: r["cell"])
        self.timings_["cell_sets_s"] = self.timings_.get("cell_sets_s", 0.0) + time.perf_counter() - t1
        solution = self._solve(source, cell_rows, reference, scores=_scores_of(score_rows) if plain else None, sds=plain)
        if cfg.gradient_radius_cells > 0:
            # each tuple moved to its cell's centre by the first field's within-cell gradient (the
            # sds by encounter from the same moved tuples, moved here while the workers build the sets)
            t3 = time.perf_counter()
            scores = {}

            def moved_sets(gradients: dict) -> list[dict]:
                gather = cells(gradients, source.cell_size_m)
                scores[id(gradients)] = _scores_of(score_rows, gradients, source.cell_size_m)
                return sorted(gather(), key=lambda r: r["cell"])

            solution, cell_rows = recentred_solves(
                solution, cell_rows, source.cell_size_m, cfg.gradient_radius_cells, cfg.min_tuples, moved_sets,
                lambda rows, gradients: self._solve(source, rows, reference, scores=scores.pop(id(gradients))),
                GRADIENT_PASSES)
            self.timings_["gradient_passes_s"] = (self.timings_.get("gradient_passes_s", 0.0)
                                                  + time.perf_counter() - t3)  # their cell sets and solves
        return solution, cell_rows, counts

    def _refit_heights(self, source: PartSource, field: pl.DataFrame) -> None:
        """Every encounter's heights fitted again on its plots corrected by ``field`` (``field_heights``;
        not kept: the kept rows stay the first pass's), pooled with ``height_pool``: ``fitted_heights_``."""
        settings, geom = self.height_fit, source.geometry
        if self.config.height_refit_correction == "smooth":
            sites = {r: geom.position[i, :2] for i, r in enumerate(geom.radars)}
            field = smooth_field(field, sites, source.cell_size_m, varying_only=True)
        rows = source.map_parts("encounter_plots", fit_corrected_heights, geom, settings,
                                field.select("radar", "cell", "shift_east_m", "shift_north_m"), source.cell_size_m,
                                prepare=Prepare.of(encounters_from_table, geom, source.frame))
        heights = fitted_from_rows(rows, settings)
        if self.height_pool is not None:
            heights = pooled(heights, self.encounter_spans_, settings, self.height_pool)
        self.fitted_heights_ = heights
        self.n_heights_fitted_ = len(rows)

    def _fit_heights(self, source: PartSource) -> None:
        """Each encounter's heights (``fitted_heights_``), fitted or taken from the last height pass of
        the same plots and settings (``n_heights_fitted_``: how many were fitted now), pooled with
        ``height_pool``; ``timings_["heights_s"]``. (The time-robust estimator's height pass; this one
        uses it with the pooled prior, and otherwise fits the heights in its tuples tasks.)"""
        t0 = time.perf_counter()
        self.fitted_heights_, self.n_heights_fitted_, self.encounter_spans_ = encounter_heights(
            source, self.height_fit, self.height_pool)
        self.timings_["heights_s"] = time.perf_counter() - t0

    def _height_offsets(self) -> pl.DataFrame | None:
        """Per used encounter: the heights its plots were placed at (own constants free), sds as the site sigmas."""
        if self.fitted_heights_ is None:
            return None
        fitted: list[FittedHeights] = [self.fitted_heights_[e] for e in self.used_encounters_ if e in self.fitted_heights_]
        return height_offset_rows(self.name, fitted, self.encounter_spans_, self.cell_size_m_)

    def _solve(self, source: PartSource, cell_rows: list[dict], reference: int | None, scores=None, sds: bool = True):
        """Stage 2 over the cells' quadratics (cell_sets or cross_track_sets rows); ``scores``: the
        per-encounter scores for the sandwich sds (``field_solve.solve_field``; ``sds=False``: none,
        for a field used only for its gradient)."""
        t0 = time.perf_counter()
        source.progress(2, 3)
        cfg = self.config
        terms = cfg.constant_term_tuple
        maps = (cell_shift_maps(cell_rows, source.geometry, source.frame, source.cell_size_m, terms) if terms
                else [None] * len(cell_rows))
        sets = [
            CellSet(r["cell"], r["cell_col"], r["cell_row"], tuple(r["radar_idx"]),
                    np.array(r["a"]).reshape(2 * len(r["radar_idx"]), -1), np.array(r["b"]), r["c"],
                    tuple(r["n_by_radar"]), r["dof"], m)
            for r, m in zip(cell_rows, maps)
        ]
        solution = solve_field(sets, gauge=self.gauge.kind, reference=reference, method=cfg.lambda_method,
                               fallback=cfg.lambda_fallback, n_probes=cfg.sd_probes, scores=scores, sds=sds,
                               common_constants=tuple(j for j, t in enumerate(terms) if t in ("azimuth", "gain")))
        self.sd_method_ = solution.sd_method
        self.constants_ = (None if solution.constants is None else
                           {"terms": terms, "value": solution.constants, "sd": solution.constants_sd})
        self.timings_["solve_s"] = time.perf_counter() - t0  # the last stage 2 (the published field's)
        self.timings_["final_solve_s"] = solution.solve_s
        self.timings_["solves_s"] = self.timings_.get("solves_s", 0.0) + self.timings_["solve_s"]  # every stage 2
        self.timings_["n_solves"] = self.timings_.get("n_solves", 0) + 1
        return solution

    def _store(self, source: PartSource, solution, cell_rows: list[dict], min_count: int) -> None:
        """Keep what the field tables are made of (shared with the time-robust estimator)."""
        if solution.method.startswith("fallback"):
            self.warnings_.append(f"smoothing weight: {solution.method}; used lambda = {solution.lam:g}")
        self.lambda_, self.lambda_method_ = solution.lam, solution.method
        self.solution_ = solution
        self.cell_rows_ = cell_rows
        self.min_count_ = min_count
        self.geometry_ = source.geometry
        self.frame_ = source.frame
        self.cell_size_m_ = source.cell_size_m
        self.residual_sd_ = (
            float(np.sqrt(solution.misfit / solution.expected_misfit)) if solution.expected_misfit else float("nan")
        )
        self.gauge_ = (
            f"shift of radar {self.gauge.reference_radar} is zero in every cell (where it has data; elsewhere the mean)"
            if self.gauge.kind == "reference"
            else "the shift averaged over the radars of each cell is zero"
        )

    def _field_table(self) -> pl.DataFrame:
        geom, sol = self.geometry_, self.solution_
        rows = []
        for (k, radar), shift, sd, published in zip(sol.keys, sol.shift, sol.sd,
                                                    supported_keys(sol.keys, self.cell_rows_, self.min_count_)):
            if not published:
                continue
            cs = self.cell_rows_[k]
            n = cs["n_by_radar"][cs["radar_idx"].index(radar)]
            rows.append((radar, cs["cell"], cs["cell_col"], cs["cell_row"], cs["mean_height_m"], shift, sd, n))
        if not rows:
            raise EstimationError("no grid cell has enough support (nonparametric.min_tuples, time_robust.min_pairs) for a field")
        radar_idx = np.array([r[0] for r in rows])
        east, north = cell_centres(np.array([r[2] for r in rows]), np.array([r[3] for r in rows]), self.cell_size_m_)
        height = np.array([r[4] for r in rows])
        view = local_view(geom, self.frame_, radar_idx, east, north, height)
        lat, lon, d_rho, d_az = view.lat_deg, view.lon_deg, view.d_range, view.d_azimuth
        shift = np.stack([r[5] for r in rows])
        sd = np.stack([r[6] for r in rows])
        local = np.einsum("kij,kj->ki", view.jacobian, shift)
        return pl.DataFrame(
            {
                "version": 0, "algorithm": self.name, "radar": [geom.radars[i] for i in radar_idx],
                "cell": [r[1] for r in rows], "center_lat_deg": lat, "center_lon_deg": lon,
                "shift_east_m": shift[:, 0], "shift_north_m": shift[:, 1], "sd_east_m": sd[:, 0], "sd_north_m": sd[:, 1],
                "range_bias_m": local[:, 0], "azimuth_bias_deg": local[:, 1],
                "n_samples": np.array([r[7] for r in rows], dtype=np.int64),
                "_d_rho_e": d_rho[:, 0], "_d_rho_n": d_rho[:, 1], "_d_az_e": d_az[:, 0], "_d_az_n": d_az[:, 1],
            }
        )

    def _version_fields(self) -> dict:
        return {"smoothing_lambda": self.lambda_, "lambda_method": self.lambda_method_}

    def _radar_bias(self, counts: pl.DataFrame) -> pl.DataFrame:
        """Per radar, the field's local range and azimuth bias averaged over its cells (weights: samples)."""
        f = self.bias_field_
        w = pl.col("n_samples").cast(pl.Float64)
        # sd of a weighted mean of cells taken as independent: sqrt(sum w^2 var) / sum w, var projected by H
        var_r = (pl.col("_d_rho_e") * pl.col("sd_east_m")) ** 2 + (pl.col("_d_rho_n") * pl.col("sd_north_m")) ** 2
        var_a = (pl.col("_d_az_e") * pl.col("sd_east_m")) ** 2 + (pl.col("_d_az_n") * pl.col("sd_north_m")) ** 2
        summary = f.group_by("radar").agg(
            ((w * pl.col("range_bias_m")).sum() / w.sum()).alias("range_bias_m"),
            ((w * w * var_r).sum().sqrt() / w.sum()).alias("range_bias_sd_m"),
            ((w * pl.col("azimuth_bias_deg")).sum() / w.sum()).alias("azimuth_bias_deg"),
            ((w * w * var_a).sum().sqrt() / w.sum()).alias("azimuth_bias_sd_deg"),
        )
        return (
            summary.join(counts, on="radar", how="left")
            .with_columns(
                pl.lit(0).alias("version"), pl.lit(self.name).alias("algorithm"),
                pl.lit(None, pl.Float64).alias("range_gain_ppm"), pl.lit(None, pl.Float64).alias("range_gain_sd_ppm"),
                pl.lit(None, pl.Float64).alias("time_bias_s"), pl.lit(None, pl.Float64).alias("time_bias_sd_s"),
                pl.col("n_tracks").fill_null(0), pl.col("n_plots").fill_null(0),
            )
            .sort("radar")
        )

    def _bias_field(self) -> pl.DataFrame:
        """The published field: bias_field_ without its Jacobian columns."""
        return self.bias_field_.drop("_d_rho_e", "_d_rho_n", "_d_az_e", "_d_az_n")


def cell_shift_maps(cell_rows: list[dict], geom: NetworkGeometry, frame: geometry.Frame, cell_size_m: float,
                    terms: tuple[str, ...]) -> list[np.ndarray]:
    """Per cell row (cell_col, cell_row, radar_idx, mean_height_m), (n radars, 2, n terms): how each
    radar's constants ``terms`` move its shift at the cell's centre, at the cell's mean height
    (``measurement.constant_shift_map`` of the radar's ``local_view`` there, the view the field's
    rows are published with): the split stage 2's maps (``field_solve.CellSet.shift_map``)."""
    if not cell_rows:
        return []
    counts = np.array([len(r["radar_idx"]) for r in cell_rows])
    radar = np.concatenate([r["radar_idx"] for r in cell_rows]).astype(np.int64)
    col = np.repeat([r["cell_col"] for r in cell_rows], counts)
    row = np.repeat([r["cell_row"] for r in cell_rows], counts)
    east, north = cell_centres(col, row, cell_size_m)
    view = local_view(geom, frame, radar, east, north, np.repeat([r["mean_height_m"] for r in cell_rows], counts))
    return np.split(constant_shift_map(view, terms), np.cumsum(counts)[:-1])


def _tuples_part(encounters: list[EncounterData], epochs: pa.Table | None, geom: NetworkGeometry,
                 cfg: NonparametricConfig, cell_size_m: float, height_fit: FitSettings | None,
                 known: dict | None, compiled: bool = True) -> list[tuple[list[pl.DataFrame], list[dict]]]:
    """One encounter partition's tuples (``synchronised_positions``, its kernels ``compiled`` or not;
    with their ``cell`` and ``cell_group``;
    its plots split into encounters once per process, kept for a height refit's pass or else let go:
    ``Prepare``'s ``keep``) and the ``encounter_heights`` rows of the encounters whose heights it
    fitted (those not in ``known``)."""
    fitted: dict = {}
    frames = synchronised_positions(encounters, epochs, geom, cfg, cell_size_m, height_fit, known, fitted, compiled)
    # each tuple's cell id and cell group here, in the tasks, not on the driver after them
    frames = [f.with_columns(cell_id_expr(cell_size_m)).with_columns(cell_group_expr(cfg.cell_groups)) for f in frames]
    rows = [heights_row(e, f) for e, f in fitted.items()]
    return [(frames, [r for r in rows if r is not None])]


def _cells_with_index(tuples: pa.Table, radars: tuple[str, ...], n_radars: int, gradients: dict | None = None,
                      cell_size_m: float | None = None) -> list[dict]:
    index = {r: i for i, r in enumerate(radars)}
    df = pl.from_arrow(tuples).with_columns(pl.col("radar").replace_strict(index, return_dtype=pl.Int64).alias("radar_idx"))
    return cells_part(df.to_arrow(), n_radars, gradients, cell_size_m)


def _tuple_counts(tuples: pl.DataFrame) -> tuple[int, int, list[str]]:
    """The tuples' counts: tuples (encounter, epoch), encounters, and the encounter ids used (sorted)."""
    return (int(tuples.select(pl.struct("encounter_id", "epoch_s").n_unique()).item()),
            int(tuples["encounter_id"].n_unique()), tuples["encounter_id"].unique().sort().to_list())


def _score_rows(tuples: pl.DataFrame, radars: tuple[str, ...]) -> dict:
    """The tuples' rows as ``_tuple_scores`` takes them: their columns (``tuple_measurements``), one
    tuple id per (cell, encounter, epoch), as in ``cells_part``, and the encounter index."""
    index = {r: i for i, r in enumerate(radars)}
    t = tuples.select(
        "east_m", "north_m", "w_ee", "w_en", "w_nn", "cell_col", "cell_row",
        pl.col("radar").replace_strict(index, return_dtype=pl.Int64).alias("radar_idx"),
        pl.struct("cell", "encounter_id", "epoch_s").rank("dense").alias("tuple"),
        pl.col("encounter_id").rank("dense").alias("cluster"),
    )
    return {"t": t, "tuple_id": t["tuple"].to_numpy().astype(np.int64),
            "cluster": t["cluster"].to_numpy().astype(np.int64) - 1}


def _tuple_scores(tuples: pl.DataFrame, radars: tuple[str, ...], gradients: dict | None = None,
                  cell_size_m: float | None = None):
    """The per-encounter scores of the tuples (``cell_sets.tuple_scores``) as a function of the
    solution's shifts and its unknown index keyed (cell col, cell row, radar), for the sandwich sds:
    one tuple per (cell, encounter, epoch), as in ``cells_part``, from the same measurements
    (``tuple_measurements``: with ``gradients``, moved to the cells' centres)."""
    return _scores_of(_score_rows(tuples, radars), gradients, cell_size_m)


def _scores_of(rows: dict, gradients: dict | None = None, cell_size_m: float | None = None):
    """``_tuple_scores`` of the rows of ``_score_rows`` (made once for the estimate's solves)."""
    t, tuple_id, cluster = rows["t"], rows["tuple_id"], rows["cluster"]
    z, W = tuple_measurements(t, tuple_id, gradients, cell_size_m)
    col, row, radar = (t[c].to_numpy() for c in ("cell_col", "cell_row", "radar_idx"))

    def scores(shift: np.ndarray, unknown_index: dict):
        unknown = unknown_positions(unknown_index, col, row, radar)
        return tuple_scores(z, W, unknown, tuple_id, shift, cluster, int(cluster.max()) + 1 if cluster.size else 0)

    return scores
