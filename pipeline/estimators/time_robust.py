"""Estimator 3, time-robust: the bias field from cross-track geometry of straight segments.

As the nonparametric estimator, but the per-cell quadratics come only from the
cross-track offsets between two radars' lines of one straight flight (cross_track.py),
which no time-stamp error can move. The same stage-2 solver gives the field; the
along-track offsets, corrected by it, give the radars' relative time biases.
"""

from __future__ import annotations

import time

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline import geometry
from pipeline.config import GaugeConfig, NonparametricConfig, TimeRobustConfig
from pipeline.estimators.base import EstimationError, PartSource, Prepare, gauge_reference, register
from pipeline.estimators.cell_sets import set_dimension
from pipeline.estimators.cross_track import accumulate_pairs, pair_lines, pair_scores, time_biases
from pipeline.estimators.encounter_fit import EncounterData, FitSettings, height_correction, raised_plots
from pipeline.estimators.encounter_heights import field_height_settings
from pipeline.estimators.pooled_heights import PoolSettings
from pipeline.estimators.measurement import NetworkGeometry, PlotPoints, plot_points, position_information
from pipeline.estimators.field_solve import supported_keys, unknown_positions
from pipeline.estimators.nonparametric import NonparametricEstimator
from pipeline.estimators import segment_kernels
from pipeline.estimators.partitions import cell_sets_table, encounters_from_table
from pipeline.estimators.trajectory import segment_line
from pipeline.estimators.within_cell import field_gradients, pair_changes
from pipeline.grid import cell_group_expr, cell_id_expr, cell_index


GRADIENT_PASSES = 2  # solves with the offsets moved to the centres: the first field's gradient, then the corrected one's


def pairs_part(plots: pa.Table, geom: NetworkGeometry, frame: geometry.Frame, cfg: TimeRobustConfig, cell_size_m: float,
               compiled: bool = True) -> list[pl.DataFrame]:
    """One partition of segment_plots: the lines of its segments, paired within each encounter, at
    the plots' reported heights (without height unknowns; ``placed_pairs_part`` with them).
    ``compiled``: the lines, pairs and offsets in compiled loops (``segment_kernels.encounter_pieces``);
    False: the numpy references (``trajectory.segment_line``, ``cross_track.pair_lines``).

    Returns (in a list) one frame of segment_pairs rows: encounter_id, segment_a/b, radar_a/b,
    normal_east/north, cross_m, cross_var_m2, along_m, along_var_m2, direction_east/north,
    speed_mps, height_m, middle_east_m, middle_north_m (where the offsets are measured), cell_col,
    cell_row (the cell of that middle)."""
    return _pairs(_sorted(plots), geom, frame, cfg, cell_size_m, compiled)


def placed_pairs_part(encounters: list[EncounterData], plots: pa.Table | None, geom: NetworkGeometry,
                      frame: geometry.Frame, cfg: TimeRobustConfig, cell_size_m: float, height_fit: FitSettings,
                      known: dict[str, np.ndarray], compiled: bool = True) -> list[pl.DataFrame]:
    """``pairs_part`` of one partition of segment_plots (``plots``; None: the partition has none) with
    each plot placed at its encounter's fitted true heights first (``_at_fitted_heights``):
    ``encounters`` is the same partition of encounter_plots split into encounters (as the height
    pass prepared it), ``known`` the fitted height unknowns by encounter id (``height_fit``'s terms).
    ``compiled``: the placing too (``measurement.raised``)."""
    if plots is None:
        return []
    df, placed = _at_fitted_heights(_sorted(plots), encounters, geom, height_fit, known, compiled)
    return _pairs(df, geom, frame, cfg, cell_size_m, compiled, placed)


def _sorted(plots: pa.Table) -> pl.DataFrame:
    """Segment plots in the order the pairs are built in: by encounter, segment, time."""
    return pl.from_arrow(plots).sort(["encounter_id", "segment_id", "time_s", "plot_id"])


