"""The yardstick of the field estimates: the same estimator, plain, in one process.

The nonparametric or time-robust estimator's own fit (stage 1, the cell sets, every stage-2
solve) with its partitions taken one after another in this process (``WarehouseParts``
without a cluster: no Dask) and every per-encounter kernel in its numpy reference
(``compiled=False``: plots raised to their heights by ``measurement.raised``'s numpy Newton,
tracks smoothed by ``trajectory.smooth_spline``'s numpy code, the time-robust segment pairs by
``trajectory.segment_line`` and ``cross_track.pair_lines``). Stage 2 is the one solver both
share (``field_solve``, scipy). The heights are those kept in ``encounter_heights`` for the
same settings: run after the estimate, as `radar-bias benchmark` does, the reference fits none
of them (the estimate fitted those it did not find kept), so its time leaves that work out and
the ratio printed is a lower bound where the estimate fitted heights.
It writes the estimator's stage tables (tuples, cell sets, segment pairs) again, as the
estimate does, and publishes nothing. `radar-bias benchmark` runs it beside each field
estimate and prints the ratio of their times and how far apart their fields are.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline.config import Config
from pipeline.estimators.base import Estimator, make_estimator
from pipeline.warehouse import Warehouse
from pipeline.warehouse.cluster import WarehouseParts

FIELD_ALGORITHMS = ("nonparametric", "time-robust")


@dataclass
class FieldReference:
    """The plainly fitted estimator (its ``bias_field_``, ``time_bias_``, ...) and its wall time."""

    estimator: Estimator
    seconds: float


def field_reference(warehouse: Warehouse, config: Config, algorithm: str) -> FieldReference:
    """Fit the field estimator ``algorithm`` in this process, serially, with its numpy kernels.

    Raises ValueError for an algorithm other than the field estimators (``FIELD_ALGORITHMS``);
    the estimator's own EstimationError where the data do not allow a field."""
    if algorithm not in FIELD_ALGORITHMS:
        raise ValueError(f"the plain reference is for the field estimators ({', '.join(FIELD_ALGORITHMS)}), "
                         f"not {algorithm!r}: the parametric one has reference_fit")
    configured = make_estimator(algorithm, config)
    estimator = type(configured)(**{**vars(configured), "compiled": False})
    t0 = time.perf_counter()
    with contextlib.closing(WarehouseParts(warehouse, config, None)) as source:
        estimator.fit(source)
    return FieldReference(estimator, time.perf_counter() - t0)


def field_apart(reference: Estimator, estimate: Estimator) -> dict[str, float]:
    """How far apart two fits of one field estimator are, in the estimate's sds: the largest
    |difference| / sd over the (radar, cell) both publish, east and north (``shift``); with time
    biases, the largest over the radars (``time_bias``); and how many (radar, cell) only one of
    them publishes (``cells_only_one``)."""
    keys = ["radar", "cell"]
    a = estimate.bias_field_.select(*keys, "shift_east_m", "shift_north_m", "sd_east_m", "sd_north_m")
    b = reference.bias_field_.select(*keys, pl.col("shift_east_m").alias("ref_e"), pl.col("shift_north_m").alias("ref_n"))
    both = a.join(b, on=keys, how="inner")
    z = np.concatenate([np.abs(both["ref_e"] - both["shift_east_m"]) / both["sd_east_m"],
                        np.abs(both["ref_n"] - both["shift_north_m"]) / both["sd_north_m"]])
    out = {"shift": float(np.max(z)) if z.size else float("nan"),
           "cells_only_one": float(a.height + b.height - 2 * both.height)}
    if hasattr(estimate, "time_bias_"):
        with np.errstate(invalid="ignore"):
            tz = np.abs(reference.time_bias_ - estimate.time_bias_) / estimate.time_bias_sd_
        out["time_bias"] = float(np.nanmax(tz)) if np.isfinite(tz).any() else float("nan")
    return out
