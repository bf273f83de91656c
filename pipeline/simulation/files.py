"""Write a simulation as a user would receive it: raw logs, a sites file, and the truth."""

from __future__ import annotations

import dataclasses
import gzip
import json
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from pipeline import geometry
from pipeline.formats import asterix, captures
from pipeline.simulation.adsb import cat021_blocks
from pipeline.simulation.simulate import Simulation
from pipeline.sites import sites_to_toml

RAW_COLUMNS = ["radar", "time", "range_m", "azimuth_deg", "altitude_ft", "address", "mode3a", "track_number", "sensor"]
# I048/020 TYP of a simulated plot: PSR; SSR (Mode S roll-call with an address); combined
_TYP = {"psr": (1, 1), "ssr": (2, 5), "combined": (3, 7)}


def raw_log(plots: pl.DataFrame) -> pl.DataFrame:
    """The contract's raw-log columns (section 2) and the plot's ``sensor``, time as ISO 8601 UTC."""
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
    sensor = part["sensor"].to_numpy() if "sensor" in part.columns else np.full(t.size, "ssr")
    typ = np.zeros(t.size, np.int64)
    for name, (no_address, with_address) in _TYP.items():
        typ[sensor == name] = np.where(address[sensor == name] >= 0, with_address, no_address)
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
    CAT034), or one dual-LAN capture of the whole network logs/network_<date>.pcap. A simulation
    with ADS-B adds its ground station's CAT021 blocks: in the capture, or as
    logs/adsb_<date>.ast beside the CSV or .ast logs."""
    logs.mkdir(parents=True, exist_ok=True)
    sites = {r.site.id: r.site for r in sim.scenario.radars}
    day = sim.scenario.start.date().isoformat()
    captured = []
    for radar in sim.plots["radar"].unique(maintain_order=True):  # one radar's plots at a time, in time order
        part = sim.plots.filter(pl.col("radar") == radar)
        if fmt == "csv":
            with gzip.open(logs / f"{radar}.csv.gz", "wb", compresslevel=3) as fh:
                raw_log(part).write_csv(fh)
            continue
        blocks = asterix_blocks(part.sort("time_s"), sites[radar])
        if fmt == "asterix":
            (logs / f"{radar}_{day}.ast").write_bytes(b"".join(b for _, b in blocks))
        else:
            captured += blocks
    if sim.adsb is not None and sim.adsb.height:
        adsb = cat021_blocks(sim.adsb, sim.scenario.adsb)
        if fmt == "pcap":
            captured += adsb
        else:
            (logs / f"adsb_{day}.ast").write_bytes(b"".join(b for _, b in adsb))
    if fmt == "pcap":
        captured.sort(key=lambda tb: tb[0])
        latency = 0.05  # sent a little after the block's first plot
        pcap = captures.write_pcap([b for _, b in captured], [t + latency for t, _ in captured], lans=2)
        (logs / f"network_{day}.pcap").write_bytes(pcap)


def weather_observations(sim: Simulation, spacing_km: float = 50.0, every_h: float = 0.5) -> pl.DataFrame | None:
    """The day's weather as a weather table (``pipeline.met``): stations on a ``spacing_km`` grid
    over the traffic, reporting every ``every_h`` hours; None when the reports are geometric."""
    weather = sim.scenario.weather
    if weather is None:
        return None
    e_min, e_max, n_min, n_max = sim.traffic.bounds
    step = spacing_km * 1000.0
    east = np.arange(e_min, e_max + step, step)
    north = np.arange(n_min, n_max + step, step)
    ee, nn = (a.ravel() for a in np.meshgrid(east, north))
    lat, lon, _ = geometry.ecef_to_geodetic(geometry.horizontal_to_ecef(sim.frame, ee, nn, np.zeros_like(ee)))
    start = sim.scenario.start.timestamp()
    rows = []
    for t in np.arange(0.0, sim.scenario.hours * 3600.0 + 1.0, every_h * 3600.0):
        rows.append(pl.DataFrame({
            "time": pl.Series([start + t] * ee.size).cast(pl.Float64),
            "lat_deg": lat, "lon_deg": lon,
            "qnh_hpa": weather.qnh_at(ee, nn, t),
            "temperature_deviation_k": np.full(ee.size, weather.temperature_deviation_k),
            "geoid_undulation_m": weather.geoid_at(ee, nn),
        }))
    return pl.concat(rows)


def _write_trajectories(sim: Simulation, path: Path) -> None:
    """trajectories.parquet, a chunk of flights at a time (a network-day's samples are gigabytes)."""
    writer = None
    try:
        for chunk in sim.traffic.chunks():
            table = sim.traffic.table(chunk).to_arrow()
            writer = writer or pq.ParquetWriter(path, table.schema)
            writer.write_table(table)
    finally:
        if writer is not None:
            writer.close()


def _radar_truth(radar) -> dict:
    """A radar's true errors as JSON values: its constants, and its steps (``at`` in ISO 8601 UTC)
    and drifts as lists of objects."""
    out = {k: v for k, v in radar.__dict__.items() if k not in ("site", "steps", "drifts")}
    out["steps"] = [{"term": s.term, "at": s.at.isoformat(), "size": s.size} for s in radar.steps]
    out["drifts"] = [dataclasses.asdict(d) for d in radar.drifts]
    return out | {"radar": radar.site.id}


def write_simulation(sim: Simulation, out_dir: str | Path, fmt: str = "csv", truth_tables: bool = True) -> dict[str, Path]:
    """Files: logs/ (see ``write_logs``), sites.toml, truth.json (with ``adsb``, the ADS-B settings,
    null without), and (``truth_tables``) truth_plots.parquet, trajectories.parquet and, with
    ADS-B, adsb_truth.parquet.

    truth.json holds the radars' true errors and the weather: ``altitude_reference`` ("geometric":
    the reports are the true heights; "pressure": pressure altitudes) and ``weather`` (the
    ``Weather`` fields, null when geometric). truth_plots.parquet holds each plot's truth, among it
    ``true_height_m`` (ellipsoidal) and ``true_height_offset_m`` (true height minus the pressure
    altitude reported, metres, before the 25/100 ft steps). With weather, weather.csv is the day's
    weather as a weather table for ``estimate --met`` (``weather_observations``)."""
    out = Path(out_dir)
    write_logs(sim, out / "logs", fmt)
    (out / "sites.toml").write_text(sites_to_toml([r.site for r in sim.scenario.radars]))
    if truth_tables and sim.adsb is not None:  # each ADS-B report as written, with its truth (simulation/adsb.py)
        sim.adsb.write_parquet(out / "adsb_truth.parquet")
    truth = {
        "scenario": sim.scenario.name,
        "description": sim.scenario.description,
        "seed": sim.seed,
        "network_frame": {"lat_deg": sim.frame.lat_deg, "lon_deg": sim.frame.lon_deg},
        "radars": [_radar_truth(r) for r in sim.scenario.radars],
        "altitude_reference": "geometric" if sim.scenario.weather is None else "pressure",
        "weather": None if sim.scenario.weather is None else dataclasses.asdict(sim.scenario.weather),
        "n_plots": sim.plots.height,
        "adsb": None if sim.scenario.adsb is None else dataclasses.asdict(sim.scenario.adsb),
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2))
    files = {"logs": out / "logs", "sites": out / "sites.toml", "truth": out / "truth.json"}
    observations = weather_observations(sim)
    if observations is not None:
        observations.write_csv(out / "weather.csv", float_precision=6)
        files["weather"] = out / "weather.csv"
    if truth_tables:
        sim.plots.write_parquet(out / "truth_plots.parquet")
        _write_trajectories(sim, out / "trajectories.parquet")
    return files
