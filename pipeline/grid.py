"""The grid: square cells in the network-local East-North plane, and their ids.

A cell is ``(col, row) = (floor(east_m / size), floor(north_m / size))``; its id is
``'<size>_E<col>_N<row>'`` (the size as a whole number of metres), so ids are stable for
a given grid configuration. This module is the one place that makes, parses or centres
them: in Python, and in SQL as the DuckDB macros ``SQL_MACROS`` (every warehouse connection
has them), which ``sql/grid.sql`` and ``sql/encounter_plots.sql`` call.
"""

from __future__ import annotations

import numpy as np
import polars as pl

CELL_PATTERN = r"_E(-?\d+)_N(-?\d+)"  # what follows the size in a cell id

# the same in SQL: grid_index(x, size) a column or row, grid_cell(east, north, size) the id
SQL_MACROS = (
    "CREATE OR REPLACE MACRO grid_index(x, size) AS floor(x / size)::BIGINT",
    "CREATE OR REPLACE MACRO grid_cell(east, north, size) AS "
    "concat(size::BIGINT, '_E', grid_index(east, size), '_N', grid_index(north, size))",
)


def cell_index(east_m, north_m, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Column and row (int64) of the cells holding the points (east_m, north_m)."""
    return (np.floor(np.asarray(east_m) / size_m).astype(np.int64),
            np.floor(np.asarray(north_m) / size_m).astype(np.int64))


def cell_index_exprs(east: pl.Expr, north: pl.Expr, size_m: float) -> tuple[pl.Expr, pl.Expr]:
    """The same as ``cell_index``, as polars expressions named ``cell_col`` and ``cell_row``."""
    return ((east / size_m).floor().cast(pl.Int64).alias("cell_col"),
            (north / size_m).floor().cast(pl.Int64).alias("cell_row"))


def cell_id_expr(size_m: float, col: str = "cell_col", row: str = "cell_row") -> pl.Expr:
    """A polars expression making the cell id from integer columns ``col`` and ``row``, named ``cell``."""
    return pl.format(f"{int(size_m)}_E{{}}_N{{}}", col, row).alias("cell")


def parse_cells(cells: pl.Series) -> tuple[np.ndarray, np.ndarray]:
    """Column and row (int64) of each cell id."""
    groups = cells.str.extract_groups(CELL_PATTERN)
    return (groups.struct.field("1").cast(pl.Int64).to_numpy(),
            groups.struct.field("2").cast(pl.Int64).to_numpy())


def cell_centres(col, row, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """East and north (m, network frame) of the centres of cells (col, row)."""
    return (np.asarray(col) + 0.5) * size_m, (np.asarray(row) + 0.5) * size_m


def cell_group_expr(n_groups: int) -> pl.Expr:
    """A fixed arithmetic hash of a cell's column and row into ``n_groups`` partitions (stable across
    runs), named ``cell_group``: the cells of one group make one task of the uncertainty sets."""
    return ((pl.col("cell_col") * 7919 + pl.col("cell_row") * 104729) % n_groups).abs().alias("cell_group")