def _pairs(df: pl.DataFrame, geom: NetworkGeometry, frame: geometry.Frame, cfg: TimeRobustConfig, cell_size_m: float,
           compiled: bool, placed: tuple[np.ndarray, PlotPoints] | None = None) -> list[pl.DataFrame]:
    """``pairs_part`` of segment plots already sorted and placed (rows of ``df``; ``placed``: the rows
    placed at fitted heights and their plot points, ``_at_fitted_heights``)."""
    if not df.height:
        return []
    cov = _position_covariances(df, geom, frame, placed)
    radar = np.asarray(geom.index(df["radar"].to_list()), dtype=np.int64)
    segment_ids = df["segment_id"].to_numpy()
    encounter_ids = df["encounter_id"].to_numpy()
    seg_start = np.flatnonzero(np.r_[True, (segment_ids[1:] != segment_ids[:-1])
                                     | (encounter_ids[1:] != encounter_ids[:-1]), True])
    enc_first_seg = np.flatnonzero(np.r_[True, encounter_ids[seg_start[1:-1]] != encounter_ids[seg_start[:-2]], True])
    t, x, y, h = (df[c].to_numpy().astype(float) for c in ("time_s", "east_m", "north_m", "height_m"))
    pieces, owners = [], []
    for e0, e1 in zip(enc_first_seg[:-1], enc_first_seg[1:]):
        starts = seg_start[e0: e1 + 1]
        p0, p1 = starts[0], starts[-1]
        local = starts - p0
        args = (t[p0:p1], x[p0:p1], y[p0:p1], h[p0:p1], cov[p0:p1], radar[starts[:-1]], local)
        rows = _pieces_compiled(*args, cfg) if compiled else _pieces_numpy(*args, cfg)
        if rows.shape[0]:
            pieces.append(rows)
            owners.append(e0 + rows[:, :2].astype(np.int64))  # the partition's segment numbers
    if not pieces:
        return []
    rows, seg = np.concatenate(pieces), np.concatenate(owners)
    plot_a, plot_b = seg_start[seg[:, 0]], seg_start[seg[:, 1]]  # each piece's segments' first plots
    out = {name: rows[:, k] for k, name in enumerate(segment_kernels.PIECE_COLUMNS) if k >= 2}
    col, row = cell_index(out["middle_east_m"], out["middle_north_m"], cell_size_m)
    pairs = pl.DataFrame({
        "encounter_id": df["encounter_id"].gather(plot_a), "segment_a": df["segment_id"].gather(plot_a),
        "segment_b": df["segment_id"].gather(plot_b), "radar_a": df["radar"].gather(plot_a),
        "radar_b": df["radar"].gather(plot_b), **out, "cell_col": col, "cell_row": row,
    })
    return [pairs.with_columns(pl.col("along_m", "along_var_m2").fill_nan(None))]


def _pieces_compiled(t, x, y, h, cov, seg_radar, seg_start, cfg: TimeRobustConfig) -> np.ndarray:
    """One encounter's pieces (``segment_kernels.PIECE_COLUMNS``), in compiled loops."""
    return segment_kernels.encounter_pieces(
        t, x, y, h, np.ascontiguousarray(cov), True, seg_start, seg_radar, float(np.cos(np.radians(cfg.max_heading_deg))),
        float(cfg.min_overlap_m), float(cfg.max_cross_m), float(cfg.piece_m))


def _pieces_numpy(t, x, y, h, cov, seg_radar, seg_start, cfg: TimeRobustConfig) -> np.ndarray:
    """The same as ``_pieces_compiled`` with the numpy reference: ``trajectory.segment_line`` per
    segment and ``cross_track.pair_lines`` per pair of lines."""
    lines, covs = [], {}
    for s in range(seg_radar.size):
        a, b = seg_start[s], seg_start[s + 1]
        line = segment_line(s, int(seg_radar[s]), t[a:b], np.stack([x[a:b], y[a:b]], axis=1), h[a:b])
        if line is not None:
            lines.append(line)
            covs[s] = cov[a:b]
    rows = []
    for i, a in enumerate(lines):
        for b in lines[i + 1:]:
            first, second = (a, b) if a.radar < b.radar else (b, a)
            for p in pair_lines(first, second, cfg.max_heading_deg, cfg.min_overlap_m, cfg.max_cross_m, cfg.piece_m,
                                covs[first.segment_id], covs[second.segment_id]):
                along = (np.nan, np.nan) if p["along_m"] is None else (p["along_m"], p["along_var_m2"])
                rows.append([first.segment_id, second.segment_id, *p["normal"], p["cross_m"], p["cross_var_m2"],
                             *along, *p["direction"], p["speed_mps"], p["height_m"], *p["middle"]])
    return np.array(rows, dtype=float).reshape(-1, len(segment_kernels.PIECE_COLUMNS))


