"""The `radar-bias` command line (README, "Using it")."""

from __future__ import annotations

import os
import signal
import sys


def _interrupted_early(signum, frame):  # pragma: no cover - a signal while the modules load: nothing done yet
    sys.stderr.write(f"radar-bias: interrupted ({'SIGTERM' if signum == signal.SIGTERM else 'Ctrl-C'}): "
                     "nothing of this run is visible\n")
    os._exit(128 + signum)


def _spawned_worker() -> bool:
    """Whether this process is a worker that multiprocessing spawned (a Dask worker of this program)."""
    import multiprocessing

    return __name__ == "__mp_main__" or bool(getattr(multiprocessing.current_process(), "_inheriting", False)) \
        or multiprocessing.parent_process() is not None


if _spawned_worker():  # a Dask worker process spawned by this program: a Ctrl-C is the driver's
    signal.signal(signal.SIGINT, signal.SIG_IGN)
elif __name__ == "__main__" or os.path.basename(sys.argv[0]) == "radar-bias":  # the program, not an import
    signal.signal(signal.SIGINT, _interrupted_early)
    signal.signal(signal.SIGTERM, _interrupted_early)

import contextlib
import functools
import logging
import shutil
import threading
from pathlib import Path

import click
import duckdb
import polars as pl
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from pipeline import __version__
from pipeline.config import Config, ConfigError, load_config

console = Console(stderr=True)
out = Console(width=None if sys.stdout.isatty() else 120)
log = logging.getLogger("radar-bias")

# errors whose message is the whole story: printed as one line, no traceback
from pipeline.estimators import ESTIMATORS, EstimationError  # noqa: E402
from pipeline.formats.rawlogs import RawLogError  # noqa: E402
from pipeline.met import MetError, read_met  # noqa: E402
from pipeline.products.export import ExportError  # noqa: E402
from pipeline.sites import SitesError  # noqa: E402
from pipeline.warehouse import Warehouse, WarehouseError  # noqa: E402

class InputError(ValueError):
    """A file or option given on the command line that cannot be used; the message says why."""


USER_ERRORS = (ConfigError, SitesError, RawLogError, WarehouseError, EstimationError, InputError, MetError, ExportError, duckdb.Error, KeyError)


def _os_error_line(exc: OSError) -> str:
    """A permission or file-system error as one line that names the file and what to check."""
    where = f" {exc.filename}" if exc.filename else ""
    if isinstance(exc, PermissionError):
        return f"permission denied:{where} (is the warehouse read-only, or owned by another user?)"
    return f"{exc.strerror or exc}:{where}"


def _fail(message: str) -> None:
    console.print(f"[bold red]radar-bias: error:[/] {message}", highlight=False, soft_wrap=True)
    sys.exit(1)


INTERRUPTED = {"signal": None}  # the first SIGINT / SIGTERM this process received
INTERRUPT_NOTE = {"text": "nothing of this run is visible"}  # what an interrupt leaves, as the command knows it


def _on_signal(signum, frame):
    """SIGINT or SIGTERM: remember which, silence the log (the teardown of a Dask cluster or a
    DuckDB query being stopped would print pages), and unwind from here as KeyboardInterrupt.
    Later signals are ignored, so that the cleanup on the way out finishes."""
    if INTERRUPTED["signal"] is not None:
        return
    INTERRUPTED["signal"] = signum
    logging.disable(logging.CRITICAL)
    raise KeyboardInterrupt


def _interrupted() -> None:
    """One line, then exit 130 (SIGINT) or 143 (SIGTERM)."""
    signum = INTERRUPTED["signal"] or signal.SIGINT
    name = "SIGTERM" if signum == signal.SIGTERM else "Ctrl-C"
    console.print(f"radar-bias: interrupted ({name}): {INTERRUPT_NOTE['text']}", highlight=False, soft_wrap=True)
    sys.stdout.flush()
    sys.stderr.flush()
    sys.exit(128 + int(signum))


def _remove_own_tmp(config) -> None:
    """This process's DuckDB spill folder under the warehouse's _tmp/ (and _tmp/ itself when empty)."""
    from pipeline.warehouse.layout import spill_dir

    try:
        root = Path(config.warehouse.path).resolve()
    except (OSError, AttributeError):
        return
    shutil.rmtree(spill_dir(root), ignore_errors=True)
    try:
        (root / "_tmp").rmdir()
    except OSError:
        pass


