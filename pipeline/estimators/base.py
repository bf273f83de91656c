"""What every estimator shares: the data source it reads, its errors, its result tables.

An estimator is configured by keyword arguments stored as given; ``fit(source)``
learns and returns the estimator; learned results end with an underscore
(``radar_bias_``, ``bias_field_``, ``warnings_``, ``gauge_``). It never opens a
file, a database or a cluster itself: the ``source`` maps its pure per-partition
function over the warehouse partitions (serially, or as Dask tasks).
"""

from __future__ import annotations

from typing import Any, Callable, Protocol

from pipeline.estimators.measurement import NetworkGeometry
from pipeline.geometry import Frame


class EstimationError(ValueError):
    """Too little or unusable data for an estimate; the message says what is missing."""


class PartSource(Protocol):
    """Partitions of a stage table, and a way to run a function over each."""

    geometry: NetworkGeometry
    frame: Frame
    cell_size_m: float

    def map_parts(self, table: str, fn: Callable[..., list], *args: Any) -> list:
        """Concatenated ``fn(part_table, *args)`` over the partitions of ``table``, in partition order."""
        ...

    def query(self, sql: str):
        """A small aggregate over the stage tables, as a polars frame (the edge runs it in DuckDB)."""
        ...


# contract column names of each parametric term
TERM_COLUMNS = {
    "range": ("range_bias_m", "range_bias_sd_m"),
    "gain": ("range_gain_ppm", "range_gain_sd_ppm"),
    "azimuth": ("azimuth_bias_deg", "azimuth_bias_sd_deg"),
    "time": ("time_bias_s", "time_bias_sd_s"),
}
