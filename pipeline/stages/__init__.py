"""The SQL stages (``sql/*.sql``): which file makes which table, in which order, and their build.

    graph       the order, from the files' ``-- Inputs:`` headers (a topological sort)
    registry    ``Stage`` and ``STAGES``: each file's parameters from the configuration
    executor    build stages into the warehouse: COPY (partitioned ones sorted in Arrow), swap in, define the view
    row_order   DuckDB's ORDER BY order for Arrow rows, from their keys alone (the partitioned stages' sort)
    state       ``run_stages``: rebuild only when the input, the parameters or the window changed
"""

from pipeline.stages.executor import execute_stages
from pipeline.stages.graph import SOURCES, StageOrderError, stage_order
from pipeline.stages.registry import STAGES, Stage, load_stages
from pipeline.stages.state import run_stages, stage_state

__all__ = [
    "SOURCES", "STAGES", "Stage", "StageOrderError", "execute_stages", "load_stages", "run_stages", "stage_order",
    "stage_state",
]