def command(fn):
    """Load the configuration, set up logging, turn failures into a one-line reason and exit code 1;
    SIGINT and SIGTERM into one line and exit 130 / 143, this run's temporary files removed."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctx = click.get_current_context()
        obj = ctx.find_object(dict) or {}
        handlers = None
        if threading.current_thread() is threading.main_thread():
            handlers = signal.signal(signal.SIGINT, _on_signal), signal.signal(signal.SIGTERM, _on_signal)
        config = None
        try:
            try:
                config = load_config(obj.get("config"))
                warehouse = kwargs.pop("warehouse", None)
                if warehouse is not None:
                    config = config.override(warehouse__path=warehouse)
                return fn(config, *args, **kwargs)
            finally:
                if config is not None:
                    _remove_own_tmp(config)
        except SystemExit:
            raise
        except BaseException as exc:
            if INTERRUPTED["signal"] is not None or isinstance(exc, KeyboardInterrupt):
                _interrupted()
            if isinstance(exc, USER_ERRORS):
                text = str(exc.args[0]) if isinstance(exc, KeyError) and exc.args else str(exc)  # KeyError quotes its text
                _fail(text.strip().splitlines()[0] if text.strip() else type(exc).__name__)
            if isinstance(exc, OSError) and not obj.get("debug"):
                _fail(_os_error_line(exc))
            if not isinstance(exc, Exception) or obj.get("debug"):  # an unexpected failure: one line, the traceback with --debug
                raise
            _fail(f"{type(exc).__name__}: {exc} (run with --debug for the traceback)")
        finally:
            if handlers is not None and INTERRUPTED["signal"] is None:  # as they were (a test calling commands in-process)
                signal.signal(signal.SIGINT, handlers[0])
                signal.signal(signal.SIGTERM, handlers[1])

    return wrapper


class EstimatorChoice(click.Choice):
    """The registered estimators, read when the option is parsed: one registered after this module
    was imported (a plugin, a test) is a choice too."""

    def __init__(self):
        super().__init__(())

    @property
    def choices(self):
        return tuple(ESTIMATORS)

    @choices.setter
    def choices(self, value):  # click.Choice.__init__ assigns it; the registry is the truth
        pass


def _time_blocks(ctx, param, value):
    if value is None:
        return None
    from pipeline.estimators.time_blocks import parse_duration

    try:
        return parse_duration(value)
    except ValueError as exc:
        raise click.BadParameter(str(exc)) from None


time_blocks_option = click.option(
    "--time-blocks", "time_blocks", default=None, callback=_time_blocks, metavar="DURATION",
    help="Parametric: also biases per time block of DURATION (1h, 30min, 900s; 0: off) with a random walk "
         "between neighbours, published in radar_bias_blocks, and the change search in the joint fit "
         "(default: parametric.time_block_s; README, 'Biases within the window').")


def _with_time_blocks(config: Config, seconds: float | None) -> Config:
    return config if seconds is None else config.override(parametric__time_block_s=float(seconds))


warehouse_option = click.option(  # checked by Warehouse.open: one line, not a usage error
    "--warehouse", type=str, default=None, help="Warehouse root (default: warehouse.path in the configuration, ./warehouse)."
)


@click.group(context_settings={"help_option_names": ["-h", "--help"], "max_content_width": 100})
@click.option("--config", type=click.Path(exists=True, dir_okay=False), help="TOML file overriding conf/radar-bias.toml.")
@click.option("-v", "--verbose", is_flag=True, help="More log lines.")
@click.option("--debug", is_flag=True, help="Show tracebacks of unexpected errors.")
@click.version_option(__version__, prog_name="radar-bias")
@click.pass_context
def main(ctx, config, verbose, debug):
    """Estimate and correct the systematic errors of ATC radars from their own plots."""
    ctx.ensure_object(dict)
    ctx.obj.update(config=config, debug=debug)
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="radar-bias: %(levelname)s: %(message)s",
        stream=sys.stderr,
    )


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(), console=console, transient=True, disable=not console.is_terminal,
    )


# ---- simulate ---------------------------------------------------------------
class _SimulateCommand(click.Command):
    """`simulate`, whose help lists the scenarios from ``simulation.simulate.SCENARIOS`` itself."""

    def format_epilog(self, ctx, formatter):
        from pipeline.simulation.simulate import SCENARIOS

        with formatter.section("Scenarios"):
            formatter.write_dl([(s.name, s.description) for s in SCENARIOS.values()])
        super().format_epilog(ctx, formatter)


@main.command(cls=_SimulateCommand)
@click.argument("scenario")
@click.argument("out_dir", type=click.Path(file_okay=False))
@click.option("--seed", type=int, default=1, show_default=True, help="Random seed; the same seed gives the same files.")
@click.option("--hours", type=float, default=None, help="Override the scenario's duration.")
@click.option("--flights", type=int, default=None, help="Override the scenario's number of flights.")
@click.option("--start", type=click.DateTime(formats=["%Y-%m-%d", "%Y-%m-%dT%H:%M:%S"]), default=None,
              help="UTC start of the simulated traffic (default 2026-03-01).")
@click.option("--format", "fmt", type=click.Choice(["csv", "asterix", "pcap"]), default="csv", show_default=True,
              help="Raw logs as CSV.gz per radar, ASTERIX CAT048+CAT034 per radar (.ast), or one dual-LAN pcap.")
@click.option("--adsb", is_flag=True, help="The aircraft's ADS-B reports too, as CAT021: in the capture, or logs/adsb_<date>.ast.")
@click.option("--step", "steps", multiple=True, metavar="RADAR,TERM,WHEN,SIZE",
              help="A bias step: from WHEN (UTC, 2026-03-06T10:30:00) on, RADAR's TERM (range m, gain ppm, azimuth deg, "
                   "time s) is SIZE larger. Repeatable.")
@click.option("--drift", "drifts", multiple=True, metavar="RADAR|*,TERM,AMPLITUDE[,PEAK_HOUR]",
              help="A daily cycle of AMPLITUDE in TERM of RADAR (* every radar), largest at PEAK_HOUR UTC (default 14). Repeatable.")
@command
def simulate(config: Config, scenario, out_dir, seed, hours, flights, start, fmt, adsb, steps, drifts):
    """Simulate a radar network with known biases: raw logs, a sites file and the truth.

    SCENARIO is one of the scenarios listed below.
    """
    from pipeline.simulation.simulate import scenario_by_name, simulate as run_simulation
    from pipeline.simulation.files import write_simulation

    spec = scenario_by_name(scenario, hours, flights, adsb)
    if start is not None:
        import dataclasses
        from datetime import timezone

        spec = dataclasses.replace(spec, start=start.replace(tzinfo=timezone.utc))
    if steps or drifts:
        from pipeline.simulation.simulate import parse_drift, parse_step, with_movements

        by_radar_steps, by_radar_drifts = {}, {}
        for text in steps:
            rid, item = parse_step(text)
            by_radar_steps.setdefault(rid, []).append(item)
        for text in drifts:
            rid, item = parse_drift(text)
            by_radar_drifts.setdefault(rid, []).append(item)
        spec = with_movements(spec, by_radar_steps, by_radar_drifts)
    with console.status(f"simulating {spec.name}: {spec.description}"):
        sim = run_simulation(spec, seed)
        files = write_simulation(sim, out_dir, fmt)
    out.print(f"simulated {sim.plots.height:,} plots of {len(spec.radars)} radars over {spec.hours:g} h (seed {seed})"
              + (f" and {sim.adsb.height:,} ADS-B reports" if sim.adsb is not None else ""))
    out.print(f"logs:  {files['logs']}\nsites: {files['sites']}\ntruth: {files['truth']}")


# ---- ingest -------------------------------------------------------------------
@main.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@click.option("--radars", "sites_file", required=True, type=click.Path(), help="Sites TOML (see the README, Input).")
@click.option(
    "--date", "asterix_date", default=None, type=click.DateTime(formats=["%Y-%m-%d"]),
    help="UTC date of the first record of raw ASTERIX files without one in their name (captures carry their own).",
)
@click.option("--scheduler", default=None,
              help="Address of a running Dask scheduler: each file is converted as a task on its workers, and the SQL "
                   "stages are built as one task per day (each its own DuckDB, the same tables); the workers must see "
                   "the same files and warehouse (default: threads and one DuckDB in this process).")
@warehouse_option
@command
def ingest(config: Config, paths, sites_file, asterix_date, scheduler):
    """Ingest raw plot logs into the warehouse: CSV, CSV.gz, Parquet, and ASTERIX CAT048/CAT034
    as raw data blocks (.ast, .raw) or pcap/pcapng captures of ASTERIX over UDP. Folders are
    searched recursively; the format is recognised from the content.

    Safe to re-run: a file already ingested (same content) is skipped. Every row (ASTERIX:
    every record, every bad piece with its byte offset) is accepted or kept in `rejects`
    with its reason; identical copies from the second LAN of a dual-LAN feed are rejected
    as copies. The SQL stages are rebuilt after.
    """
    from pipeline.run import run_ingest
    from pipeline.warehouse.cluster import dask_client

    INTERRUPT_NOTE["text"] = ("each file is committed whole or not at all: those done before it stay, "
                              "the rest of this run is not visible; run the same command again to go on")
    if asterix_date:
        config = config.override(ingest__asterix_date=asterix_date.date().isoformat())
    from pipeline.sites import load_sites

    load_sites(sites_file)  # a wrong sites file or path is an error before anything is created
    for given in paths:
        if not Path(given).exists():
            raise RawLogError(f"{given} does not exist")
    with contextlib.ExitStack() as stack:  # a scheduler that cannot be reached is an error before anything is created
        client = stack.enter_context(dask_client(config, scheduler)) if scheduler else None
        warehouse = Warehouse.from_config(config, create=True)
        with _progress() as bar:
            task = bar.add_task("ingest", total=1)

            def on_file(name, done, total):
                bar.update(task, completed=done, total=total, description=f"ingest {Path(name).name}" if name else "ingest")

            stage_task = None

            def on_stage(name):
                nonlocal stage_task
                if stage_task is None:
                    stage_task = bar.add_task("stages", total=None)
                bar.update(stage_task, description=f"stage {name}")

            result, stats = run_ingest(list(paths), sites_file, warehouse, config, on_file, on_stage, client)
    _print_ingest(result, stats, warehouse)


def _print_ingest(result, stats, warehouse: Warehouse) -> None:
    """The ingest's summary: per file and in total, then what it noticed."""
    table = Table("file", "status", "read", "accepted", "rejected", title="ingest", title_justify="left")
    for f in result.files:
        table.add_row(f.source, f.status + (f": {f.message}" if f.message else ""), f"{f.n_read:,}", f"{f.n_accepted:,}", f"{f.n_rejected:,}")
    table.add_row("[bold]total", "", f"{result.n_read:,}", f"{result.n_accepted:,}", f"{result.n_rejected:,}")
    out.print(table)
    for f in result.files:
        if f.n_service:
            out.print(f"{Path(f.source).name}: {f.n_service:,} CAT034 service messages (table service_messages)")
        if f.n_adsb:
            out.print(f"{Path(f.source).name}: {f.n_adsb:,} CAT021 ADS-B reports (table adsb_reports; `check-adsb`)")
        for note in f.notes:
            out.print(f"[yellow]warning[/]: {Path(f.source).name}: {note}")
    for s in result.skipped:
        out.print(f"skipped (not .csv, .csv.gz, .parquet, .ast, .raw, .pcap or .pcapng, or inside the warehouse): {s}")
    if result.n_blank:
        out.print(f"blank lines skipped: {result.n_blank:,}")
    if result.n_unplaced:
        out.print(f"plots accepted without a position (no altitude_ft: primary-only, or no altitude column; "
                  f"they take no part in the estimates): {result.n_unplaced:,}")
    if result.changed_sites:
        out.print(f"site records added or changed: {', '.join(result.changed_sites)}")
    for radar, n in result.replaced.items():
        out.print(f"site of {radar} moved: {n:,} plots placed again from the new site record (stages rebuilt)")
    if stats:
        out.print("stages: " + ", ".join(f"{k} {v['rows']:,} rows ({v['seconds']:.2f} s)" for k, v in stats.items()))
    out.print(f"warehouse: {warehouse.root}")


