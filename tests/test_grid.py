"""The grid's cell ids in Python are the ones sql/grid.sql writes."""

from __future__ import annotations

import duckdb
import numpy as np
import polars as pl

from pipeline import resource_dir
from pipeline.grid import SQL_MACROS, cell_centres, cell_id_expr, cell_index, parse_cells


def test_python_and_sql_make_the_same_cell_ids_and_parse_them_back():
    rng = np.random.default_rng(0)
    east, north = rng.uniform(-300e3, 300e3, 500), rng.uniform(-300e3, 300e3, 500)
    east[:3], north[:3] = [0.0, -1e-9, 20_000.0], [0.0, -20_000.0, 19_999.999]  # edges and negatives
    size = 20_000.0
    col, row = cell_index(east, north, size)
    ids = pl.DataFrame({"cell_col": col, "cell_row": row}).select(cell_id_expr(size))["cell"]
    con = duckdb.connect()
    for macro in SQL_MACROS:  # as every warehouse connection has them
        con.execute(macro)
    con.register("plots", pl.DataFrame({"plot_id": np.arange(500), "east_m": east, "north_m": north}).to_arrow())
    con.register("primary_plots", pl.DataFrame(schema={"plot_id": pl.Int64, "east_m": pl.Float64, "north_m": pl.Float64,
                                                       "status": pl.Utf8}).to_arrow())  # no linked primary plots
    con.execute(f"SET VARIABLE cell_size_m = {size}")
    sql = con.sql((resource_dir("sql") / "grid.sql").read_text()).pl().sort("plot_id")
    assert sql["cell"].to_list() == ids.to_list()
    assert ids[:3].to_list() == ["20000_E0_N0", "20000_E-1_N-1", "20000_E1_N0"]
    back_col, back_row = parse_cells(ids)
    np.testing.assert_array_equal(back_col, col)
    np.testing.assert_array_equal(back_row, row)
    ce, cn = cell_centres(col, row, size)
    assert np.all(np.abs(ce - east) <= size / 2) and np.all(np.abs(cn - north) <= size / 2)
