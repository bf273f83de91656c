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