# ---- estimate -------------------------------------------------------------------
@main.command()
@click.option("--algorithm", type=EstimatorChoice(), required=True, help="The estimator.")
@click.option("--terms", default="range,azimuth", show_default=True,
              help="Constants to estimate (parametric): range,azimuth[,gain][,time].")
@click.option("--variant", type=click.Choice(["nonlinear", "linearized"]), default="nonlinear", show_default=True,
              help="Parametric: Gauss-Newton rounds to the joint solution, or one linearised round.")
@click.option("--scheduler", default=None,
              help="Address of a running Dask scheduler (default: a local cluster); SQL stages out of date are "
                   "rebuilt on its workers too, one task per day.")
@click.option("--met", type=click.Path(dir_okay=False), default=None,
              help="Weather table (CSV/Parquet: time, lat_deg, lon_deg, qnh_hpa, temperature_deviation_k) "
                   "as the prior mean of the aircraft's height offsets (README, 'Weather prior'); "
                   "default: heights.met_file, else the standard atmosphere.")
@time_blocks_option
@warehouse_option
@command
def estimate(config: Config, algorithm, terms, variant, scheduler, met, time_blocks):
    """Estimate the radars' biases and publish a new version of the bias tables.

    Parametric: the change alarm then searches the version's window for a step (rows in
    bias_changes, printed; the exit status stays 0, unlike nightly's 4)."""
    from pipeline.run import run_estimate

    config = _with_time_blocks(config, time_blocks)
    if met is not None:
        config = config.override(heights__met_file=str(Path(met).resolve()))
        table = read_met(config.heights.met_file, config.heights.met_length_km, config.heights.met_hours)
        out.print(f"weather table: {table.n:,} observations used, {table.rejects.height:,} left out"
                  + "".join(f"\n  line {r['line']}: {r['reason']}" for r in table.rejects.head(5).iter_rows(named=True)))
    warehouse = Warehouse.from_config(config)
    if warehouse.read_manifest().num_rows == 0:
        raise WarehouseError(f"warehouse {warehouse.root} holds no plots: run `radar-bias ingest LOGS --radars SITES.toml "
                             f"--warehouse {warehouse.root}` first")
    with _progress() as bar:
        task = bar.add_task(f"{algorithm} estimate", total=None)

        def on_round(i, n):
            bar.update(task, completed=i, total=n, description=f"{algorithm}: round {i + 1}")

        outcome = run_estimate(warehouse, config, algorithm, terms, variant, scheduler, progress=on_round)
    fields = outcome.fields
    kind = ", ".join(x for x in (algorithm, fields.get("variant")) if x)
    out.print(f"published version {outcome.version} ({kind}); gauge: {outcome.gauge}")
    if fields.get("smoothing_lambda") is not None:
        out.print(f"smoothing lambda {fields['smoothing_lambda']:.4g}: {fields['lambda_method']}")
    print_radar_bias(outcome.radar_bias)
    for w in outcome.warnings:
        console.print(f"[yellow]warning:[/] {w}", highlight=False)
    if getattr(outcome.estimator, "own_estimates_", None) is not None:  # the change alarm, as after a nightly
        from pipeline.run import run_change_alarm

        for c in run_change_alarm(warehouse, config, outcome).iter_rows(named=True):
            console.print(f"[red]change:[/] {c['radar']} {c['term']} {c['delta']:+.4g} {c['unit']} (sd {c['delta_sd']:.2g}) "
                          f"at {c['change_time']:%Y-%m-%d %H:%M} UTC (z {c['significance']:.1f}; bias_changes)",
                          highlight=False)