def pair_measurements(g: pl.DataFrame, index: dict[str, int], tau: np.ndarray | None = None,
                      tau_sd: np.ndarray | None = None, gradients: dict | None = None,
                      cell_size_m: float | None = None) -> tuple[np.ndarray, ...]:
    """The linear measurements of segment pairs (rows of ``g``): global radar a and b, unit vector,
    value, variance and the row of ``g`` each comes from. Each pair's cross-track offset measures
    ``normal . (s_b - s_a)``; with time biases ``tau`` (from a first, cross-track-only field), the
    along-track offset corrected for them, ``along + v (tau_b - tau_a)``, measures
    ``direction . (s_b - s_a)`` too: a cell crossed in one direction only then sees the whole shift
    difference. With ``gradients`` (``within_cell.difference_gradients`` of a first field, on cells
    of ``cell_size_m``), each offset, measured at its piece's middle, is moved to its cell's centre
    (``centre_corrections``), where the cell's unknowns are."""
    ra = np.array([index[r] for r in g["radar_a"]], dtype=np.int64)
    rb = np.array([index[r] for r in g["radar_b"]], dtype=np.int64)
    row = np.arange(g.height)
    normal = np.stack([g["normal_east"].to_numpy(), g["normal_north"].to_numpy()], axis=1)
    change = np.zeros((g.height, 2)) if gradients is None else centre_corrections(g, ra, rb, gradients, cell_size_m)
    parts = [(ra, rb, normal, g["cross_m"].to_numpy() - np.einsum("ij,ij->i", normal, change),
              g["cross_var_m2"].to_numpy(), row)]
    if tau is not None:
        timed = g["along_m"].is_not_null().to_numpy() & (g["speed_mps"].to_numpy() > 50.0)
        v = g["speed_mps"].to_numpy()[timed]
        direction = np.stack([g["direction_east"].to_numpy(), g["direction_north"].to_numpy()], axis=1)
        parts.append((ra[timed], rb[timed], direction[timed],
                      g["along_m"].to_numpy()[timed] - np.einsum("ij,ij->i", direction, change)[timed]
                      + v * (tau[rb[timed]] - tau[ra[timed]]),
                      g["along_var_m2"].to_numpy()[timed] + v**2 * (tau_sd[ra[timed]] ** 2 + tau_sd[rb[timed]] ** 2),
                      row[timed]))
    return tuple(np.concatenate(x) for x in zip(*parts))


def cross_sets_part(pairs: pa.Table, radars: tuple[str, ...], tau: np.ndarray | None = None,
                    tau_sd: np.ndarray | None = None, gradients: dict | None = None,
                    cell_size_m: float | None = None) -> list[dict]:
    """One group of cells: the quadratic of each cell from its pairs' measurements
    (``pair_measurements``: the cross-track offsets, with ``tau`` the along-track ones, and with
    ``gradients`` each moved from its piece's middle to its cell's centre)."""
    index = {r: i for i, r in enumerate(radars)}
    df = pl.from_arrow(pairs).sort(["cell", "encounter_id", "segment_a", "segment_b", "cross_m"])
    out = []
    for (cell,), g in df.group_by(["cell"], maintain_order=True):
        ra, rb, vectors, values, variances, _ = pair_measurements(g, index, tau, tau_sd, gradients, cell_size_m)
        present = np.unique(np.concatenate([ra, rb]))
        la, lb = np.searchsorted(present, ra[: g.height]), np.searchsorted(present, rb[: g.height])  # the pairs
        A, b, c, dof = accumulate_pairs(np.searchsorted(present, ra), np.searchsorted(present, rb), vectors, values,
                                        variances, present.size)
        out.append({
            "cell": cell, "cell_col": int(g["cell_col"][0]), "cell_row": int(g["cell_row"][0]),
            "radar_idx": present.tolist(), "a": A.ravel().tolist(), "b": b.tolist(), "c": c, "n_tuples": g.height,
            "n_by_radar": (np.bincount(la, minlength=present.size) + np.bincount(lb, minlength=present.size)).tolist(),
            "dof": dof, "set_dim": set_dimension(A), "mean_height_m": float(g["height_m"].mean()),
        })
    return out


