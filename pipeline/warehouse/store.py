"""``Warehouse``: one face over the warehouse files, assembled from one mixin per job.

Mixins rather than composition: callers all over the pipeline (ingest, the stages, the
estimators, the products, the jobs) use one flat face, ``warehouse.read_sites()``,
``warehouse.publish(...)``, ``warehouse.connection()``; composed parts would make each
of them either learn which part does what (``warehouse.catalog.publish``) or go through
a forwarding method per call. Each mixin is one job in its own module and uses only
``root``, ``memory_limit`` and the paths and helpers of ``Layout``:

    layout.Layout             paths, locks, state and run-record files, the bounded DuckDB
    manifest.Manifest         network frame, sites, manifest, ingest parts, duplicates
    stage_tables.StageTables  stage table folders, built aside and swapped in
    catalog.Catalog           publish, the catalog, corrected plots
    views.Views               the DuckDB views; connection(), query(), connect()
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pipeline.warehouse.catalog import Catalog
from pipeline.warehouse.layout import DUCKDB_MEMORY_LIMIT, Layout, WarehouseError, utcnow
from pipeline.warehouse.manifest import Manifest
from pipeline.warehouse.stage_tables import StageTables
from pipeline.warehouse.views import Views

__all__ = ["Warehouse", "WarehouseError", "utcnow"]


@dataclass(frozen=True)
class Warehouse(Layout, Manifest, StageTables, Catalog, Views):
    """The Parquet warehouse at ``root``; every file the pipeline writes goes through it.

    Attributes
    ----------
    root
        The warehouse folder (absolute).
    memory_limit
        DuckDB memory limit per connection over the warehouse (beyond it queries spill to disk).
    """

    root: Path
    memory_limit: str = DUCKDB_MEMORY_LIMIT

    @classmethod
    def from_config(cls, config, create: bool = False) -> "Warehouse":
        """The warehouse at ``warehouse.path``, its DuckDB connections bounded by ``warehouse.duckdb_memory_limit``."""
        return cls.open(config.warehouse.path, create, config.warehouse.duckdb_memory_limit)

    @classmethod
    def open(cls, path: str | Path, create: bool = False, memory_limit: str = DUCKDB_MEMORY_LIMIT) -> "Warehouse":
        """The warehouse at ``path``; with ``create`` a missing folder is made, else it is an error."""
        root = Path(path).resolve()
        if not root.exists():
            if not create:
                raise WarehouseError(f"no warehouse at {root}: run `radar-bias ingest ... --warehouse {path}` first")
            root.mkdir(parents=True)
        elif not root.is_dir():
            raise WarehouseError(f"{root} is not a directory")
        return cls(root, memory_limit)