def print_radar_bias(frame: pl.DataFrame, truth: dict | None = None) -> None:
    """Print ``radar_bias`` rows as a table (estimate ± sd), beside the truth when given."""
    table = Table("radar", "range bias m", "gain ppm", "azimuth bias deg", "time bias s", "tracks", "plots")
    def cell(row, col, sd_col, fmt):
        return "-" if row[col] is None else f"{row[col]:{fmt}} ± {row[sd_col]:{fmt}}"

    psr = "psr_range_bias_m" in frame.columns and frame["psr_range_bias_m"].is_not_null().any()
    if psr:  # a radar with PSR constants of its own
        table.add_column("PSR range bias m")
        table.add_column("PSR azimuth bias deg")
    for row in frame.iter_rows(named=True):
        table.add_row(
            row["radar"], cell(row, "range_bias_m", "range_bias_sd_m", ".2f"),
            cell(row, "range_gain_ppm", "range_gain_sd_ppm", ".1f"),
            cell(row, "azimuth_bias_deg", "azimuth_bias_sd_deg", ".4f"), cell(row, "time_bias_s", "time_bias_sd_s", ".3f"),
            f"{row['n_tracks']:,}", f"{row['n_plots']:,}",
            *((cell(row, "psr_range_bias_m", "psr_range_bias_sd_m", ".2f"),
               cell(row, "psr_azimuth_bias_deg", "psr_azimuth_bias_sd_deg", ".4f")) if psr else ()),
        )
    out.print(table)


