"""The warehouse: every file the pipeline writes, and the one way to open DuckDB over them.

``Warehouse`` is the face (``store``), assembled from one module per job: ``layout``
(paths, locks, state files, atomic Parquet writes, the bounded DuckDB), ``manifest``
(sites and ingest), ``stage_tables`` (stage folders), ``catalog`` (publish, corrected
plots) and ``views`` (the DuckDB views, ``connection()``, ``query()``). ``cluster`` maps
pure functions over its partitions on Dask.
"""

from pipeline.warehouse.layout import WarehouseError, utcnow
from pipeline.warehouse.store import Warehouse

__all__ = ["Warehouse", "WarehouseError", "utcnow"]
