"""Synchronised positions: every radar's smoothed track of an encounter at the encounter's epochs.

Radars measure at different instants; evaluating each radar's track, smoothed by the
trajectory model (``trajectory.smooth_track``), at the common epochs of ``sql/epochs.sql``
makes "artificial" simultaneous measurements. The nonparametric estimator builds its
tuples from them; the consistency figure measures how far apart the radars put them.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline.config import NonparametricConfig
from pipeline.estimators.encounter_fit import EncounterData, FitSettings, at_fitted_heights
from pipeline.estimators.measurement import NetworkGeometry, position_information
from pipeline.estimators.trajectory import smooth_track
from pipeline.grid import cell_index_exprs


def synchronised_positions(
    encounters: list[EncounterData], epochs: pa.Table | None, geom: NetworkGeometry, cfg: NonparametricConfig,
    cell_size_m: float, height_fit: FitSettings | None = None, known_heights: dict | None = None,
    fitted_now: dict | None = None, compiled: bool = True,
) -> list[pl.DataFrame]:
    """One encounter partition (split into encounters, ``partitions.encounters_from_table``): every
    radar's smoothed track evaluated at the encounter's epochs.

    With ``height_fit`` (settings with height unknowns) the plots are first placed at each
    encounter's fitted true heights (``encounter_fit.at_fitted_heights``; ``known_heights``:
    those already fitted, by encounter id; ``fitted_now`` gets the fits of the others, by
    encounter id): reported altitudes are pressure altitudes, and a height error moves each
    radar's plots differently. ``compiled``: the plots raised and the tracks smoothed in compiled
    loops (False: the numpy references, as the benchmark's plain reference runs them).

    Returns (in a list, as a partition function does) one frame of tuples rows: encounter_id,
    epoch_s, radar, east_m, north_m (the synchronised position), w_ee, w_en, w_nn (its 2x2
    information), height_m, cell_col, cell_row (the cell of the tuple's mean position)."""
    if epochs is None or epochs.num_rows == 0:
        return []
    ep = pl.from_arrow(epochs)
    wanted = {(e, r): g["epoch_s"].to_numpy() for (e, r), g in ep.group_by(["encounter_id", "radar"], maintain_order=True)}
    rows = []
    if height_fit is not None:
        encounters, _ = at_fitted_heights(encounters, geom, height_fit, known_heights, fitted_now, compiled)
    for enc in encounters:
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
            z, W = smooth_track(cfg.smoothing, enc.time_s[sel], enc.points.measured_xy[sel], info[sel], epochs_s,
                                knot, cfg.sigma_acceleration_mps2, compiled)
            rows.append((enc.encounter_id, radar, epochs_s, z, W, np.interp(epochs_s, enc.time_s, enc.height_m)))
    if not rows:
        return []
    # one frame of all the tracks' columns (a frame per track costs more than its smoothing)
    n = [r[2].size for r in rows]
    t = pl.DataFrame(
        {
            "encounter_id": pl.Series([r[0] for r in rows], dtype=pl.Utf8).gather(np.repeat(np.arange(len(rows)), n)),
            "epoch_s": np.concatenate([r[2] for r in rows]),
            "radar": pl.Series([r[1] for r in rows], dtype=pl.Utf8).gather(np.repeat(np.arange(len(rows)), n)),
            "east_m": np.concatenate([r[3][:, 0] for r in rows]),
            "north_m": np.concatenate([r[3][:, 1] for r in rows]),
            "w_ee": np.concatenate([r[4][:, 0, 0] for r in rows]),
            "w_en": np.concatenate([r[4][:, 0, 1] for r in rows]),
            "w_nn": np.concatenate([r[4][:, 1, 1] for r in rows]),
            "height_m": np.concatenate([r[5] for r in rows]),
        }
    )
    # the tuple's cell: the cell of the mean position of its radars' measurements
    means = t.group_by(["encounter_id", "epoch_s"]).agg(
        pl.col("east_m").mean().alias("_e"), pl.col("north_m").mean().alias("_n"), pl.len().alias("_k")
    ).filter(pl.col("_k") >= 2)
    t = t.join(means, on=["encounter_id", "epoch_s"], how="inner").with_columns(
        *cell_index_exprs(pl.col("_e"), pl.col("_n"), cell_size_m)
    )
    return [t.drop("_e", "_n", "_k")]