# ---- sql ----------------------------------------------------------------------------
READ_ONLY_STATEMENTS = {duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN}


SQL_BATCH_ROWS = 20_000  # rows fetched and written at a time by `sql --format csv|json`


@main.command()
@click.argument("query")
@click.option("--format", "fmt", type=click.Choice(["table", "csv", "json"]), default="table", show_default=True)
@click.option("--max-rows", type=int, default=100, show_default=True, help="Rows shown by --format table.")
@click.option("--limit", type=click.IntRange(min=0), default=None, help="At most N rows of the result.")
@warehouse_option
@command
def sql(config: Config, query, fmt, max_rows, limit):
    """Run read-only DuckDB SQL over the warehouse views.

    csv and json are streamed: written 20,000 rows at a time as DuckDB makes them, so output
    starts at once and memory stays bounded (DuckDB's own limit, warehouse.duckdb_memory_limit,
    beyond which a sort or join spills to disk, plus one batch). In csv, nested values (lists,
    structs) are written as JSON text. json is one array of row objects, one row to a line.

    Views: plots, rejects, resolved, manifest, sites, tracks, track_plots, grid, encounters,
    encounter_plots, epochs, segments, segment_plots, tuples, cell_sets, segment_pairs,
    cross_track_sets, radar_bias, bias_field, versions, radar_bias_latest, bias_field_latest,
    bias_history (the constants over the versions), bias_changes (the change alarm's findings).
    """
    statements = duckdb.extract_statements(query)
    if not statements:
        raise WarehouseError("no SQL statement given")
    refused = [s.type.name for s in statements if s.type not in READ_ONLY_STATEMENTS]
    if refused:
        raise WarehouseError(f"radar-bias sql is read-only: {', '.join(refused)} statements are not allowed")
    warehouse = Warehouse.from_config(config)
    with warehouse.connection(read_only_sql=True) as con:
        for statement in statements[:-1]:
            con.sql(statement.query)
        relation = con.sql(statements[-1].query)
        if relation is None:  # EXPLAIN and the like without a result
            return
        if fmt == "table":
            shown = relation.limit(max_rows + 1 if limit is None else min(limit, max_rows + 1)).pl()
            with pl.Config(tbl_rows=max_rows, tbl_cols=-1, fmt_str_lengths=80, tbl_width_chars=60_000,
                           fmt_float="full"):
                print(shown.head(max_rows))
            if shown.height > max_rows:
                console.print(f"(more than {max_rows:,} rows: --max-rows N shows more, --format csv or json writes them all)")
            return
        if limit is not None:
            relation = relation.limit(limit)
        write_result(relation, fmt, sys.stdout)


