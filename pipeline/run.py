"""The commands' work, between the command line and the modules: ingest, stages, estimate.

Each function takes a configuration and a warehouse and returns what it did; the
command line only parses options and prints.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from pipeline import __version__
from pipeline.warehouse.cluster import WarehouseParts, dask_client
from pipeline.config import Config
from pipeline.estimators import Estimator, estimator_class, make_estimator
from pipeline.faults import checkpoint
from pipeline.ingest import IngestResult, ingest
from pipeline.sites import load_sites
from pipeline.stages import run_stages, stage_state  # noqa: F401  (re-exported: pipeline.run.run_stages)
from pipeline.warehouse import Warehouse, WarehouseError

log = logging.getLogger(__name__)


def run_ingest(paths, sites_file, warehouse: Warehouse, config: Config, progress=None, stage_progress=None,
               client=None):
    """Ingest paths with a sites file (each file a task on the Dask ``client`` if given, else in
    threads here), rebuild the stages (with ``client``, one task per day on its workers), record
    the run: (IngestResult, stage statistics or None)."""
    sites = load_sites(sites_file)
    result: IngestResult = ingest(paths, sites, warehouse, config, progress, client=client)
    stats = run_stages(warehouse, config, stage_progress, client=client)
    warehouse.record_run(
        "ingest",
        config.to_json(),
        {"files": [f.__dict__ for f in result.files], "skipped": result.skipped, "n_read": result.n_read,
         "n_accepted": result.n_accepted, "n_rejected": result.n_rejected, "stages": stats},
    )
    return result, stats


@dataclass
class SimulatedNetwork:
    """A simulated network ingested into its own warehouse: the simulation, its files, the
    configuration, the warehouse, the ingest and stage results."""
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
    """A published estimate: its version, its rows, the catalog fields, the fitted estimator, timings."""

    version: int
    radar_bias: pl.DataFrame
    bias_field: pl.DataFrame
    fields: dict
    estimator: Estimator
    timings: dict

    @property
    def warnings(self) -> list[str]:
        """The version's warnings, one per line."""
        return [w for w in (self.fields.get("warnings") or "").splitlines() if w]

    @property
    def gauge(self) -> str:
        """The gauge the version used."""
        return self.fields["gauge"]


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
    """Fit the estimator ``algorithm`` (on ``client``, a ``scheduler``, or a new local cluster) and
    publish what its ``tables()`` return as a new version; stages out of date are rebuilt first
    (with ``scheduler``, per day on its workers). ``terms`` and ``variant`` reach the
    estimators that take them; ``progress(step, total)`` hears its steps."""
    estimator = make_estimator(algorithm, config, terms=terms, variant=variant)
    with contextlib.ExitStack() as stack:
        if scheduler and client is None:  # stages that need a rebuild are built per day on its workers too
            client = stack.enter_context(dask_client(config, scheduler))
            run_stages(warehouse, config, window=window, client=client)
        else:
            run_stages(warehouse, config, window=window)
        if client is None:
            client = stack.enter_context(dask_client(config, scheduler))
        estimator.fit(stack.enter_context(contextlib.closing(WarehouseParts(warehouse, config, client, progress))))
    _weather_reach(warehouse, config, estimator)
    checkpoint("estimate-before-publish")
    tables = estimator.tables()
    fields = {
        **tables.version,
        "config_sha256": config.sha256(),
        "config_json": config.to_json(),
        "input_fingerprint": warehouse.input_fingerprint(),
        "code_version": __version__,
    }
    t0 = time.perf_counter()
    offsets = None if tables.height_offsets is None else tables.height_offsets.to_arrow()
    blocks = None if tables.radar_bias_blocks is None else tables.radar_bias_blocks.to_arrow()
    version = warehouse.publish(tables.radar_bias.to_arrow(), _field_or_empty(tables.bias_field).to_arrow(), fields,
                                offsets, blocks)
    timings = {"publish_s": time.perf_counter() - t0, **estimator.timings_}
    warehouse.record_run(
        "estimate", config.to_json(),
        {"version": version, "algorithm": algorithm, "variant": fields["variant"], "terms": fields["terms"],
         "warnings": estimator.warnings_, "timings": timings},
    )
    return EstimateOutcome(version, tables.radar_bias.with_columns(pl.lit(version).alias("version")),
                           tables.bias_field, fields, estimator, timings)


