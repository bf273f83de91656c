"""pipeline/stages/row_order.py: the order of DuckDB's ORDER BY, for Arrow rows sorted by their keys."""

from __future__ import annotations

import duckdb
import numpy as np
import pyarrow as pa

from pipeline.stages.row_order import order_of, sort_keys


def _rows(n: int, seed: int) -> pa.Table:
    """Rows with few distinct values per key (so later keys decide), NULLs, NaN, -0.0, text that
    is a prefix of other text and non-ASCII text, timestamps; and a unique id last."""
    rng = np.random.default_rng(seed)
    words = ["", "a", "ab", "abc", "b", "B", "é", "z", "zz", "Ä", "0", "a b"]
    text = [None if rng.random() < 0.1 else words[rng.integers(len(words))] for _ in range(n)]
    number = rng.choice([-1.5, -0.0, 0.0, 2.0, np.inf, -np.inf, np.nan], n)
    number_mask = rng.random(n) < 0.1
    part = rng.integers(0, 3, n)
    stamp = rng.integers(0, 5, n) * 1_000_000
    return pa.table({
        "part": pa.array(part, pa.int64()),
        "text": pa.array(text, pa.string()),
        "number": pa.array(number, pa.float64(), mask=number_mask),
        "time": pa.array(stamp, pa.timestamp("us", tz="UTC")),
        "flag": pa.array(rng.random(n) < 0.5, mask=rng.random(n) < 0.1),
        "id": pa.array(rng.permutation(n), pa.int64()),
    })


def test_the_order_is_duckdbs_order_by():
    con = duckdb.connect()
    for seed in range(5):
        rows = _rows(3000, seed)
        con.register("rows", rows)
        for columns in (["part", "text", "number", "id"], ["text", "time", "flag", "id"], ["number", "part", "id"],
                        ["flag", "number", "text", "time", "id"]):
            expected = con.execute(f"SELECT id FROM rows ORDER BY {', '.join(columns)}").fetchnumpy()["id"]
            order = order_of(sort_keys(rows, columns), np.arange(rows.num_rows))
            assert (rows.column("id").to_numpy()[order] == expected).all(), (seed, columns)
        con.unregister("rows")


def test_a_subset_of_rows_keeps_the_order_and_ties_keep_theirs():
    rows = _rows(1000, 7)
    keys = sort_keys(rows, ["part", "text"])
    subset = np.flatnonzero(rows.column("part").to_numpy() == 1)[::-1]  # rows of one part, backwards
    order = order_of(keys, subset)
    assert sorted(order) == sorted(subset)
    text = rows.column("text").to_pylist()
    ranked = [(t is None, t or "") for t in (text[i] for i in order)]
    assert ranked == sorted(ranked)  # NULL last; text by code point (UTF-8 bytes)
    for a, b in zip(order, order[1:]):  # rows equal in every key: in the order given (backwards)
        if text[a] == text[b]:
            assert a > b