def write_result(relation, fmt: str, stream) -> int:
    """Write a DuckDB relation to ``stream`` as csv or json, ``SQL_BATCH_ROWS`` rows at a time
    (nested values as JSON text in csv); returns the rows written."""
    nested = [name for name, kind in zip(relation.columns, relation.types) if str(kind).endswith("]") or
              str(kind).upper().startswith(("STRUCT", "MAP", "UNION"))]
    if fmt == "csv" and nested:
        relation = relation.project(", ".join(
            f'to_json("{c}")::VARCHAR AS "{c}"' if c in nested else f'"{c}"' for c in relation.columns))
    reader = (relation.to_arrow_reader if hasattr(relation, "to_arrow_reader") else relation.fetch_arrow_reader)(SQL_BATCH_ROWS)
    n, first = 0, True
    if fmt == "json":
        stream.write("[")
    for batch in reader:
        frame = pl.from_arrow(batch)
        if not isinstance(frame, pl.DataFrame) or frame.height == 0:
            continue
        if fmt == "csv":
            stream.write(frame.write_csv(include_header=first))
        else:
            lines = frame.write_ndjson().rstrip("\n").replace("\n", ",\n")
            stream.write(("\n" if first else ",\n") + lines)
        first = False
        n += frame.height
        stream.flush()
    if fmt == "csv" and first:  # no rows: the header alone
        stream.write(",".join(relation.columns) + "\n")
    if fmt == "json":
        stream.write("\n]\n" if not first else "]\n")
    return n


@main.command()
@click.option("--version", "version", type=int, required=True, help="The published version to apply.")
@warehouse_option
@command
def correct(config: Config, version):
    """Apply a published version to the plots: a new corrected-plots dataset (view corrected_plots).

    Parametric: the exact inverse of the constants. Field versions: the shift interpolated
    bilinearly between cell centres is removed; plots in cells without support are kept as
    they were with corrected = false. The original plots are never changed.
    """
    from pipeline.run import run_correct

    warehouse = Warehouse.from_config(config)
    with console.status(f"correcting the plots with version {version}"):
        path, stats = run_correct(warehouse, config, version)
    out.print(f"corrected {stats['n_corrected']:,} of {stats['n_plots']:,} placed plots with version {version} "
              f"({stats['n_plots'] - stats['n_corrected']:,} left as they were: no support); "
              f"{stats['n_without_altitude_left_out']:,} plots without altitude left out")
    out.print(f"written: {path}; query it as the view corrected_plots")


@main.command()
@click.option("--version", "version", type=int, required=True, help="The published version to export.")
@click.option("--format", "fmt", type=click.Choice(["cat063", "json", "csv"]), required=True,
              help="ASTERIX CAT063 (one record per radar with its SAC/SIC), or JSON / CSV for tracker configuration files.")
@click.option("--out", "out_file", type=click.Path(dir_okay=False), required=True, help="The file to write.")
@click.option("--sdps", default="0/0", show_default=True, help="CAT063: SAC/SIC of the sender (I063/010).")
@warehouse_option
@command
def export(config: Config, version, fmt, out_file, sdps):
    """Write a version's constants for a tracker: CAT063 sensor status records (I063/070 time-stamping
    bias, /080 SSR range gain and bias, /081 SSR azimuth bias, /090-/091 PSR when estimated; the README
    lists the scaling), JSON or CSV. Signs as the contract: a bias is measured minus true."""
    from pipeline.run import run_export

    try:
        sdps_ids = tuple(int(x) for x in sdps.split("/"))
        assert len(sdps_ids) == 2 and all(0 <= x <= 255 for x in sdps_ids)
    except (ValueError, AssertionError):
        raise WarehouseError(f"--sdps {sdps!r}: give SAC/SIC, two integers 0-255 (e.g. 25/200)") from None
    warehouse = Warehouse.from_config(config)
    done = run_export(warehouse, version, fmt, out_file, sdps_ids)
    out.print(f"version {version}: {len(done['radars'])} radar(s) written as {fmt} to {done['path']}")
    if done["left_out"]:
        console.print(f"[yellow]warning:[/] left out (no sac/sic in the sites file): {', '.join(done['left_out'])}",
                      highlight=False)


@main.command()
@click.option("--version", "version", type=int, default=None,
              help="The published version to report on (any algorithm's). Required unless --index.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for report.html and report.json (default: the version's folder in the warehouse; "
                   "the warehouse's report index is then rewritten).")