def _weather_reach(warehouse: Warehouse, config: Config, estimator: Estimator) -> None:
    """With a weather table (``--met``), add to the version's warnings how many of the encounters it
    used lay beyond the table's reach (``met.reach_warning``)."""
    if not (config.heights.met_file and config.heights.term_tuple):
        return
    from pipeline.estimators.encounter_heights import ENCOUNTER_SPANS_SQL
    from pipeline.met import read_met, reach_warning

    met = read_met(config.heights.met_file, config.heights.met_length_km, config.heights.met_hours)
    used = set(estimator.used_encounters_)
    spans = warehouse.query(ENCOUNTER_SPANS_SQL).filter(pl.col("encounter_id").is_in(sorted(used)))
    warning = reach_warning(met, spans)
    if warning is not None:
        estimator.warnings_.append(warning)


def run_change_alarm(warehouse: Warehouse, config: Config, outcome: EstimateOutcome) -> pl.DataFrame:
    """The change alarm after an estimate (``pipeline.products.changes``): the steps within the
    version's window not reported before, written as the version's ``bias_changes`` rows and
    returned. Estimators without per-encounter estimates (the field ones) find none."""
    from pipeline import schemas
    from pipeline.estimators.parametric import RADAR_SPANS_SQL
    from pipeline.products.changes import encounter_series, find_changes, is_known
    from pipeline.warehouse.views import TERM_UNITS

    found = []
    if getattr(outcome.estimator, "own_estimates_", None) is not None:
        series = encounter_series(outcome.estimator, warehouse.query(RADAR_SPANS_SQL))
        n_series = len(outcome.estimator.geometry_.radars) * len(outcome.estimator.terms)
        known = warehouse.query("SELECT * FROM bias_changes WHERE algorithm = ?", params=[outcome.estimator.name])
        joint = getattr(outcome.estimator, "joint_steps_", None)  # with --time-blocks: the joint search
        found = [c for c in find_changes(series, config.changes, n_series, joint)
                 if not is_known(c, known, config.changes.same_change_s)]
    rows = [{**{k: v for k, v in c.items() if k != "change_time_s"}, "unit": TERM_UNITS.get(c["term"], ""),
             "detected_in_version": outcome.version, "algorithm": outcome.estimator.name,
             "change_time": c["change_time_s"]} for c in found]
    frame = pl.DataFrame(rows, schema={n: pl.Float64 if n == "change_time" else pl.from_arrow(
        schemas.BIAS_CHANGES.schema.empty_table()).schema[n] for n in schemas.BIAS_CHANGES.names})
    frame = frame.with_columns(pl.from_epoch((pl.col("change_time") * 1e6).round().cast(pl.Int64), time_unit="us")
                               .dt.replace_time_zone("UTC").alias("change_time")).select(schemas.BIAS_CHANGES.names)
    warehouse.write_changes(outcome.version, frame.to_arrow())
    return frame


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
    with warehouse.connection() as con:
        radar_bias = con.sql("SELECT * FROM radar_bias WHERE version = ?", params=[int(version)]).pl()
        field = con.sql("SELECT * FROM bias_field WHERE version = ?", params=[int(version)]).pl()
    return radar_bias, field


