"""A catalog written before a versions column existed (plot_account, issue 22) still reads and
takes new versions: the column is NULL in its old rows."""

from __future__ import annotations

from datetime import datetime, timezone

import pyarrow as pa

from pipeline import schemas
from pipeline.warehouse import Warehouse
from pipeline.warehouse.layout import write_table_atomic


def test_an_old_catalog_reads_with_the_new_column_null_and_takes_a_new_version(tmp_path):
    wh = Warehouse.open(tmp_path / "wh", create=True)
    old_schema = pa.schema([f for f in schemas.VERSIONS.schema if f.name != "plot_account"])
    old = pa.Table.from_pylist([{"version": 1, "created_at": datetime(2026, 3, 1, tzinfo=timezone.utc),
                                 "algorithm": "parametric"}], schema=old_schema)
    write_table_atomic(old, wh.catalog_path)
    catalog = wh.read_catalog()
    assert catalog.schema == schemas.VERSIONS.schema and catalog.column("plot_account").to_pylist() == [None]
    version = wh.publish(schemas.RADAR_BIAS.schema.empty_table(), schemas.BIAS_FIELD.schema.empty_table(),
                         {"algorithm": "parametric", "plot_account": "{}"})
    assert version == 2
    assert wh.read_catalog().column("plot_account").to_pylist() == [None, "{}"]
