"""The per-process cache of prepared partitions (``map_parts(..., prepare=...)``): a pass after the
first reuses what the same file gave, a rewritten file or another way of preparing is prepared
again, and the budget bounds what is kept."""

from __future__ import annotations

import os

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.estimators.base import Prepare
from pipeline.warehouse import cluster

CALLS: list[int] = []


def _rows_times(table: pa.Table, factor: int) -> int:
    CALLS.append(factor)
    return table.num_rows * factor


def test_a_prepared_partition_is_reused_until_its_file_changes(tmp_path):
    cluster._PREPARED.clear()
    CALLS.clear()
    path = str(tmp_path / "part-0.parquet")
    pq.write_table(pa.table({"x": list(range(10))}), path)
    budget = 1e6
    two, three = Prepare.of(_rows_times, 2), Prepare.of(_rows_times, 3)
    assert cluster._prepared(path, two, budget) == 20
    assert cluster._prepared(path, two, budget) == 20
    assert CALLS == [2]  # the second pass found it prepared
    assert cluster._prepared(path, three, budget) == 30  # prepared another way: its own entry
    assert CALLS == [2, 3]
    pq.write_table(pa.table({"x": list(range(7))}), path)  # the file rewritten (another size)
    os.utime(path, ns=(1, 1))
    assert cluster._prepared(path, two, budget) == 14
    assert CALLS == [2, 3, 2]
    cluster._PREPARED.clear()
    assert cluster._prepared(path, two, 0) == 14 and cluster._prepared(path, two, 0) == 14
    assert CALLS == [2, 3, 2, 2, 2] and not cluster._PREPARED  # a budget of 0 keeps nothing


class _Counted:
    """An argument that counts how often it is unpickled."""
    loads = 0

    def __reduce__(self):
        return (_unpickled, ())


def _unpickled() -> _Counted:
    _Counted.loads += 1
    return _Counted()


def _rows_times_arg(table: pa.Table, counted: _Counted, factor: int) -> list[int]:
    return [table.num_rows * factor]


def test_a_maps_arguments_are_unpickled_once_per_process_and_map(tmp_path):
    import cloudpickle

    path = str(tmp_path / "part-0.parquet")
    pq.write_table(pa.table({"x": list(range(10))}), path)
    packed = cloudpickle.dumps((_Counted(), 3))
    _Counted.loads = 0
    cluster._ARGS.clear()
    assert [cluster._run_packed((path,), _rows_times_arg, "map-a", packed) for _ in range(3)] == [[30]] * 3
    assert _Counted.loads == 1  # the map's three tasks on this process: one unpickling
    assert cluster._run_packed((path,), _rows_times_arg, "map-b", packed) == [30]
    assert _Counted.loads == 2  # another map: its own
    cluster._run_packed((path,), _rows_times_arg, "map-c", packed)
    assert len(cluster._ARGS) == 2  # the oldest map's arguments let go


def test_a_last_pass_takes_a_kept_partition_out_and_keeps_none_of_its_own(tmp_path):
    cluster._PREPARED.clear()
    CALLS.clear()
    first, second = str(tmp_path / "part-0.parquet"), str(tmp_path / "part-1.parquet")
    pq.write_table(pa.table({"x": list(range(10))}), first)
    pq.write_table(pa.table({"x": list(range(4))}), second)
    budget = 1e6
    kept, last = Prepare.of(_rows_times, 2), Prepare.of(_rows_times, 2, keep=False)
    assert kept.key == last.key  # one way of preparing: the last pass finds what the one before kept
    assert cluster._prepared(first, kept, budget) == 20
    assert len(cluster._PREPARED) == 1
    assert cluster._prepared(first, last, budget) == 20  # taken from the cache, not prepared again...
    assert CALLS == [2] and not cluster._PREPARED  # ...and out of it
    assert cluster._prepared(second, last, budget) == 8  # not kept before: prepared, and not kept
    assert CALLS == [2, 2] and not cluster._PREPARED


def test_a_field_estimate_leaves_no_partition_cached_where_the_parametric_keeps_all(tiny_network):
    """In one process (serial source) on the tiny network: after a parametric estimate every
    encounter_plots partition is kept (its passes reuse them); after a nonparametric estimate with a
    height refit (its first tuples pass keeps them for the refit, the last one takes them out) none
    is, nor after a time-robust estimate (its pairs pass, the only read: nothing kept)."""
    from pipeline.estimators import make_estimator
    from pipeline.warehouse.cluster import WarehouseParts

    cfg = tiny_network["config"]
    n_parts = len(WarehouseParts(tiny_network["warehouse"], cfg).part_files("encounter_plots"))
    cluster._PREPARED.clear()
    make_estimator("parametric", cfg).fit(WarehouseParts(tiny_network["warehouse"], cfg))
    assert len(cluster._PREPARED) == n_parts > 0
    refit = cfg.override(nonparametric__height_refits=1)
    make_estimator("nonparametric", refit).fit(WarehouseParts(tiny_network["warehouse"], refit))
    assert not cluster._PREPARED
    make_estimator("time-robust", cfg).fit(WarehouseParts(tiny_network["warehouse"], cfg))
    assert not cluster._PREPARED