def corrected_frame(plots: pl.DataFrame, warehouse: Warehouse, config: Config, version: int) -> pl.DataFrame:
    """``plots`` (radar, time_s, range_m, azimuth_deg, height_m, east_m, north_m, ...) corrected by a version."""
    from pipeline.products.correction import correct_constants, correct_field

    row = _version(warehouse, version)
    radar_bias, field = _version_tables(warehouse, version)
    sites, frame = warehouse.read_sites(), warehouse.network_frame()
    if estimator_class(row["algorithm"]).corrects_by == "constants":
        return correct_constants(plots, radar_bias, sites, frame)
    return correct_field(plots, field, radar_bias, sites, frame, config.grid.cell_size_m)


def run_correct(warehouse: Warehouse, config: Config, version: int, progress=None) -> tuple[Path, dict]:
    """Write the corrected plots of a version; the original plots are never changed.

    One day and radar at a time (bounded memory), into a staging folder swapped in whole."""
    _version(warehouse, version)
    with warehouse.connection() as con:
        pieces = con.execute("SELECT DISTINCT time::DATE AS day, radar FROM plots ORDER BY ALL").fetchall()
        unplaced = con.execute("SELECT count(*) FROM plots WHERE height_m IS NULL").fetchone()[0]
    staging = warehouse.tmp_dir()
    n_plots = n_corrected = 0
    try:
        for k, (day, radar) in enumerate(pieces):
            if progress:
                progress(k, len(pieces))
            plots = warehouse.query(
                "SELECT plot_id, radar, epoch_us(time) / 1e6 AS time_s, range_m, azimuth_deg, altitude_ft, height_m, "
                "east_m, north_m, up_m, lat_deg, lon_deg FROM plots WHERE radar = ? AND time::DATE = ? "
                "AND height_m IS NOT NULL ORDER BY plot_id", params=[radar, day],
            )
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


def run_export(warehouse: Warehouse, version: int, fmt: str, out: str | Path, sdps: tuple[int, int] = (0, 0)) -> dict:
    """Write a version's constants for a tracker (``pipeline.products.export``): CAT063, JSON or
    CSV into ``out``; returns what was written (radars, radars left out for lack of SAC/SIC)."""
    from pipeline.products.export import cat063_block, export_csv, export_json

    row = _version(warehouse, version)
    radar_bias, _ = _version_tables(warehouse, version)
    rows = radar_bias.sort("radar").to_dicts()
    sites = {s.id: (s.sac, s.sic) if s.sac is not None and s.sic is not None else None for s in warehouse.read_sites()}
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "cat063":
        path.write_bytes(cat063_block(rows, sites, sdps, row["created_at"]))
    elif fmt == "json":
        path.write_text(export_json(row, rows, sites))
    elif fmt == "csv":
        path.write_text(export_csv(rows, sites))
    else:
        raise WarehouseError(f"unknown export format {fmt!r}: choose cat063, json or csv")
    left_out = [r["radar"] for r in rows if not sites.get(r["radar"])] if fmt == "cat063" else []
    return {"path": path, "radars": [r["radar"] for r in rows if r["radar"] not in left_out], "left_out": left_out}


@dataclass
class ReportBase:
    """What every report over the same input shares: the encounter plots and epochs, the
    geometry, each encounter's fitted heights and the synchronised distances before correction."""

    plots: pl.DataFrame
    epochs: pl.DataFrame
    geom: object
    frame: object
    sites: list
    heights: object
    known: dict | None
    before: pl.DataFrame
    input_fingerprint: str


