"""The stages' cache: rebuild them only when what they are built from changed.

What they are built from is the ingested files (the input fingerprint), the site positions
their plots were placed with, every stage's parameters and the time window; its hash is kept in the warehouse's ``stages`` state
file (``stages/_state.json``) with the last build's statistics.
"""

from __future__ import annotations

import hashlib
import json

from pipeline.config import Config
from pipeline.stages.by_day import execute_stages_by_day
from pipeline.stages.executor import execute_stages
from pipeline.stages.registry import STAGES
from pipeline.warehouse import Warehouse


def stage_state(warehouse: Warehouse, config: Config, window=None) -> str:
    """What the stages were built from: the ingested files, the stage parameters and SQL, and the time window."""
    # each stage's parameters and SQL: a stage file changed by an upgrade rebuilds the stages
    params = {s.name: {**s.parameters(config), "_sql": hashlib.sha256(s.sql().encode()).hexdigest()} for s in STAGES}
    span = None if window is None else [window[0].isoformat(), window[1].isoformat()]
    placement = warehouse.read_state("placement").get("placed_with")  # the site positions the plots were placed with
    text = json.dumps({"input": warehouse.input_fingerprint(), "params": params, "window": span, "placement": placement},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def run_stages(warehouse: Warehouse, config: Config, progress=None, force: bool = False, window=None,
               client=None) -> dict | None:
    """Rebuild the SQL stages if the plots, the stage parameters or the window changed since they were built.

    Parameters
    ----------
    progress
        Called with each stage's name before it is built.
    force
        Rebuild even if nothing changed.
    window
        (start, end), UTC: build the stages over the plots of that span only.
    client
        A Dask client: build them as tasks on its workers, one per day, each with its own
        DuckDB (``by_day``; the same tables). Default: in this process's DuckDB.

    Returns the build statistics ({stage: {"rows", "seconds"}}), or None when nothing was rebuilt.
    """
    state = stage_state(warehouse, config, window)
    if not force and warehouse.read_state("stages").get("state") == state:
        return None
    if client is None:
        stats = execute_stages(warehouse, STAGES, config, progress, window)
    else:
        stats = execute_stages_by_day(warehouse, STAGES, config, client, progress, window)
    warehouse.write_state("stages", {"state": state, "stats": stats})
    return stats
