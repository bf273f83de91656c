"""The warehouse: every file the pipeline writes, and the one way to open DuckDB over them.

``Warehouse`` is the face; ``cluster`` maps pure functions over its partitions on Dask.
"""

from pipeline.warehouse.store import Warehouse, WarehouseError, utcnow

__all__ = ["Warehouse", "WarehouseError", "utcnow"]