def report_base(warehouse: Warehouse, config: Config) -> ReportBase:
    """The shared part of the reports over the warehouse's current input (see ``ReportBase``)."""
    from pipeline.estimators.encounter_heights import HeightCache, encounter_heights, field_height_settings
    from pipeline.estimators.measurement import NetworkGeometry
    from pipeline.estimators.pooled_heights import PoolSettings
    from pipeline.products.consistency import fitted_heights, synchronised_distances

    sites, frame = warehouse.read_sites(), warehouse.network_frame()
    geom = NetworkGeometry.from_sites(sites, frame)
    with warehouse.connection() as con:
        plots = con.sql("SELECT * FROM encounter_plots ORDER BY encounter_id, time_s, plot_id").pl()
        epochs = con.sql("SELECT * FROM epochs ORDER BY encounter_id, epoch_s, radar").pl()
    # the field estimators' height fit: what their height pass kept (stage encounter_heights) is reused;
    # with the pooled prior, the heights they place the plots at (every encounter's first pass, pooled)
    heights, pool = field_height_settings(config), PoolSettings.from_config(config.heights)
    kept = None
    if heights is not None:
        with contextlib.closing(WarehouseParts(warehouse, config)) as source:
            if pool is None:
                kept = HeightCache.read(source, heights).known()
            else:
                kept = {e: f.values for e, f in encounter_heights(source, heights, pool, keep=False)[0].items()}
    known = fitted_heights(plots, geom, frame, heights, kept)
    before = synchronised_distances(plots, epochs, geom, frame, config.nonparametric, config.grid.cell_size_m, heights,
                                    known)
    return ReportBase(plots, epochs, geom, frame, sites, heights, known, before, warehouse.input_fingerprint())


