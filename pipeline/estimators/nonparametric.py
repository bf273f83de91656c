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
from pipeline.estimators.base import EstimationError, PartSource
from pipeline.estimators.cell_sets import (
    accumulate_cell,
    position_information,
    set_dimension,
    smooth_and_evaluate,
    smooth_and_evaluate_cubic,
)
from pipeline.estimators.field_solve import CellSet, solve_field
from pipeline.estimators.measurement import NetworkGeometry, plot_points, predict
from pipeline.estimators.parametric import encounters_from_table

log = logging.getLogger(__name__)


def tuples_part(
    plots: pa.Table, epochs: pa.Table | None, geom: NetworkGeometry, frame: geometry.Frame, cfg: NonparametricConfig,
    cell_size_m: float,
) -> list[pl.DataFrame]:
    """One encounter partition: every radar's polyline evaluated at the encounter's epochs."""
    if epochs is None or epochs.num_rows == 0:
        return []
    ep = pl.from_arrow(epochs)
    wanted = {(e, r): g["epoch_s"].to_numpy() for (e, r), g in ep.group_by(["encounter_id", "radar"], maintain_order=True)}
    rows = []
    for enc in encounters_from_table(plots, geom, frame):
        info = position_information(geom, enc.points)
        for radar_idx in np.unique(enc.points.radar):
            radar = geom.radars[radar_idx]
            epochs_s = wanted.get((enc.encounter_id, radar))
            if epochs_s is None:
                continue
            sel = enc.points.radar == radar_idx
            if sel.sum() < 4:
                continue
            knot = max(cfg.polyline_knot_s, 2.0 * float(geom.rotation_s[radar_idx]))
            smoother = smooth_and_evaluate_cubic if cfg.smoothing == "cubic" else smooth_and_evaluate
            z, W = smoother(
                enc.time_s[sel], enc.points.measured_xy[sel], info[sel], epochs_s, knot, cfg.sigma_acceleration_mps2
            )
            rows.append(
                pl.DataFrame(
                    {
                        "encounter_id": enc.encounter_id, "epoch_s": epochs_s, "radar": radar,
                        "east_m": z[:, 0], "north_m": z[:, 1],
                        "w_ee": W[:, 0, 0], "w_en": W[:, 0, 1], "w_nn": W[:, 1, 1],
                        "height_m": np.interp(epochs_s, enc.time_s, enc.height_m),
                    }
                )
            )
    if not rows:
        return []
    t = pl.concat(rows)
    # the tuple's cell: the cell of the mean position of its radars' measurements
    means = t.group_by(["encounter_id", "epoch_s"]).agg(
        pl.col("east_m").mean().alias("_e"), pl.col("north_m").mean().alias("_n"), pl.len().alias("_k")
    ).filter(pl.col("_k") >= 2)
    t = t.join(means, on=["encounter_id", "epoch_s"], how="inner").with_columns(
        (pl.col("_e") / cell_size_m).floor().cast(pl.Int64).alias("cell_col"),
        (pl.col("_n") / cell_size_m).floor().cast(pl.Int64).alias("cell_row"),
    )
    return [t.drop("_e", "_n", "_k")]


def cells_part(tuples: pa.Table, n_radars: int) -> list[dict]:
    """One group of cells: the uncertainty set of each cell."""
    df = pl.from_arrow(tuples).sort(["cell", "encounter_id", "epoch_s", "radar"])
    out = []
    for (cell,), g in df.group_by(["cell"], maintain_order=True):
        radar_idx = g["radar_idx"].to_numpy()
        present = np.unique(radar_idx)
        local = np.searchsorted(present, radar_idx)
        z = np.stack([g["east_m"].to_numpy(), g["north_m"].to_numpy()], axis=1)
        W = np.stack(
            [np.stack([g["w_ee"].to_numpy(), g["w_en"].to_numpy()], 1), np.stack([g["w_en"].to_numpy(), g["w_nn"].to_numpy()], 1)],
            axis=1,
        )
        tuple_id = g.select(pl.struct("encounter_id", "epoch_s").rank("dense"))[:, 0].to_numpy()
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


