"""The order of DuckDB's ``ORDER BY a, b, ...`` (ascending, NULLS LAST) for an Arrow table's rows,
as indices: the partitioned stages sort their rows here rather than in DuckDB (``executor``).

Why: DuckDB sorts a wide row whole, moving every column through the sort (``encounter_plots``:
3.1M rows of 15 columns, 2.4 s of CPU of the stage's 6.3 s on the network-day); here only the
keys are sorted (one ``np.lexsort`` over integer ranks and numbers) and the columns gathered once.

The same order as DuckDB's: numbers by value, NaN after every number (DuckDB and numpy both put
it there), NULL after everything; text by its UTF-8 bytes (DuckDB's default collation, and
Arrow's). Rows equal in every key keep their order in the table (DuckDB leaves theirs undefined:
a stage's ORDER BY names a unique key, so there are none).
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


def sort_keys(table: pa.Table, columns: list[str]) -> list[np.ndarray]:
    """Per column, one or two numpy keys whose ascending order is the column's ORDER BY order:
    for a column with NULLs, first whether the value is NULL (so NULLs sort last)."""
    keys = []
    for name in columns:
        column = table.column(name)
        if column.null_count:
            keys.append(np.asarray(column.is_null()))
        keys.append(_values(column))
    return keys


def _values(column: pa.ChunkedArray) -> np.ndarray:
    """The column as numbers in its own order (a NULL's place holds any value: its NULL key sorts it)."""
    kind = column.type
    if pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_boolean(kind):
        return column.to_numpy(zero_copy_only=False) if not column.null_count else \
            pc.fill_null(column, pa.scalar(0, kind) if not pa.types.is_boolean(kind) else False).to_numpy()
    if pa.types.is_timestamp(kind) or pa.types.is_date(kind) or pa.types.is_time(kind):
        return _values(pc.cast(column, pa.int64() if kind.bit_width == 64 else pa.int32()))
    # text and anything else Arrow sorts: each value's rank among the distinct values
    encoded = pc.dictionary_encode(column).combine_chunks()
    rank = np.empty(len(encoded.dictionary), np.int64)
    rank[np.asarray(pc.sort_indices(encoded.dictionary))] = np.arange(len(encoded.dictionary))
    return rank[pc.fill_null(encoded.indices, 0).to_numpy()] if len(rank) else np.zeros(len(column), np.int64)


def order_of(keys: list[np.ndarray], rows: np.ndarray) -> np.ndarray:
    """The row indices ``rows`` in the order of ``keys`` (``sort_keys``, first key first); rows
    equal in every key in their order in ``rows``."""
    if not keys:
        return rows
    return rows[np.lexsort([k[rows] for k in keys[::-1]])]
