"""Dask: the local cluster or a given scheduler, and warehouse partitions as Dask tasks.

The only module that starts or connects to Dask. Tasks get the path of their own
Parquet partition and read it on the worker; only small arguments (the current
biases, the site geometry, the settings) and small results travel through the
scheduler. Results come back in partition order, so a run is deterministic
whatever the number of workers.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import uuid
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable

import cloudpickle
import pyarrow.parquet as pq

from pipeline.config import Config
from pipeline.estimators.base import Prepare
from pipeline.estimators.measurement import NetworkGeometry
from pipeline.faults import checkpoint
from pipeline.warehouse import Warehouse, WarehouseError
from pipeline.warehouse.layout import close_duckdb


@contextlib.contextmanager
def _sigint_held():
    """SIGINT blocked (held pending, not lost) while the block runs: the threads and worker
    processes started meanwhile inherit the mask, so a Ctrl-C at the terminal reaches only the
    driver (one line, not a traceback per worker); it is delivered when the block ends."""
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


@contextlib.contextmanager
def dask_client(config: Config, scheduler: str | None = None):
    """A distributed Client: to ``scheduler`` if given, else to a new LocalCluster of worker processes."""
    from distributed import Client, LocalCluster

    for name in ("distributed", "distributed.worker", "distributed.scheduler", "distributed.nanny"):
        logging.getLogger(name).setLevel(logging.ERROR)
    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except OSError as exc:
            raise WarehouseError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from None
        try:
            yield client
        finally:
            client.close()
        return
    # multiprocessing's resource tracker, started with the workers, warns at its exit about the
    # semaphores of workers that a closing cluster terminated (after a Ctrl-C): not the user's concern
    os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
    client = None
    with contextlib.ExitStack() as held:
        held.enter_context(_sigint_held())
        cluster = LocalCluster(
            n_workers=config.dask.n_workers,
            threads_per_worker=config.dask.threads_per_worker,
            processes=True,
            memory_limit=config.dask.memory_limit,
            dashboard_address=":0",
            silence_logs=logging.CRITICAL,  # a task's error reaches the client; workers that lose the scheduler (a Ctrl-C) say nothing
        )
        try:
            held.close()  # a Ctrl-C during the start-up arrives here, with the cluster to close
            client = Client(cluster)
            yield client
        finally:
            if client is not None:
                client.close()
            cluster.close()


# per process: prepared partitions, least recently used first: key -> (Parquet bytes, value)
_PREPARED: OrderedDict[tuple, tuple[int, Any]] = OrderedDict()


def _prepared(path: str, prepare: Prepare, budget_bytes: float) -> Any:
    """``prepare.fn(table, *prepare.args)`` of the partition at ``path``, from this process's cache
    when the same file (path, size, modification time) was prepared the same way before; kept for
    the next pass unless ``prepare.keep`` is False (then one kept before is taken out of the cache)."""
    stat = os.stat(path)
    key = (path, stat.st_size, stat.st_mtime_ns, prepare.key)
    if key in _PREPARED:
        if not prepare.keep:
            return _PREPARED.pop(key)[1]
        _PREPARED.move_to_end(key)
        return _PREPARED[key][1]
    value = prepare.fn(pq.read_table(path), *prepare.args)
    if prepare.keep and stat.st_size <= budget_bytes:
        _PREPARED[key] = (stat.st_size, value)
        while sum(size for size, _ in _PREPARED.values()) > budget_bytes:
            _PREPARED.popitem(last=False)
    return value


def _run_part(paths: tuple[str | None, ...], fn: Callable[..., list], args: tuple, prepare: Prepare | None = None,
              budget_bytes: float = 0.0) -> list:
    checkpoint("dask-task")
    if prepare is None:
        return fn(*[pq.read_table(p) if p else None for p in paths], *args)
    return fn(_prepared(paths[0], prepare, budget_bytes), *[pq.read_table(p) if p else None for p in paths[1:]], *args)


# per process: the arguments of the maps running here, unpickled once per map: token -> args
_ARGS: OrderedDict[str, tuple] = OrderedDict()


def _run_packed(paths: tuple[str | None, ...], fn: Callable[..., list], token: str, packed: bytes,
                prepare: Prepare | None = None, budget_bytes: float = 0.0) -> list:
    """``_run_part`` with the map's arguments as one pickle (``WarehouseParts.map_parts``), unpickled
    once per process and map (``token``), not once per task."""
    args = _ARGS.get(token)
    if args is None:
        args = _ARGS[token] = pickle.loads(packed)
        while len(_ARGS) > 2:  # at most two maps run at once here (``start_parts``); an evicted one is only unpickled again
            _ARGS.popitem(last=False)
    return _run_part(paths, fn, args, prepare, budget_bytes)


class WarehouseParts:
    """A PartSource over the warehouse's stage tables: serial in-process, or one Dask task per partition."""

    def __init__(self, warehouse: Warehouse, config: Config, client=None,
                 progress: Callable[[int, int], None] | None = None):
        self.warehouse = warehouse
        self.client = client
        self._progress = progress
        self.frame = warehouse.network_frame()
        sites = warehouse.read_sites()
        if not sites:
            raise WarehouseError("the warehouse has no sites: ingest plots with --radars SITES.toml first")
        self.geometry = NetworkGeometry.from_sites(sites, self.frame)
        self.cell_size_m = config.grid.cell_size_m
        self.cache_bytes = config.dask.part_cache_mb * 1e6
        self._con = None

    def part_files(self, table: str) -> list[str]:
        """The Parquet files of stage table ``table``, in partition-number order."""
        root = self.warehouse.stage_dir(table)
        if not root.exists():
            raise WarehouseError(f"stage table {table} is missing: run the SQL stages first")
        files = sorted(root.rglob("*.parquet"), key=lambda p: (_part_number(p), str(p)))
        return [str(p) for p in files]

    def map_parts(self, table: str | tuple[str, ...], fn: Callable[..., list], *args: Any,
                  prepare: Prepare | None = None) -> list:
        """``fn(part_of_table_1, part_of_table_2, ..., *args)`` for every partition number of the first table.

        ``prepare``: the first table's part is given as ``prepare.fn(part, *prepare.args)``, made
        once per process and kept for the next call (an estimator's next pass); on a cluster each
        partition number goes to the same worker every call (when it is still there), so that
        worker finds it prepared.
        """
        return self.start_parts(table, fn, *args, prepare=prepare)()

    def start_parts(self, table: str | tuple[str, ...], fn: Callable[..., list], *args: Any,
                    prepare: Prepare | None = None) -> Callable[[], list]:
        """``map_parts`` begun: on a cluster the tasks are submitted now and the returned function
        waits for their results (the driver works meanwhile); serial, the returned function runs
        them when called, in this process as ``map_parts`` does."""
        tables = (table,) if isinstance(table, str) else tuple(table)
        by_number = [{_part_number(Path(f)): f for f in self.part_files(t)} for t in tables]
        work = [tuple(parts.get(n) for parts in by_number) for n in sorted(by_number[0])]
        if self.client is None:
            return lambda: [item for paths in work for item in _run_part(paths, fn, args, prepare, self.cache_bytes)]
        # the arguments once to every worker, not inside each task: a large one (a network-day's
        # fitted heights) embedded in a map of tasks broke the scheduler ("TaskState 'args'");
        # as one pickle: scattered as they are, a dict of small arrays (the within-cell gradients,
        # 20k 2x2 arrays on a network-day) goes as a frame per array, 0.2 s against 7-10 s measured
        token = uuid.uuid4().hex
        [shared] = self.client.scatter([cloudpickle.dumps(args, protocol=pickle.HIGHEST_PROTOCOL)], broadcast=True,
                                       hash=False)
        workers = sorted(self.client.scheduler_info()["workers"]) if prepare is not None else []
        placed = [{"workers": [workers[k % len(workers)]], "allow_other_workers": True} if workers else {}
                  for k in range(len(work))]
        futures = [self.client.submit(_run_packed, paths, fn, token, shared, prepare, self.cache_bytes, pure=False,
                                      **where)
                   for paths, where in zip(work, placed)]

        def gather() -> list:
            results = self.client.gather(futures)
            futures.clear()  # the results are the caller's now: none left pinned on the workers
            return [item for part in results for item in part]

        return gather

    def write_stage(self, name: str, table, partition_by: str | None = None) -> None:
        """Replace a stage table computed by an estimator (tuples, cell_sets)."""
        self.close()  # the next query binds the views again, over the new files
        self.warehouse.write_stage_table(name, table, partition_by)

    def query(self, sql: str, **frames):
        """One read over the warehouse views, with ``frames`` (polars) registered as tables, as a polars
        frame; the queries of one estimate share one connection (each costs binding every view)."""
        if self._con is None:
            self._con = self.warehouse.connect()
        try:
            for name, frame in frames.items():
                self._con.register(name, frame.to_arrow())
            return self._con.sql(sql).pl()
        finally:
            for name in frames:
                self._con.unregister(name)

    def close(self) -> None:
        """Close the queries' connection (the next query opens another)."""
        if self._con is not None:
            close_duckdb(self._con)
            self._con = None

    def progress(self, step: int, total: int) -> None:
        """Pass an estimator's progress to the command's progress bar, if any."""
        if self._progress is not None:
            self._progress(step, total)


def _part_number(path: Path) -> int:
    """The partition number from a hive folder (part=3, cell_group=7); -1 for an unpartitioned file."""
    for piece in path.parts:
        key, sep, value = piece.partition("=")
        if sep and value.isdigit():
            return int(value)
    return -1