class NonparametricEstimator:
    name = "nonparametric"

    def __init__(self, *, config: NonparametricConfig, gauge: GaugeConfig, progress=None):
        self.config = config
        self.gauge = gauge
        self.progress = progress

    def fit(self, source: PartSource) -> "NonparametricEstimator":
        geom, frame, cfg = source.geometry, source.frame, self.config
        self.timings_ = {}
        self.warnings_: list[str] = []
        reference = self._reference(geom)
        t0 = time.perf_counter()
        if self.progress:
            self.progress(0, 3)
        parts = source.map_parts(("encounter_plots", "epochs"), tuples_part, geom, frame, cfg, source.cell_size_m)
        if not parts:
            raise EstimationError(
                "no encounters: the nonparametric estimator needs aircraft seen by at least two radars over a "
                "common span (run the stages after ingesting plots of two or more radars)"
            )
        size = int(source.cell_size_m)
        tuples = pl.concat(parts).with_columns(pl.format(f"{size}_E{{}}_N{{}}", "cell_col", "cell_row").alias("cell"))
        # cell groups: a fixed arithmetic hash of the cell's column and row (stable across runs)
        tuples = tuples.with_columns(
            ((pl.col("cell_col") * 7919 + pl.col("cell_row") * 104729) % cfg.cell_groups).abs().alias("cell_group")
        )
        source.write_stage("tuples", tuples.to_arrow(), partition_by="cell_group")
        self.timings_["tuples_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        if self.progress:
            self.progress(1, 3)
        sets = source.map_parts("tuples", _cells_with_index, geom.radars, len(geom.radars))
        self.timings_["cell_sets_s"] = time.perf_counter() - t1
        cell_rows = sorted(sets, key=lambda r: r["cell"])
        source.write_stage("cell_sets", _cell_sets_table(cell_rows, geom))
        solution = self._solve(cell_rows, reference)
        self._store(source, solution, cell_rows, cfg.min_tuples)
        self.n_tuples_ = int(tuples.select(pl.struct("encounter_id", "epoch_s").n_unique()).item())
        self.n_encounters_ = int(tuples["encounter_id"].n_unique())
        self.used_encounters_ = tuples["encounter_id"].unique().sort().to_list()
        self.bias_field_ = self._field_table()
        return self

    def _reference(self, geom: NetworkGeometry) -> int | None:
        if self.gauge.kind != "reference":
            return None
        if self.gauge.reference_radar not in geom.radars:
            raise EstimationError(f"gauge reference radar {self.gauge.reference_radar!r} is not a known site")
        return geom.radars.index(self.gauge.reference_radar)

    def _solve(self, cell_rows: list[dict], reference: int | None):
        """Stage 2 over the cells' quadratics (cell_sets or cross_track_sets rows)."""
        t0 = time.perf_counter()
        if self.progress:
            self.progress(2, 3)
        sets = [
            CellSet(r["cell"], r["cell_col"], r["cell_row"], tuple(r["radar_idx"]),
                    np.array(r["a"]).reshape(2 * len(r["radar_idx"]), -1), np.array(r["b"]), r["c"],
                    tuple(r["n_by_radar"]), r["dof"])
            for r in cell_rows
        ]
        cfg = self.config
        solution = solve_field(sets, gauge=self.gauge.kind, reference=reference, method=cfg.lambda_method,
                               fallback=cfg.lambda_fallback, n_probes=cfg.sd_probes)
        self.timings_["solve_s"] = time.perf_counter() - t0
        self.timings_["final_solve_s"] = solution.solve_s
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
        for (k, radar), shift, sd in zip(sol.keys, sol.shift, sol.sd):
            cs = self.cell_rows_[k]
            n = cs["n_by_radar"][cs["radar_idx"].index(radar)]
            if n < self.min_count_:
                continue
            rows.append((radar, cs["cell"], cs["cell_col"], cs["cell_row"], cs["mean_height_m"], shift, sd, n))
        if not rows:
            raise EstimationError("no grid cell has enough support (nonparametric.min_tuples, time_robust.min_pairs) for a field")
        radar_idx = np.array([r[0] for r in rows])
        east = (np.array([r[2] for r in rows]) + 0.5) * self.cell_size_m_
        north = (np.array([r[3] for r in rows]) + 0.5) * self.cell_size_m_
        height = np.array([r[4] for r in rows])
        ecef = geometry.horizontal_to_ecef(self.frame_, east, north, height)
        lat, lon, _ = geometry.ecef_to_geodetic(ecef)
        up = self.frame_.to_enu(ecef)[:, 2]
        pts = plot_points(self.frame_, radar_idx, east, north, up, lat, lon)
        _, _, d_rho, d_az = predict(geom, pts, pts.measured_xy)
        shift = np.stack([r[5] for r in rows])
        sd = np.stack([r[6] for r in rows])
        local = np.einsum("kij,kj->ki", np.stack([d_rho, d_az], axis=1), shift)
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

    def radar_bias_table(self, counts: pl.DataFrame) -> pl.DataFrame:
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

    def bias_field_table(self, cell_counts=None, frame=None, cell_size_m=None) -> pl.DataFrame:
        """The published field (the arguments are the parametric estimator's, unused here)."""
        return self.bias_field_.drop("_d_rho_e", "_d_rho_n", "_d_az_e", "_d_az_n")


def _cells_with_index(tuples: pa.Table, radars: tuple[str, ...], n_radars: int) -> list[dict]:
    index = {r: i for i, r in enumerate(radars)}
    df = pl.from_arrow(tuples).with_columns(pl.col("radar").replace_strict(index, return_dtype=pl.Int64).alias("radar_idx"))
    return cells_part(df.to_arrow(), n_radars)


def _cell_sets_table(rows: list[dict], geom: NetworkGeometry) -> pa.Table:
    return pa.Table.from_pylist(
        [
            {**{k: v for k, v in r.items() if k != "radar_idx"}, "radars": [geom.radars[i] for i in r["radar_idx"]]}
            for r in rows
        ]
    )
