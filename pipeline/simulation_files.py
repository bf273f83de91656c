"""Write a simulation as a user would receive it: raw logs, a sites file, and the truth."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import polars as pl

from pipeline.simulate import Simulation
from pipeline.sites import sites_to_toml

RAW_COLUMNS = ["radar", "time", "range_m", "azimuth_deg", "altitude_ft", "address", "mode3a", "track_number"]


def raw_log(plots: pl.DataFrame) -> pl.DataFrame:
    """The contract's raw-log columns (section 2), time as ISO 8601 UTC."""
    return plots.with_columns(
        pl.from_epoch((pl.col("time_s") * 1e6).round().cast(pl.Int64), time_unit="us")
        .dt.strftime("%Y-%m-%dT%H:%M:%S%.6fZ")
        .alias("time")
    ).select(RAW_COLUMNS)


def write_simulation(sim: Simulation, out_dir: str | Path) -> dict[str, Path]:
    """Files: logs/<radar>.csv.gz, sites.toml, truth.json, truth_plots.parquet, trajectories.parquet."""
    out = Path(out_dir)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    for (radar,), part in sim.plots.partition_by("radar", as_dict=True, maintain_order=True).items():
        path = out / "logs" / f"{radar}.csv.gz"
        with gzip.open(path, "wb", compresslevel=3) as fh:
            raw_log(part).write_csv(fh)
    (out / "sites.toml").write_text(sites_to_toml([r.site for r in sim.scenario.radars]))
    truth = {
        "scenario": sim.scenario.name,
        "description": sim.scenario.description,
        "seed": sim.seed,
        "network_frame": {"lat_deg": sim.frame.lat_deg, "lon_deg": sim.frame.lon_deg},
        "radars": [
            {k: v for k, v in r.__dict__.items() if k != "site"} | {"radar": r.site.id}
            for r in sim.scenario.radars
        ],
        "n_plots": sim.plots.height,
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2))
    sim.plots.write_parquet(out / "truth_plots.parquet")
    sim.trajectories.write_parquet(out / "trajectories.parquet")
    return {"logs": out / "logs", "sites": out / "sites.toml", "truth": out / "truth.json"}
