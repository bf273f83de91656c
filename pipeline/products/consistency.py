"""A truth-free quality figure: how far apart different radars put the same aircraft.

Each radar's track of an encounter is smoothed and evaluated at the encounter's common
epochs (``estimators.synchronised``, the trajectory model); at each epoch the distance between every
two radars' synchronised positions is taken. Its RMS, overall, per radar pair and per
cell, before and after a correction, says whether the radars now agree.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.config import NonparametricConfig
from pipeline.estimators.encounter_fit import at_fitted_heights
from pipeline.estimators.partitions import encounters_from_table
from pipeline.estimators.synchronised import synchronised_positions


def synchronised_distances(encounter_plots: pl.DataFrame, epochs: pl.DataFrame, geom, frame,
                           cfg: NonparametricConfig, cell_size_m: float, height_fit=None,
                           known_heights: dict | None = None) -> pl.DataFrame:
    """One row per epoch and pair of radars: the distance between their synchronised positions
    (with ``height_fit``, at each encounter's fitted true heights; ``known_heights`` by encounter
    id where they are fitted already)."""
    parts = synchronised_positions(encounters_from_table(encounter_plots.to_arrow(), geom, frame), epochs.to_arrow(),
                                   geom, cfg, cell_size_m, height_fit, known_heights)
    if not parts:
        return pl.DataFrame(schema={"radar_a": pl.Utf8, "radar_b": pl.Utf8, "distance_m": pl.Float64, "cell_col": pl.Int64,
                                    "cell_row": pl.Int64})
    t = parts[0].select("encounter_id", "epoch_s", "radar", "east_m", "north_m", "cell_col", "cell_row")
    pairs = t.join(t, on=["encounter_id", "epoch_s"], suffix="_b").filter(pl.col("radar") < pl.col("radar_b"))
    return pairs.select(
        pl.col("radar").alias("radar_a"), "radar_b",
        ((pl.col("east_m") - pl.col("east_m_b")) ** 2 + (pl.col("north_m") - pl.col("north_m_b")) ** 2).sqrt().alias("distance_m"),
        "cell_col", "cell_row",
    )


def fitted_heights(encounter_plots: pl.DataFrame, geom, frame, height_fit, kept: dict | None = None) -> dict | None:
    """Each encounter's height unknowns (by encounter id), fitted once for the figures before and
    after a correction (a correction moves plots, not heights); those in ``kept`` (by encounter id:
    the field estimators' height pass, same settings) are taken as they are. None without height
    unknowns."""
    if height_fit is None:
        return None
    encounters = encounters_from_table(encounter_plots.to_arrow(), geom, frame)
    _, fitted = at_fitted_heights(encounters, geom, height_fit, kept)
    return {d.encounter_id: values for d, (_, values) in zip(encounters, fitted)}


def summary(distances: pl.DataFrame) -> dict:
    """RMS of the distances overall, per radar pair and per cell, with counts."""
    rms = lambda col: (col**2).mean().sqrt()  # noqa: E731
    per_pair = distances.group_by(["radar_a", "radar_b"]).agg(rms(pl.col("distance_m")).alias("rms_m"), pl.len().alias("n")).sort(["radar_a", "radar_b"])
    per_cell = distances.group_by(["cell_col", "cell_row"]).agg(rms(pl.col("distance_m")).alias("rms_m"), pl.len().alias("n")).sort(["cell_col", "cell_row"])
    return {
        "rms_m": float(np.sqrt(np.mean(distances["distance_m"].to_numpy() ** 2))) if distances.height else float("nan"),
        "n": distances.height,
        "per_pair": per_pair.to_dicts(),
        "per_cell": per_cell.to_dicts(),
    }