@click.option("--truth", "truth_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="A simulation's truth.json: compare the estimate with it.")
@click.option("--tolerances", "tolerances_path", type=click.Path(exists=True, dir_okay=False), default=None,
              help="A TOML over conf/report.toml: the traffic lights' bias limits, k_sd, their source, ACPs per turn.")
@click.option("--index", "index_only", is_flag=True,
              help="Only rewrite the index of the warehouse's reports (<warehouse>/reports/index.html).")
@warehouse_option
@command
def report(config: Config, version, out_dir, truth_path, tolerances_path, index_only):
    """Write report.html (self-contained, with pictures) and report.json (its figures) for a version.

    The first screen answers "is my network healthy": per radar the biases with their sds and a
    traffic light against the tolerances, the consistency between radars before and after
    correction, warnings and detected changes. Then input, fit, consistency per radar pair,
    radar and cell, the biases in m, deg, mdeg and ACP, the comparison with the previous version
    of the same algorithm, heights and the bias field on maps.
    """
    from pipeline.products.report_index import write_index
    from pipeline.run import run_report

    if truth_path is not None:
        import json

        try:
            truth = json.loads(Path(truth_path).read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"--truth {truth_path} is not a simulation's truth.json: not JSON ({exc})") from None
        if not isinstance(truth, dict) or "radars" not in truth:
            raise InputError(f"--truth {truth_path} is not a simulation's truth.json: it has no \"radars\"")
    warehouse = Warehouse.from_config(config)
    if index_only:
        out.print(f"report index: {write_index(warehouse)}")
        return
    if version is None:
        raise ConfigError("give --version N (see `radar-bias sql \"SELECT * FROM versions\"`), or --index")
    with console.status(f"reporting on version {version}"):
        html_path, json_path, figures = run_report(warehouse, config, version, out_dir, truth_path, tolerances_path)
    health = figures["sections"]["health"]
    out.print(f"{health['verdict']}; consistency between radars: {figures['consistency_rms_before_m']:.1f} m before, "
              f"{figures['consistency_rms_after_m']:.1f} m after ({figures['consistency_improvement']:.1f}x)")
    out.print(f"report: {html_path}\nfigures: {json_path}")
    if out_dir is None:
        out.print(f"report index: {warehouse.root / 'reports' / 'index.html'}")


@main.command("check-adsb")
@click.option("--version", "version", type=int, required=True, help="The published version to check.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Also write the figures to this JSON file.")
@warehouse_option
@command
def check_adsb(config: Config, version, json_path):
    """Check a version against the ADS-B reports (CAT021) in the warehouse, independently of the estimators.

    Per radar: range and azimuth residuals (radar minus the time-aligned ADS-B position of the same
    address) before and after correction, and the offsets with the ADS-B lag fitted beside them;
    the fitted height offsets against ADS-B geometric height minus flight level. The quality filter
    is [adsb_check] in the configuration. `report` shows the same section when ADS-B is present.
    """
    import json

    from pipeline.products.adsb_check import check_version
    from pipeline.run import _version

    warehouse = Warehouse.from_config(config)
    _version(warehouse, version)
    with console.status(f"checking version {version} against ADS-B"):
        figures = check_version(warehouse, config, version)
    if figures is None:
        raise WarehouseError("no ADS-B reports in the warehouse: ingest a recording with CAT021 "
                             "(or simulate one with `radar-bias simulate ... --adsb`)")
    out.print(f"{figures['n_plots_matched']:,} of {figures['n_plots_of_adsb_aircraft']:,} plots of aircraft with ADS-B reports matched to "
              f"{figures['n_usable_reports']:,} of {figures['n_reports']:,} ADS-B reports ({figures['n_aircraft']} aircraft)")
    out.print(f"quality filter: {figures['quality_filter']}")
    table = Table("radar", "plots", "range mean before m", "after", "range offset after m", "azimuth mean before deg",
                  "after", "azimuth offset after deg", "ADS-B lag s", title=f"version {version} against ADS-B (radar minus ADS-B)",
                  title_justify="left")
    for r in figures["per_radar"]:
        b, a = r["before"], r["after"] or {}
        fit = a.get("offsets") or {}

        def pm(key, spec):
            return "-" if key not in fit else f"{fit[key]:{spec}} ± {fit[key.rsplit('_', 1)[0] + '_se_' + key.rsplit('_', 1)[1]]:{spec}}"

        def mean(stats, key, spec):
            return "-" if "mean" not in stats.get(key, {}) else f"{stats[key]['mean']:{spec}}"

        table.add_row(r["radar"], f"{b['range_m']['n']:,}", mean(b, "range_m", ".1f"), mean(a, "range_m", ".1f"),
                      pm("range_offset_m", ".1f"), mean(b, "azimuth_deg", ".4f"), mean(a, "azimuth_deg", ".4f"),
                      pm("azimuth_offset_deg", ".4f"), pm("time_offset_s", ".3f"))
    out.print(table)
    h = figures.get("height_check")
    if h and h.get("n_encounters"):
        out.print(f"height check, {h['n_encounters']} encounters: fitted offset minus ADS-B (geometric height minus flight "
                  f"level) mean {h['mean_difference_m']:.1f} m, median |d| {h['median_abs_difference_m']:.1f} m, RMS "
                  f"{h['rms_difference_m']:.1f} m = {h['rms_difference_sd']:.2f} of their sds")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=1, default=str))
        out.print(f"figures: {json_path}")


@main.command()
@click.option("--archive", type=click.Path(exists=True, file_okay=False), required=True, help="Folder of raw logs (searched recursively).")
@click.option("--radars", "sites_file", type=click.Path(), required=True, help="Sites TOML.")
@click.option("--window-days", type=int, default=3, show_default=True, help="Estimate over the last N days of plots.")
@click.option("--algorithms", default="parametric,nonparametric", show_default=True,
              help="Estimators to run, comma-separated; each version published gets a report.")
