"""Comparing a bias field with a simulation's truth, in the part that radar data can see.

The shifts of the radars in a cell are known only up to a common shift (the gauge), so
both the estimate and the truth are compared after removing, in every cell, the mean
shift of the radars published there: the relative shifts.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.grid import cell_centres, parse_cells


def relative_shift_error(field: pl.DataFrame, truth_east: np.ndarray, truth_north: np.ndarray) -> dict:
    """RMS of the relative-shift error over the published (cell, radar) rows, and of the true relative shifts.

    ``field``: bias_field rows (cell, shift_east_m, shift_north_m, ...); ``truth_*``: the true shift
    of each row. Cells with one radar carry no relative information and are left out.
    """
    f = field.select("cell", "shift_east_m", "shift_north_m", "n_samples").with_columns(
        pl.Series("te", truth_east), pl.Series("tn", truth_north)
    )
    f = f.with_columns(pl.len().over("cell").alias("_k")).filter(pl.col("_k") >= 2)
    rel = f.with_columns(
        [(pl.col(c) - pl.col(c).mean().over("cell")).alias(f"r_{c}") for c in ("shift_east_m", "shift_north_m", "te", "tn")]
    )
    err2 = (rel["r_shift_east_m"] - rel["r_te"]) ** 2 + (rel["r_shift_north_m"] - rel["r_tn"]) ** 2
    true2 = rel["r_te"] ** 2 + rel["r_tn"] ** 2
    rms_err = float(np.sqrt(err2.mean()))
    rms_true = float(np.sqrt(true2.mean()))
    return {"rms_error_m": rms_err, "rms_true_m": rms_true, "ratio": rms_err / rms_true if rms_true else float("nan"),
            "n_rows": rel.height, "n_cells": rel["cell"].n_unique()}


def field_errors(field: pl.DataFrame, truth: np.ndarray) -> pl.DataFrame:
    """Per bias_field row (cells with two or more radars): the relative-shift error east and north
    (each radar's shift minus the mean of the cell's rows, against the same of the truth ``truth``
    (n, 2)), the row's reported sds, and the true relative shift."""
    f = field.select("cell", "shift_east_m", "shift_north_m", "sd_east_m", "sd_north_m").with_columns(
        pl.Series("te", truth[:, 0]), pl.Series("tn", truth[:, 1]))
    f = f.filter(pl.len().over("cell") >= 2)
    rel = {c: pl.col(c) - pl.col(c).mean().over("cell") for c in ("shift_east_m", "shift_north_m", "te", "tn")}
    return f.select(
        (rel["shift_east_m"] - rel["te"]).alias("err_east"), (rel["shift_north_m"] - rel["tn"]).alias("err_north"),
        "sd_east_m", "sd_north_m", rel["te"].alias("true_east"), rel["tn"].alias("true_north"),
    )


def field_error_summary(rows: pl.DataFrame) -> dict:
    """Over ``field_errors`` rows and both coordinates: the RMSE, the RMS of the reported sds, their
    ratio, the RMS of error / sd (``z``: 1 when the sds are honest), the relative-shift error (RMSE
    over the RMS true relative shift) and the number of rows."""
    err = np.concatenate([rows["err_east"].to_numpy(), rows["err_north"].to_numpy()])
    sd = np.concatenate([rows["sd_east_m"].to_numpy(), rows["sd_north_m"].to_numpy()])
    true = np.concatenate([rows["true_east"].to_numpy(), rows["true_north"].to_numpy()])
    rmse, rms_sd = float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean(sd**2)))
    return {"rmse": rmse, "rms_sd": rms_sd, "ratio": rmse / rms_sd, "z": float(np.sqrt(np.mean((err / sd) ** 2))),
            "relative": rmse / float(np.sqrt(np.mean(true**2))), "n": rows.height}


def field_truth(field: pl.DataFrame, radars: dict, frame, cell_size_m: float, cell_heights: pl.DataFrame) -> np.ndarray:
    """True shifts (n, 2) of bias_field rows at their cells' centres, at the cells' mean aircraft
    heights (``cell_heights``: cell, h). ``radars``: radar id -> simulate.RadarTruth."""
    from pipeline.simulation.simulate import true_shifts

    f = field.join(cell_heights, on="cell", how="left")
    east, north = cell_centres(*parse_cells(f["cell"]), cell_size_m)
    return true_shifts(radars, frame, f["radar"].to_list(), east, north, f["h"].to_numpy())


CELL_HEIGHTS_SQL = "SELECT cell, avg(height_m) AS h FROM encounter_plots GROUP BY cell"