def centre_corrections(pairs: pl.DataFrame, radar_a: np.ndarray, radar_b: np.ndarray, gradients: dict,
                       cell_size_m: float) -> np.ndarray:
    """Per pair row (cell_col, cell_row, middle_east_m, middle_north_m; radar indices ``radar_a``,
    ``radar_b``), how much ``s_b - s_a`` changes from its cell's centre to its piece's middle, by
    ``gradients`` (``within_cell.difference_gradients``); zero where a cell has no gradient."""
    return pair_changes(pairs["cell_col"].to_numpy(), pairs["cell_row"].to_numpy(), pairs["middle_east_m"].to_numpy(),
                        pairs["middle_north_m"].to_numpy(), radar_a, radar_b, gradients, cell_size_m)


def _position_covariances(df: pl.DataFrame, geom: NetworkGeometry, frame: geometry.Frame,
                          placed: tuple[np.ndarray, PlotPoints] | None = None) -> np.ndarray:
    """Per segment plot (rows of ``df``: radar, east_m, north_m, height_m), the 2x2 covariance of its
    measured horizontal position from its site's range and azimuth sigmas (``measurement.position_information``).
    ``placed``: rows placed at their fitted heights and their plot points as the placing left them (the
    height surface at the reported position, raised): theirs from those points, as the nonparametric
    estimator's tracks weigh its placed plots; the other rows' from their geodetic position."""
    radar = geom.index(df["radar"].to_list())
    cov, rest = np.empty((df.height, 2, 2)), np.ones(df.height, bool)
    if placed is not None:
        rows, pts = placed
        cov[rows] = np.linalg.inv(position_information(geom, PlotPoints(radar[rows], pts.measured_xy, pts.measured_up,
                                                                        pts.slopes)))
        rest[rows] = False
    if rest.any():
        east, north, h = (df[c].to_numpy()[rest] for c in ("east_m", "north_m", "height_m"))
        ecef = geometry.horizontal_to_ecef(frame, east, north, h)
        lat, lon, _ = geometry.ecef_to_geodetic(ecef)
        info = position_information(geom, plot_points(frame, radar[rest], east, north, frame.to_enu(ecef)[:, 2], lat, lon))
        cov[rest] = np.linalg.inv(info)
    return cov


def _at_fitted_heights(segment_plots: pl.DataFrame, encounters: list[EncounterData], geom: NetworkGeometry,
                       settings: FitSettings, known: dict[str, np.ndarray], compiled: bool = True
                       ) -> tuple[pl.DataFrame, tuple[np.ndarray, PlotPoints] | None]:
    """Segment plots (encounter_id, plot_id, east_m, north_m, height_m, ...; sorted by encounter) placed
    at their encounter's fitted true heights as the nonparametric estimator places its plots
    (``encounter_fit.at_fitted_heights``): each encounter's corrections from its height unknowns
    ``known`` (``height_correction``, over all its plots: ``encounters``, its encounter_plots, of which
    the segment plots are some), and the segment plots' own plot points raised in one compiled call
    (``raised_plots``). The plots of an encounter without fitted heights stay as they are. Returns the
    frame and the rows placed with their plot points (None: no row placed)."""
    ids, plot_id = segment_plots["encounter_id"].to_numpy(), segment_plots["plot_id"].to_numpy()
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1], True])
    by_id = {d.encounter_id: d for d in encounters}
    chosen, rows, dh, at = [], [], [], []
    for a, b in zip(starts[:-1], starts[1:]):
        d, values = by_id.get(ids[a]), known.get(ids[a])
        if d is None or values is None:
            continue
        order = np.argsort(d.plot_id, kind="stable")
        k = order[np.minimum(np.searchsorted(d.plot_id, plot_id[a:b], sorter=order), order.size - 1)]
        if not np.array_equal(d.plot_id[k], plot_id[a:b]):
            raise EstimationError(f"segment plots of encounter {ids[a]} are not among its encounter_plots: run the "
                                  "SQL stages again")
        chosen.append(d)
        rows.append(k)
        dh.append(height_correction(d, geom, settings.height_terms, values)[1])
        at.append(np.arange(a, b))
    if not chosen:
        return segment_plots, None
    moved, at = raised_plots(chosen, geom, dh, rows, compiled=compiled), np.concatenate(at)
    columns = {}
    for name, value in (("east_m", moved.measured_xy[:, 0]), ("north_m", moved.measured_xy[:, 1]),
                        ("height_m", np.concatenate([(d.height_m + h)[k] for d, h, k in zip(chosen, dh, rows)]))):
        column = segment_plots[name].to_numpy().astype(float)  # a copy
        column[at] = value
        columns[name] = column
    return segment_plots.with_columns(**{k: pl.Series(k, v) for k, v in columns.items()}), (at, moved)