@click.option("--scheduler", default=None,
              help="Address of a running Dask scheduler: the new files are converted, the SQL stages built (one task "
                   "per day) and the estimates fitted on its workers (default: ingest and stages in this process, "
                   "the estimates on a local cluster).")
@click.option("--dry-run", is_flag=True, help="Print the plan (files, days, estimators) and change nothing.")
@click.option("--no-report", is_flag=True, help="Do not write the report (the estimates and the change alarm only).")
@time_blocks_option
@warehouse_option
@command
def nightly(config: Config, archive, sites_file, window_days, algorithms, scheduler, dry_run, no_report, time_blocks):
    """Incremental run over an archive: ingest what is new, estimate over a rolling window, report.

    Exit status: 0 done, 4 done and a bias change found (rows in bias_changes; the run record's
    "changes"), 2 nothing new (nothing published), 3 another run holds the lock, 1 failed. A run
    record is appended to <warehouse>/nightly.jsonl.
    """
    from pipeline.jobs.nightly import run_nightly

    config = _with_time_blocks(config, time_blocks)
    names = tuple(a.strip() for a in algorithms.split(",") if a.strip())
    unknown = [a for a in names if a not in ESTIMATORS]
    if not names or unknown:
        raise EstimationError(f"--algorithms: unknown {', '.join(unknown) or '(none given)'}; "
                              f"choose from {', '.join(ESTIMATORS)}")
    warehouse = Warehouse.from_config(config, create=True)
    result = run_nightly(archive, sites_file, warehouse, config, window_days=window_days, algorithms=names,
                         scheduler=scheduler, dry_run=dry_run, say=out.print, report=not no_report)
    (out.print if result.exit_code in (0, 2, 4) else console.print)(f"radar-bias nightly: {result.message}")
    sys.exit(result.exit_code)


# ---- demo and benchmark ----------------------------------------------------------------
@main.command()
@click.option("--keep", type=click.Path(file_okay=False), default=None, help="Keep the simulated files and warehouse here.")
@click.option("--variant", type=click.Choice(["nonlinear", "linearized"]), default="nonlinear", show_default=True)
@command
def demo(config: Config, keep, variant):
    """Simulate a network with known biases, run the whole pipeline, show the estimates beside the truth."""
    from pipeline.jobs.demo import run_demo

    run_demo(config, keep, variant, console, out)


@main.command()
@click.option("--scenario", default="constant", show_default=True, help="Simulated scenario to run.")
@click.option("--scale", type=float, default=1.0, show_default=True, help="Multiply the scenario's flights by this.")
@click.option("--hours", type=float, default=None, help="Override the scenario's duration.")
@click.option("--variant", type=click.Choice(["nonlinear", "linearized"]), default="nonlinear", show_default=True)
@click.option("--workdir", type=click.Path(file_okay=False), default=None, help="Where to put the files (default: a temporary folder).")
@click.option("--parametric-only", is_flag=True, help="Of the estimates, time only the parametric one (beside its plain reference).")
@click.option("--no-references", is_flag=True, help="Leave out the plain references (the parametric one takes about 8x the estimate).")
@command
def benchmark(config: Config, scenario, scale, hours, variant, workdir, parametric_only, no_references):
    """Time every stage on a simulated network: wall and CPU time, plots/s, peak memory of all processes;
    each estimate beside a plain single-process reference (the parametric one: a joint Gauss-Newton of the
    same model; the field ones: the same estimator without Dask, with its numpy kernels). Days already
    simulated in --workdir (same scenario and seed) are reused."""
    from pipeline.jobs.benchmark import run_benchmark

    run_benchmark(config, scenario, scale, hours, variant, workdir, out, parametric_only, not no_references)


@main.command()
def tables():
    """Print the table reference (Markdown), generated from pipeline/schemas.py."""
    from pipeline.schemas import markdown

    click.echo(markdown())



def run() -> None:
    """The console script: the command, then an exit that skips the interpreter's teardown.

    Everything a command writes is complete (atomic) when it returns, so nothing is lost by
    leaving with ``os._exit`` after flushing; what it avoids is a C++ thread pool torn down
    while a thread is alive at interpreter exit ("terminate called without an active
    exception", SIGABRT; seen here after a run on a separate Dask scheduler, as in
    duckdb/duckdb#13904), which would turn a finished run into exit status -6."""
    import os

    try:
        main()
        code = 0
    except KeyboardInterrupt:  # before or after a command's own handling (parsing, imports)
        console.print(f"radar-bias: interrupted: {INTERRUPT_NOTE['text']}", highlight=False)
        code = 128 + int(INTERRUPTED["signal"] or signal.SIGINT)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if not isinstance(exc.code, (int, type(None))):
            print(exc.code, file=sys.stderr)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()