def run_report(warehouse: Warehouse, config: Config, version: int, out_dir: str | Path | None = None,
               truth_path: str | Path | None = None, tolerances_path: str | Path | None = None,
               base: ReportBase | None = None) -> tuple[Path, Path, dict]:
    """report.html and report.json of a version (``pipeline.products.report``): the first screen
    (biases with lights against the tolerances, consistency, warnings, changes), input, fit,
    consistency per pair, radar and cell, the comparison with the previous version, truth,
    heights, field maps. Written into ``out_dir`` (default: the version's folder, and then the
    warehouse's report index is rewritten). ``base``: the shared part, from ``report_base``, when
    several versions over the same input are reported."""
    from pipeline.products import report_data
    from pipeline.products.consistency import summary, synchronised_distances
    from pipeline.products.report import ReportContext, build_report
    from pipeline.products.adsb_check import check_version  # the independent check, when ADS-B is there
    from pipeline.products.report_health import load_tolerances
    from pipeline.products.report_index import write_index

    row = _version(warehouse, version)
    tolerances = load_tolerances(tolerances_path)
    radar_bias, field = _version_tables(warehouse, version)
    if base is None or base.input_fingerprint != warehouse.input_fingerprint():
        base = report_base(warehouse, config)
    cell_size = config.grid.cell_size_m
    after = synchronised_distances(corrected_frame(base.plots, warehouse, config, version), base.epochs, base.geom,
                                   base.frame, config.nonparametric, cell_size, base.heights, base.known)
    s_before, s_after = summary(base.before), summary(after)
    version_row = {k: (v.isoformat() if hasattr(v, "isoformat") else v) for k, v in row.items() if k != "config_json"}
    figures = {
        "version": version_row,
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
    absolute = estimator_class(row["algorithm"]).absolute_constants
    if truth_path is not None:
        figures["truth"] = _truth_comparison(json.loads(Path(truth_path).read_text()), radar_bias, field, base.sites,
                                             base.frame, cell_size, warehouse, absolute)
    offsets = warehouse.query("SELECT * FROM height_offsets WHERE version = ?", params=[int(version)])
    previous = None
    prev_row = report_data.previous_version(warehouse.read_catalog().to_pylist(), version, row["algorithm"])
    if prev_row is not None:
        prev_bias, _ = _version_tables(warehouse, prev_row["version"])
        prev_json = warehouse.version_dir("radar_bias", prev_row["version"]) / "report.json"
        previous = {"version": prev_row, "radar_bias": prev_bias,
                    "report": json.loads(prev_json.read_text()) if prev_json.exists() else None}
    ctx = ReportContext(
        version=version_row, radar_bias=radar_bias, bias_field=field, sites=base.sites, frame=base.frame,
        cell_size_m=cell_size, tolerances=tolerances, before=base.before, after=after, summary_before=s_before,
        summary_after=s_after, inputs=report_data.input_summary(warehouse, row.get("time_from"), row.get("time_to")),
        absolute_constants=absolute, previous=previous, height_offsets=offsets if offsets.height else None,
        truth=figures.get("truth"),
        changes=report_data.optional_view(warehouse, report_data.CHANGES_VIEW, row["algorithm"]),
        history=report_data.optional_view(warehouse, report_data.HISTORY_VIEW, row["algorithm"]),
        warehouse=warehouse,
        adsb=check_version(warehouse, config, version),
    )
    if offsets.height:
        figures["height_offsets"] = {
            "n_encounters": offsets.height, "mean_offset_m": float(offsets["offset_m"].mean()),
            "spread_m": float(offsets["offset_m"].std() or 0.0), "median_sd_m": float(offsets["offset_sd_m"].median()),
        }
    if ctx.adsb is not None:
        figures["adsb_check"] = ctx.adsb
    html_text, figures = build_report(ctx, figures)
    out = Path(out_dir) if out_dir else warehouse.version_dir("radar_bias", version)
    out.mkdir(parents=True, exist_ok=True)
    html_path, json_path = out / "report.html", out / "report.json"
    html_path.write_text(html_text)
    json_path.write_text(json.dumps(figures, indent=1, default=str))
    if out_dir is None:
        write_index(warehouse)
    return html_path, json_path, figures


def run_reports(warehouse: Warehouse, config: Config, versions, truth_path: str | Path | None = None,
                progress=None) -> list[tuple[Path, Path, dict]]:
    """A report for each of ``versions`` (into each version's folder; the index rewritten),
    the part they share computed once."""
    base = report_base(warehouse, config)
    out = []
    for k, version in enumerate(versions):
        if progress:
            progress(k, len(versions))
        out.append(run_report(warehouse, config, version, truth_path=truth_path, base=base))
    return out


def _truth_comparison(truth: dict, radar_bias: pl.DataFrame, field: pl.DataFrame, sites, frame, cell_size, warehouse,
                      absolute_constants: bool) -> dict:
    """The estimate against a simulation's truth. A field version's range and azimuth summaries are
    in the field's gauge (relative), so only its time biases and its field are compared."""
    from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
    from pipeline.simulation.simulate import RadarTruth

    by_site = {s.id: s for s in sites}
    radars = {}
    for r in truth["radars"]:
        values = {k: v for k, v in r.items() if k not in ("radar", "steps", "drifts") and k in RadarTruth.__dataclass_fields__}
        radars[r["radar"]] = RadarTruth(site=by_site[r["radar"]], **values)
    tau_mean = sum(r.time_bias_s for r in radars.values()) / len(radars)
    constants = []
    for row in radar_bias.iter_rows(named=True):
        t = radars[row["radar"]]
        for col, sd_col, value in (("range_bias_m", "range_bias_sd_m", t.range_bias_m),
                                   ("range_gain_ppm", "range_gain_sd_ppm", t.range_gain_ppm),
                                   ("azimuth_bias_deg", "azimuth_bias_sd_deg", t.azimuth_bias_deg),
                                   ("time_bias_s", "time_bias_sd_s", t.time_bias_s - tau_mean)):
            if row[col] is None or (not absolute_constants and col != "time_bias_s"):
                continue
            err = row[col] - value
            constants.append({"radar": row["radar"], "quantity": col, "estimate": row[col], "sd": row[sd_col],
                              "truth": value, "error": err, "error_sd": err / row[sd_col] if row[sd_col] else None})
    heights = warehouse.query(CELL_HEIGHTS_SQL)
    result = {"constants": constants}
    if field.height:
        shifts = field_truth(field, radars, frame, cell_size, heights)
        result["field"] = relative_shift_error(field, shifts[:, 0], shifts[:, 1])
    return result
