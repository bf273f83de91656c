"""Write a simulation as a user would receive it: raw logs, a sites file, and the truth."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np
import polars as pl

from pipeline.formats import asterix, captures
from pipeline.simulation.simulate import Simulation
from pipeline.sites import sites_to_toml

RAW_COLUMNS = ["radar", "time", "range_m", "azimuth_deg", "altitude_ft", "address", "mode3a", "track_number"]


def raw_log(plots: pl.DataFrame) -> pl.DataFrame:
    """The contract's raw-log columns (section 2), time as ISO 8601 UTC."""
    return plots.with_columns(
        pl.from_epoch((pl.col("time_s") * 1e6).round().cast(pl.Int64), time_unit="us")
        .dt.strftime("%Y-%m-%dT%H:%M:%S%.6fZ")
        .alias("time")
    ).select(RAW_COLUMNS)


FORMATS = ("csv", "asterix", "pcap")


def asterix_blocks(part: pl.DataFrame, site) -> list[tuple[float, bytes]]:
    """One radar's plots as CAT048 data blocks, one block per 1/32 of a scan, each after a
    CAT034 north marker at the start of its scan: (time of the block's first record, bytes)."""
    period = site.rotation_s
    t = part["time_s"].to_numpy()
    scan = np.floor(t / period).astype(np.int64)
    sector = np.floor((t / period - scan) * 32).astype(np.int64)
    key = scan * 32 + sector
    cuts = np.flatnonzero(np.diff(key)) + 1
    address = part["address"].to_numpy()
    address = np.array([int(a, 16) if a is not None else -1 for a in address], np.int64)
    mode3a = np.array([int(m, 8) if m is not None else -1 for m in part["mode3a"].to_list()], np.int64)
    fl = part["altitude_ft"].to_numpy().astype(float) / 100.0
    typ = np.where(address >= 0, 5, 2)
    blocks, last_scan = [], None
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, t.size]):
        if scan[lo] != last_scan:
            last_scan = scan[lo]
            marker = asterix.encode_cat034_north_markers(
                site.sac, site.sic, [scan[lo] * period % 86400], period, site.lat_deg, site.lon_deg, site.alt_m
            )
            blocks.append((scan[lo] * period, marker))
        data = asterix.encode_cat048(
            site.sac, site.sic, t[lo:hi] % 86400, part["range_m"].to_numpy()[lo:hi], part["azimuth_deg"].to_numpy()[lo:hi],
            fl[lo:hi], address[lo:hi], mode3a[lo:hi], part["track_number"].to_numpy()[lo:hi], typ[lo:hi],
            records_per_block=min(hi - lo, 500),
        )
        blocks.append((t[lo], data))
    return blocks


def write_logs(sim: Simulation, logs: Path, fmt: str = "csv") -> None:
    """The raw logs: per radar logs/<radar>.csv.gz or logs/<radar>_<date>.ast (CAT048 and
    CAT034), or one dual-LAN capture of the whole network logs/network_<date>.pcap."""
    logs.mkdir(parents=True, exist_ok=True)
    sites = {r.site.id: r.site for r in sim.scenario.radars}
    day = sim.scenario.start.date().isoformat()
    captured = []
    for (radar,), part in sim.plots.partition_by("radar", as_dict=True, maintain_order=True).items():
        if fmt == "csv":
            with gzip.open(logs / f"{radar}.csv.gz", "wb", compresslevel=3) as fh:
                raw_log(part).write_csv(fh)
            continue
        blocks = asterix_blocks(part.sort("time_s"), sites[radar])
        if fmt == "asterix":
            (logs / f"{radar}_{day}.ast").write_bytes(b"".join(b for _, b in blocks))
        else:
            captured += blocks
    if fmt == "pcap":
        captured.sort(key=lambda tb: tb[0])
        latency = 0.05  # sent a little after the block's first plot
        pcap = captures.write_pcap([b for _, b in captured], [t + latency for t, _ in captured], lans=2)
        (logs / f"network_{day}.pcap").write_bytes(pcap)


def _radar_truth(radar) -> dict:
    """A radar's true errors as JSON values: its constants, and its steps (``at`` in ISO 8601 UTC)
    and drifts as lists of objects."""
    out = {k: v for k, v in radar.__dict__.items() if k not in ("site", "steps", "drifts")}
    out["steps"] = [{"term": s.term, "at": s.at.isoformat(), "size": s.size} for s in radar.steps]
    out["drifts"] = [dataclasses.asdict(d) for d in radar.drifts]
    return out | {"radar": radar.site.id}


def write_simulation(sim: Simulation, out_dir: str | Path, fmt: str = "csv", truth_tables: bool = True) -> dict[str, Path]:
    """Files: logs/ (see ``write_logs``), sites.toml, truth.json, and (``truth_tables``)
    truth_plots.parquet and trajectories.parquet.

    truth.json holds the radars' true errors and the weather: ``altitude_reference`` ("geometric":
    the reports are the true heights; "pressure": pressure altitudes) and ``weather`` (the
    ``Weather`` fields, null when geometric). truth_plots.parquet holds each plot's truth, among it
    ``true_height_m`` (ellipsoidal) and ``true_height_offset_m`` (true height minus the pressure
    altitude reported, metres, before the 25/100 ft steps)."""
    out = Path(out_dir)
    write_logs(sim, out / "logs", fmt)
    (out / "sites.toml").write_text(sites_to_toml([r.site for r in sim.scenario.radars]))
    truth = {
        "scenario": sim.scenario.name,
        "description": sim.scenario.description,
        "seed": sim.seed,
        "network_frame": {"lat_deg": sim.frame.lat_deg, "lon_deg": sim.frame.lon_deg},
        "radars": [_radar_truth(r) for r in sim.scenario.radars],
        "altitude_reference": "geometric" if sim.scenario.weather is None else "pressure",
        "weather": None if sim.scenario.weather is None else dataclasses.asdict(sim.scenario.weather),
        "n_plots": sim.plots.height,
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2))
    if truth_tables:
        sim.plots.write_parquet(out / "truth_plots.parquet")
        sim.trajectories.write_parquet(out / "trajectories.parquet")
    return {"logs": out / "logs", "sites": out / "sites.toml", "truth": out / "truth.json"}
