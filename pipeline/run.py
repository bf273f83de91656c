"""The commands' work, between the command line and the modules: ingest, stages, estimate.

Each function takes a configuration and a warehouse and returns what it did; the
command line only parses options and prints.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import polars as pl

from pipeline import __version__
from pipeline.warehouse.cluster import WarehouseParts, dask_client
from pipeline.config import Config
from pipeline.estimators import make_estimator
from pipeline.faults import checkpoint
from pipeline.ingest import IngestResult, ingest
from pipeline.sites import load_sites
from pipeline.stages import run_stages, stage_state  # noqa: F401  (re-exported: pipeline.run.run_stages)
from pipeline.warehouse import Warehouse, WarehouseError

log = logging.getLogger(__name__)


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


def simulate_and_ingest(scenario, seed: int, out_dir: Path, config: Config, fmt: str = "csv") -> SimulatedNetwork:
    """Simulate a scenario into ``out_dir/sim`` (raw logs in format ``fmt``), ingest it into
    ``out_dir/warehouse`` (stages included)."""
    from pipeline.simulation.simulate import simulate
    from pipeline.simulation.files import write_simulation

    sim = simulate(scenario, seed)
    files = write_simulation(sim, Path(out_dir) / "sim", fmt)
    cfg = config.override(warehouse__path=str(Path(out_dir) / "warehouse"))
    warehouse = Warehouse.from_config(cfg, create=True)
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
    window=None,
) -> EstimateOutcome:
    estimator = make_estimator(algorithm, config, terms=terms, variant=variant, progress=progress)
    run_stages(warehouse, config, window=window)
    if client is not None:
        estimator.fit(WarehouseParts(warehouse, config, client))
    else:
        with dask_client(config, scheduler) as own_client:
            estimator.fit(WarehouseParts(warehouse, config, own_client))
    checkpoint("estimate-before-publish")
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


def _version(warehouse: Warehouse, version: int) -> dict:
    rows = [r for r in warehouse.read_catalog().to_pylist() if r["version"] == version]
    if not rows:
        raise WarehouseError(f"version {version} is not published in {warehouse.root} (see `radar-bias sql \"SELECT * FROM versions\"`)")
    return rows[0]


def _version_tables(warehouse: Warehouse, version: int):
    con = warehouse.connect()
    try:
        radar_bias = con.sql(f"SELECT * FROM radar_bias WHERE version = {int(version)}").pl()
        field = con.sql(f"SELECT * FROM bias_field WHERE version = {int(version)}").pl()
    finally:
        con.close()
    return radar_bias, field


def corrected_frame(plots: pl.DataFrame, warehouse: Warehouse, config: Config, version: int) -> pl.DataFrame:
    """``plots`` (radar, time_s, range_m, azimuth_deg, height_m, east_m, north_m, ...) corrected by a version."""
    from pipeline.products.correction import correct_constants, correct_field

    row = _version(warehouse, version)
    radar_bias, field = _version_tables(warehouse, version)
    sites, frame = warehouse.read_sites(), warehouse.network_frame()
    if row["algorithm"] == "parametric":
        return correct_constants(plots, radar_bias, sites, frame)
    return correct_field(plots, field, radar_bias, sites, frame, config.grid.cell_size_m)


def run_correct(warehouse: Warehouse, config: Config, version: int, progress=None) -> tuple[Path, dict]:
    """Write the corrected plots of a version; the original plots are never changed.

    One day and radar at a time (bounded memory), into a staging folder swapped in whole."""
    _version(warehouse, version)
    con = warehouse.connect()
    try:
        pieces = con.execute("SELECT DISTINCT time::DATE AS day, radar FROM plots ORDER BY ALL").fetchall()
        unplaced = con.execute("SELECT count(*) FROM plots WHERE height_m IS NULL").fetchone()[0]
    finally:
        con.close()
    staging = warehouse.tmp_dir()
    n_plots = n_corrected = 0
    try:
        for k, (day, radar) in enumerate(pieces):
            if progress:
                progress(k, len(pieces))
            con = warehouse.connect()
            try:
                plots = con.sql(
                    "SELECT plot_id, radar, epoch_us(time) / 1e6 AS time_s, range_m, azimuth_deg, altitude_ft, height_m, "
                    "east_m, north_m, up_m, lat_deg, lon_deg FROM plots WHERE radar = ? AND time::DATE = ? "
                    "AND height_m IS NOT NULL ORDER BY plot_id", params=[radar, day],
                ).pl()
            finally:
                con.close()
            if plots.height == 0:
                continue
            corrected = corrected_frame(plots, warehouse, config, version)
            table = corrected.select(
                pl.lit(version, pl.Int64).alias("version"), "plot_id", "radar",
                pl.from_epoch((pl.col("time_s") * 1e6).round().cast(pl.Int64), time_unit="us").dt.replace_time_zone("UTC").alias("time"),
                "range_m", "azimuth_deg", "altitude_ft", "lat_deg", "lon_deg", "east_m", "north_m", "up_m", "corrected",
            ).to_arrow()
            warehouse.write_corrected_part(staging, f"{day.isoformat()}-{radar}", table)
            n_plots += table.num_rows
            n_corrected += int(corrected["corrected"].sum())
        path = warehouse.swap_corrected(version, staging)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    stats = {"version": version, "n_plots": n_plots, "n_corrected": n_corrected, "n_without_altitude_left_out": int(unplaced)}
    warehouse.record_run("correct", config.to_json(), stats)
    return path, stats


def run_report(warehouse: Warehouse, config: Config, version: int, out_dir: str | Path | None = None,
               truth_path: str | Path | None = None) -> tuple[Path, Path, dict]:
    """report.html and report.json of a version: consistency before and after, biases, field maps, truth."""
    from pipeline.products.consistency import summary, synchronised_distances
    from pipeline.estimators.measurement import NetworkGeometry
    from pipeline.products.report import distance_histogram, field_maps, pair_bars, render

    row = _version(warehouse, version)
    radar_bias, field = _version_tables(warehouse, version)
    sites, frame = warehouse.read_sites(), warehouse.network_frame()
    geom = NetworkGeometry.from_sites(sites, frame)
    con = warehouse.connect()
    try:
        plots = con.sql("SELECT * FROM encounter_plots ORDER BY encounter_id, time_s, plot_id").pl()
        epochs = con.sql("SELECT * FROM epochs ORDER BY encounter_id, epoch_s, radar").pl()
    finally:
        con.close()
    cell_size = config.grid.cell_size_m
    before = synchronised_distances(plots, epochs, geom, frame, config.nonparametric, cell_size)
    after = synchronised_distances(corrected_frame(plots, warehouse, config, version), epochs, geom, frame,
                                   config.nonparametric, cell_size)
    s_before, s_after = summary(before), summary(after)
    figures = {
        "version": {k: (v.isoformat() if hasattr(v, "isoformat") else v) for k, v in row.items() if k != "config_json"},
        "consistency_rms_before_m": s_before["rms_m"],
        "consistency_rms_after_m": s_after["rms_m"],
        "consistency_improvement": s_before["rms_m"] / s_after["rms_m"] if s_after["rms_m"] else float("nan"),
        "consistency_epochs": s_before["n"],
        "consistency_per_pair_before": s_before["per_pair"],
        "consistency_per_pair_after": s_after["per_pair"],
        "consistency_per_cell_before": s_before["per_cell"],
        "consistency_per_cell_after": s_after["per_cell"],
        "radar_bias": radar_bias.drop("version").to_dicts(),
        "warnings": [w for w in (row.get("warnings") or "").splitlines() if w],
        "smoothing_lambda": row.get("smoothing_lambda"),
        "lambda_method": row.get("lambda_method"),
    }
    if truth_path is not None:
        figures["truth"] = _truth_comparison(json.loads(Path(truth_path).read_text()), radar_bias, field, sites, frame,
                                             cell_size, warehouse, row["algorithm"])
    sites_enu = {s.id: tuple(frame.to_enu(s.frame.origin_ecef)[:2]) for s in sites}
    html_text = render(figures, field_maps(field, sites_enu, cell_size), distance_histogram(
        before["distance_m"].to_numpy(), after["distance_m"].to_numpy()),
        pair_bars(s_before["per_pair"], s_after["per_pair"]))
    out = Path(out_dir) if out_dir else warehouse.version_dir("radar_bias", version)
    out.mkdir(parents=True, exist_ok=True)
    html_path, json_path = out / "report.html", out / "report.json"
    html_path.write_text(html_text)
    json_path.write_text(json.dumps(figures, indent=1, default=str))
    return html_path, json_path, figures


def _truth_comparison(truth: dict, radar_bias: pl.DataFrame, field: pl.DataFrame, sites, frame, cell_size, warehouse,
                      algorithm: str) -> dict:
    """The estimate against a simulation's truth. A field version's range and azimuth summaries are
    in the field's gauge (relative), so only its time biases and its field are compared."""
    from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
    from pipeline.simulation.simulate import RadarTruth

    by_site = {s.id: s for s in sites}
    radars = {}
    for r in truth["radars"]:
        values = {k: v for k, v in r.items() if k != "radar" and k in RadarTruth.__dataclass_fields__}
        radars[r["radar"]] = RadarTruth(site=by_site[r["radar"]], **values)
    tau_mean = sum(r.time_bias_s for r in radars.values()) / len(radars)
    constants = []
    for row in radar_bias.iter_rows(named=True):
        t = radars[row["radar"]]
        for col, sd_col, value in (("range_bias_m", "range_bias_sd_m", t.range_bias_m),
                                   ("range_gain_ppm", "range_gain_sd_ppm", t.range_gain_ppm),
                                   ("azimuth_bias_deg", "azimuth_bias_sd_deg", t.azimuth_bias_deg),
                                   ("time_bias_s", "time_bias_sd_s", t.time_bias_s - tau_mean)):
            if row[col] is None or (algorithm != "parametric" and col != "time_bias_s"):
                continue
            err = row[col] - value
            constants.append({"radar": row["radar"], "quantity": col, "estimate": row[col], "sd": row[sd_col],
                              "truth": value, "error": err, "error_sd": err / row[sd_col] if row[sd_col] else None})
    con = warehouse.connect()
    try:
        heights = con.sql(CELL_HEIGHTS_SQL).pl()
    finally:
        con.close()
    result = {"constants": constants}
    if field.height:
        shifts = field_truth(field, radars, frame, cell_size, heights)
        result["field"] = relative_shift_error(field, shifts[:, 0], shifts[:, 1])
    return result
