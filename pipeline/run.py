"""The commands' work, between the command line and the modules: ingest, stages, estimate.

Each function takes a configuration and a warehouse and returns what it did; the
command line only parses options and prints.
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import polars as pl

from pipeline import __version__
from pipeline.cluster import WarehouseParts, dask_client
from pipeline.config import Config
from pipeline.estimators import make_estimator
from pipeline.ingest import IngestResult, ingest
from pipeline.sites import load_sites
from pipeline.stages import STAGES
from pipeline.warehouse import Warehouse

log = logging.getLogger(__name__)


def stage_state(warehouse: Warehouse, config: Config) -> str:
    """What the stages were built from: the ingested files and the stage parameters."""
    params = {s.name: s.parameters(config) for s in STAGES}
    text = json.dumps({"input": warehouse.input_fingerprint(), "params": params}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def run_stages(warehouse: Warehouse, config: Config, progress=None, force: bool = False) -> dict | None:
    """Rebuild the SQL stages if the plots or the stage parameters changed since they were built."""
    state_file = warehouse.root / "stages" / "_state.json"
    state = stage_state(warehouse, config)
    if not force and state_file.exists() and json.loads(state_file.read_text()).get("state") == state:
        return None
    stats = warehouse.run_stages(STAGES, config, progress)
    state_file.parent.mkdir(parents=True, exist_ok=True)
    state_file.write_text(json.dumps({"state": state, "stats": stats}, indent=1))
    return stats


def run_ingest(paths, sites_file, warehouse: Warehouse, config: Config, progress=None, stage_progress=None):
    sites = load_sites(sites_file)
    result: IngestResult = ingest(paths, sites, warehouse, config, progress)
    stats = run_stages(warehouse, config, stage_progress)
    warehouse.record_run(
        "ingest",
        config.to_json(),
        {"files": [f.__dict__ for f in result.files], "skipped": result.skipped, "n_read": result.n_read,
         "n_accepted": result.n_accepted, "n_rejected": result.n_rejected, "stages": stats},
    )
    return result, stats


@dataclass
class SimulatedNetwork:
    sim: object  # simulate.Simulation
    files: dict
    config: Config
    warehouse: Warehouse
    ingest: IngestResult
    stages: dict | None


def simulate_and_ingest(scenario, seed: int, out_dir: Path, config: Config) -> SimulatedNetwork:
    """Simulate a scenario into ``out_dir/sim``, ingest it into ``out_dir/warehouse`` (stages included)."""
    from pipeline.simulate import simulate
    from pipeline.simulation_files import write_simulation

    sim = simulate(scenario, seed)
    files = write_simulation(sim, Path(out_dir) / "sim")
    cfg = config.override(warehouse__path=str(Path(out_dir) / "warehouse"))
    warehouse = Warehouse.open(cfg.warehouse.path, create=True)
    result, stats = run_ingest([files["logs"]], files["sites"], warehouse, cfg)
    return SimulatedNetwork(sim, files, cfg, warehouse, result, stats)


@dataclass
class EstimateOutcome:
    version: int
    radar_bias: pl.DataFrame
    bias_field: pl.DataFrame
    warnings: list[str]
    gauge: str
    estimator: object
    timings: dict


def run_estimate(
    warehouse: Warehouse,
    config: Config,
    algorithm: str,
    terms: tuple[str, ...] = ("range", "azimuth"),
    variant: str = "nonlinear",
    scheduler: str | None = None,
    client=None,
    progress=None,
) -> EstimateOutcome:
    estimator = make_estimator(algorithm, config, terms=terms, variant=variant, progress=progress)
    run_stages(warehouse, config)
    if client is not None:
        estimator.fit(WarehouseParts(warehouse, config, client))
    else:
        with dask_client(config, scheduler) as own_client:
            estimator.fit(WarehouseParts(warehouse, config, own_client))
    source = WarehouseParts(warehouse, config)
    used = pl.DataFrame({"encounter_id": estimator.used_encounters_}, schema={"encounter_id": pl.Utf8})
    con = warehouse.connect()
    try:
        con.register("used_encounters", used.to_arrow())
        counts = con.sql(
            """
            SELECT e.radar, count(DISTINCT e.track_id) AS n_tracks, any_value(p.n_plots) AS n_plots
            FROM encounters e JOIN used_encounters u USING (encounter_id)
            JOIN (SELECT radar, count(*) AS n_plots FROM encounter_plots
                  WHERE encounter_id IN (SELECT encounter_id FROM used_encounters) GROUP BY radar) p USING (radar)
            GROUP BY e.radar
            """
        ).pl()
        cell_counts = con.sql(
            """
            SELECT ep.encounter_id, ep.radar, ep.cell, any_value(g.cell_col) AS cell_col,
                   any_value(g.cell_row) AS cell_row, count(*) AS n_plots, avg(ep.height_m) AS mean_height_m
            FROM encounter_plots ep JOIN grid g USING (plot_id)
            GROUP BY ep.encounter_id, ep.radar, ep.cell
            ORDER BY ep.encounter_id, ep.radar, ep.cell
            """
        ).pl()
        span = con.execute(
            "SELECT min(time_s), max(time_s), count(*) FROM encounter_plots "
            "WHERE encounter_id IN (SELECT encounter_id FROM used_encounters)"
        ).fetchone()
    finally:
        con.close()
    radar_bias = estimator.radar_bias_table(counts)
    bias_field = estimator.bias_field_table(cell_counts, source.frame, source.cell_size_m)
    version_row = {
        "algorithm": estimator.name,
        "variant": variant if estimator.name == "parametric" else None,
        "terms": ",".join(estimator.terms) if estimator.name == "parametric" else None,
        "time_from": _ts(span[0]),
        "time_to": _ts(span[1]),
        "n_plots": int(span[2]),
        "n_encounters": estimator.n_encounters_,
        "gauge": estimator.gauge_,
        "warnings": "\n".join(estimator.warnings_),
        "config_sha256": config.sha256(),
        "config_json": config.to_json(),
        "input_fingerprint": warehouse.input_fingerprint(),
        "code_version": __version__,
        "residual_sd": estimator.residual_sd_,
        "smoothing_lambda": getattr(estimator, "lambda_", None),
        "lambda_method": getattr(estimator, "lambda_method_", None),
    }
    t0 = time.perf_counter()
    version = warehouse.publish(radar_bias.to_arrow(), _field_or_empty(bias_field).to_arrow(), version_row)
    timings = {"publish_s": time.perf_counter() - t0, **estimator.timings_}
    warehouse.record_run(
        "estimate", config.to_json(),
        {"version": version, "algorithm": algorithm, "variant": version_row["variant"], "terms": version_row["terms"],
         "warnings": estimator.warnings_, "timings": timings},
    )
    return EstimateOutcome(
        version,
        radar_bias.with_columns(pl.lit(version).alias("version")),
        bias_field,
        estimator.warnings_,
        estimator.gauge_,
        estimator,
        timings,
    )


def _ts(seconds):
    return None if seconds is None else datetime.fromtimestamp(seconds, tz=timezone.utc)


def _field_or_empty(frame: pl.DataFrame) -> pl.DataFrame:
    from pipeline import schemas

    if frame.height:
        return frame
    return pl.from_arrow(schemas.BIAS_FIELD.schema.empty_table())


def read_truth(path: str | Path) -> dict:
    return json.loads(Path(path).read_text())