@register
class TimeRobustEstimator(NonparametricEstimator):
    """The bias field from the cross-track geometry of straight segments; relative time biases after.

    Parameters
    ----------
    config : the ``[nonparametric]`` section (cell groups, lambda choice): stage 2 is shared.
    time_robust : the ``[time_robust]`` section (pairing of segments, support, along-track pass).
    gauge : the ``[gauge]`` section (the common shift of a cell; the common time offset).
    height_fit, height_pool, compiled : as the nonparametric estimator's (the same heights: the segment
        plots are placed at the pooled prior's second pass when it is on; ``compiled``: the segment
        pairs too).

    Attributes
    ----------
    As the nonparametric estimator, and ``time_bias_``, ``time_bias_sd_`` (per radar, NaN without
    pairs), ``time_residual_factor_``, ``n_pairs_``.
    """

    name = "time-robust"

    def __init__(self, *, config: NonparametricConfig, time_robust: TimeRobustConfig, gauge: GaugeConfig,
                 height_fit: FitSettings | None = None, height_pool: PoolSettings | None = None, compiled: bool = True):
        super().__init__(config=config, gauge=gauge, height_fit=height_fit, height_pool=height_pool, compiled=compiled)
        self.time_robust = time_robust

    @classmethod
    def from_config(cls, config) -> "TimeRobustEstimator":
        """From the ``[nonparametric]``, ``[time_robust]``, ``[gauge]`` and ``[heights]`` sections."""
        return cls(config=config.nonparametric, time_robust=config.time_robust, gauge=config.gauge,
                   height_fit=field_height_settings(config), height_pool=PoolSettings.from_config(config.heights))

    def _fit(self, source: PartSource) -> None:
        geom = source.geometry
        self.timings_, self.warnings_ = {}, []
        reference = gauge_reference(self.gauge, geom.radars)
        source.progress(0, 3)
        self._fit_heights(source)
        min_pairs = self.time_robust.min_pairs
        refits = self.config.height_refits if self.height_fit is not None else 0
        solution, cell_rows, pairs = self._pairs_field(source, reference, keep=refits > 0)
        for k in range(refits):
            # the heights fitted again on the plots corrected by this field, the field again from them
            t3 = time.perf_counter()
            warnings = list(self.warnings_)
            self._store(source, solution, cell_rows, min_pairs)
            self._refit_heights(source, self._field_table())
            self.warnings_ = warnings  # the published solve's lambda warns, not this one's
            self.timings_["height_refit_s"] = self.timings_.get("height_refit_s", 0.0) + time.perf_counter() - t3
            solution, cell_rows, pairs = self._pairs_field(source, reference, keep=k + 1 < refits)
        self._store(source, solution, cell_rows, min_pairs)
        self.gauge_ += self._time_gauge
        self.n_pairs_ = pairs.height
        self.n_encounters_ = int(pairs["encounter_id"].n_unique())
        self.used_encounters_ = pairs["encounter_id"].unique().sort().to_list()
        self.bias_field_ = self._field_table()

    def _pairs_field(self, source: PartSource, reference: int | None, keep: bool = False):
        """The segment pairs of the plots placed at ``fitted_heights_``, their cells' quadratics,
        stage 2 with the time biases and the second pass: (solution, cell rows, pairs); the pairs and
        the cells' quadratics written as the stage tables. ``keep``: a height refit reads the
        encounter_plots partitions next (else they leave the cache, ``Prepare``)."""
        geom, cfg = source.geometry, self.config
        t0 = time.perf_counter()  # the height pass has its own timing (heights_s)
        if self.fitted_heights_ is None:
            parts = source.map_parts("segment_plots", pairs_part, geom, source.frame, self.time_robust,
                                     source.cell_size_m, self.compiled)
        else:  # the encounter_plots partitions as the height pass split them (kept: not read again)
            known = {e: f.values for e, f in self.fitted_heights_.items()}
            parts = source.map_parts(("encounter_plots", "segment_plots"), placed_pairs_part, geom, source.frame,
                                     self.time_robust, source.cell_size_m, self.height_fit, known, self.compiled,
                                     prepare=Prepare.of(encounters_from_table, geom, source.frame, keep=keep))
        if not parts:
            raise EstimationError(
                "no segment pairs: the time-robust estimator needs straight flight seen by at least two radars over "
                "the same stretch (ingest plots of two or more radars and run the stages)"
            )
        pairs = pl.concat(parts).with_columns(cell_id_expr(source.cell_size_m), cell_group_expr(cfg.cell_groups))
        source.write_stage("segment_pairs", pairs.to_arrow(), partition_by="cell_group")
        self.timings_["pairs_s"] = self.timings_.get("pairs_s", 0.0) + time.perf_counter() - t0
        t1 = time.perf_counter()
        source.progress(1, 3)
        cell_rows = sorted(source.map_parts("segment_pairs", cross_sets_part, geom.radars), key=lambda r: r["cell"])
        source.write_stage("cross_track_sets", cell_sets_table(cell_rows, geom))
        self.timings_["cell_sets_s"] = self.timings_.get("cell_sets_s", 0.0) + time.perf_counter() - t1
        # the sds by encounter of the published solve only: a field solved for its gradient or time
        # biases alone has none (the first one's are published when there is no second pass)
        radius, min_pairs = self.time_robust.gradient_radius_cells, self.time_robust.min_pairs
        last = radius == 0 and not self.time_robust.use_along_track  # no second pass can follow
        solution = self._solve(source, cell_rows, reference, scores=_pair_scores(pairs, geom.radars), sds=last)
        gradients = field_gradients(solution, cell_rows, source.cell_size_m, radius, min_pairs) if radius > 0 else None
        self._time_biases(pairs, solution, cell_rows, geom, reference, gradients, source.cell_size_m, min_pairs)
        along = self.time_robust.use_along_track and np.isfinite(self.time_bias_).any()
        if along or gradients:
            # second pass: the along-track offsets, corrected for the time biases, as more information;
            # every offset moved to its cell's centre by the first field's gradient
            tau = np.nan_to_num(self.time_bias_) if along else None
            tau_sd = np.nan_to_num(self.time_bias_sd_, nan=1e3) if along else None
            sets_s = 0.0  # the passes' cell sets (their solves are in solve_s)
            passes = GRADIENT_PASSES if gradients else 1
            for again in range(passes):
                t3 = time.perf_counter()
                if again:  # the gradient of the field solved from offsets already moved to the centres
                    gradients = field_gradients(solution, cell_rows, source.cell_size_m, radius, min_pairs)
                cell_rows = sorted(source.map_parts("segment_pairs", cross_sets_part, geom.radars, tau, tau_sd,
                                                    gradients, source.cell_size_m),
                                   key=lambda r: r["cell"])
                sets_s += time.perf_counter() - t3
                solution = self._solve(source, cell_rows, reference,
                                       scores=_pair_scores(pairs, geom.radars, tau, tau_sd, gradients, source.cell_size_m),
                                       sds=again == passes - 1)
            t3 = time.perf_counter()
            source.write_stage("cross_track_sets", cell_sets_table(cell_rows, geom))
            self.timings_["along_track_pass_s"] = (self.timings_.get("along_track_pass_s", 0.0) + sets_s
                                                   + time.perf_counter() - t3)
        elif not last:  # no second pass after all (no gradient, no time biases): the first field, with its sds
            solution = self._solve(source, cell_rows, reference, scores=_pair_scores(pairs, geom.radars))
        return solution, cell_rows, pairs

    def _time_biases(self, pairs: pl.DataFrame, solution, cell_rows, geom, reference, gradients: dict | None = None,
                     cell_size_m: float | None = None, min_pairs: int = 0) -> None:
        """The relative time biases from the pairs' along-track offsets and the field ``solution``, at
        the pairs whose radars both have at least ``min_pairs`` pairs in the cell (``supported_keys``:
        where the field is published; elsewhere a direction of the field can be held by the solve's
        ridge alone, and the time biases would take its rounding noise for a shift)."""
        keep = supported_keys(solution.keys, cell_rows, min_pairs)
        shift = {(cell_rows[k]["cell"], r): s for ((k, r), s, ok) in zip(solution.keys, solution.shift, keep) if ok}
        index = {r: i for i, r in enumerate(geom.radars)}
        timed = pairs.filter(pl.col("along_m").is_not_null() & (pl.col("speed_mps") > 50.0))
        if gradients and timed.height:  # the field at each piece's middle, not at its cell's centre
            change = centre_corrections(timed, np.array([index[r] for r in timed["radar_a"]]),
                                        np.array([index[r] for r in timed["radar_b"]]), gradients, cell_size_m)
        else:
            change = np.zeros((timed.height, 2))
        ra, rb, diff, var = [], [], [], []
        for row, dc in zip(timed.iter_rows(named=True), change):
            a, b = index[row["radar_a"]], index[row["radar_b"]]
            s_a, s_b = shift.get((row["cell"], a)), shift.get((row["cell"], b))
            if s_a is None or s_b is None:
                continue
            d = np.array([row["direction_east"], row["direction_north"]])
            v = row["speed_mps"]
            ra.append(a)
            rb.append(b)
            diff.append((d @ (s_b - s_a + dc) - row["along_m"]) / v)  # tau_b - tau_a
            var.append(row["along_var_m2"] / v**2)
        if not diff:
            self.warnings_.append("no segment pairs overlap in time in a cell with time_robust.min_pairs pairs of both "
                                  "radars: time biases not estimated")
            self.time_residual_factor_ = float("nan")
            self.time_bias_, self.time_bias_sd_ = np.full(len(geom.radars), np.nan), np.full(len(geom.radars), np.nan)
            return
        tau, sd, factor = time_biases(np.array(ra), np.array(rb), np.array(diff), np.array(var), len(geom.radars),
                                      self.gauge.kind, reference)
        self.time_bias_, self.time_bias_sd_, self.time_residual_factor_ = tau, sd, factor

    @property
    def _time_gauge(self) -> str:
        if self.gauge.kind == "reference":
            return f"; time: radar {self.gauge.reference_radar} taken as unbiased in time"
        return "; time: time biases sum to zero over the radars"

    def _radar_bias(self, counts: pl.DataFrame) -> pl.DataFrame:
        """The nonparametric summary, with the relative time biases."""
        table = super()._radar_bias(counts)
        index = {r: i for i, r in enumerate(self.geometry_.radars)}
        tau = [float(self.time_bias_[index[r]]) for r in table["radar"]]
        sd = [float(self.time_bias_sd_[index[r]]) for r in table["radar"]]
        return table.with_columns(
            pl.Series("time_bias_s", tau).fill_nan(None), pl.Series("time_bias_sd_s", sd).fill_nan(None)
        )


def _pair_scores(pairs: pl.DataFrame, radars: tuple[str, ...], tau: np.ndarray | None = None,
                 tau_sd: np.ndarray | None = None, gradients: dict | None = None, cell_size_m: float | None = None):
    """The per-encounter scores of the pairs' measurements (``pair_measurements``, as the cells'
    quadratics were built: ``cross_track.pair_scores``) as a function of the solution's shifts and
    its unknown index keyed (cell col, cell row, radar), for the sandwich sds."""
    index = {r: i for i, r in enumerate(radars)}
    ra, rb, vectors, values, variances, row = pair_measurements(pairs, index, tau, tau_sd, gradients, cell_size_m)
    col, cell_row = pairs["cell_col"].to_numpy()[row], pairs["cell_row"].to_numpy()[row]
    cluster = pairs["encounter_id"].rank("dense").to_numpy().astype(np.int64)[row] - 1

    def scores(shift: np.ndarray, unknown_index: dict):
        ua = unknown_positions(unknown_index, col, cell_row, ra)
        ub = unknown_positions(unknown_index, col, cell_row, rb)
        return pair_scores(ua, ub, vectors, values, variances, shift, cluster, int(cluster.max()) + 1 if cluster.size else 0)

    return scores
