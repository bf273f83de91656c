"""`radar-bias benchmark`: every stage timed on a simulated network, with floors to compare.

Per stage: wall time, CPU time of all processes (Dask workers included), plots per
second, and peak resident memory of the whole process tree, sampled every 50 ms.
Floors, measured in the same run on the same files: DuckDB's own read_csv -> Parquet
copy (for ingest), a DuckDB scan of the plot Parquet (for any stage reading all plots),
for the parametric estimate a plain single-process joint Gauss-Newton of the same model
(``reference_fit``) with as many passes, and for each field estimate the same estimator
in one process without Dask and with its numpy kernels (``field_reference``).
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import platform
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path

import numpy as np
import psutil
from rich.table import Table

from pipeline.warehouse.cluster import dask_client
from pipeline.config import Config
from pipeline.ingest import ingest
from pipeline.run import run_correct, run_estimate
from pipeline.stages import run_stages
from pipeline.simulation.simulate import scenario_by_name, simulate
from pipeline.simulation.files import write_simulation
from pipeline.sites import load_sites
from pipeline.warehouse import Warehouse


@dataclass
class Measure:
    """One measured step: wall and CPU seconds, the plots it handled, the peak memory of the process tree."""

    stage: str
    wall_s: float
    cpu_s: float
    plots: int
    peak_rss_mib: float
    note: str = ""

    @property
    def plots_per_s(self) -> float:
        """Throughput: plots per wall-clock second."""
        return self.plots / self.wall_s if self.wall_s > 0 else float("nan")


class TreeMeter:
    """Wall time, CPU time and peak RSS of this process and all its descendants."""

    def __init__(self, interval_s: float = 0.05):
        self.root = psutil.Process(os.getpid())
        self.interval = interval_s

    def _tree(self):
        procs = [self.root]
        try:
            procs += self.root.children(recursive=True)
        except psutil.Error:
            pass
        return procs

    def _sample(self):
        rss, cpu = 0, {}
        for p in self._tree():
            try:
                with p.oneshot():
                    rss += p.memory_info().rss
                    t = p.cpu_times()
                    cpu[p.pid] = t.user + t.system
            except psutil.Error:
                continue
        return rss, cpu

    def __enter__(self):
        self.peak = 0
        _, self.cpu_start = self._sample()
        self.cpu_last = dict(self.cpu_start)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.t0 = time.perf_counter()
        self.thread.start()
        return self

    def _run(self):
        while not self.stop.is_set():
            rss, cpu = self._sample()
            self.peak = max(self.peak, rss)
            self.cpu_last.update(cpu)
            self.stop.wait(self.interval)

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.t0
        self.stop.set()
        self.thread.join()
        rss, cpu = self._sample()
        self.peak = max(self.peak, rss)
        self.cpu_last.update(cpu)
        self.cpu = sum(v - self.cpu_start.get(pid, 0.0) for pid, v in self.cpu_last.items())
        return False


def synthetic_solve(n_cells_side: int = 60, n_radars: int = 8, tuples: int = 12, seed: int = 0, sandwich: bool = True,
                    cells_per_encounter: int = 5):
    """The stage-2 solve of a 600 km x 600 km grid at 10 km cells with 8 radars (57,600 unknowns,
    ``synthetic_system``): the unknowns, the solution and the solve's seconds (the cells not included)."""
    from pipeline.estimators.field_solve import solve_field

    sets, scores = synthetic_system(n_cells_side, n_radars, tuples, seed, sandwich, cells_per_encounter)
    t0 = time.perf_counter()
    sol = solve_field(sets, gauge="mean", reference=None, method="fixed", fallback=1e-2, n_probes=48, scores=scores)
    return 2 * n_radars * len(sets), sol, time.perf_counter() - t0


def synthetic_system(n_cells_side: int = 60, n_radars: int = 8, tuples: int = 12, seed: int = 0, sandwich: bool = True,
                     cells_per_encounter: int = 5, split: bool = False):
    """The cells' quadratics (``CellSet``) of a 600 km x 600 km grid at 10 km cells with 8 radars, and
    the sandwich's score function (None without ``sandwich``): each encounter's tuples cross
    ``cells_per_encounter`` cells of a row (one tuple index in each), 8,640 encounters. What the
    estimators' stage 1 makes; here random, only to time stage 2. ``split``: each set with the shift
    map of a range and an azimuth constant (the split stage 2, ``nonparametric.constant_terms``) of
    radars at random sites of the grid, on a flat plane (a range bias of 1 m moves the shift 1 m away
    from the site, an azimuth bias of 1 deg by range x pi / 180 clockwise)."""
    import numpy as np

    from pipeline.estimators.cell_sets import accumulate_cell, tuple_scores
    from pipeline.estimators.field_solve import CellSet, unknown_positions

    rng = np.random.default_rng(seed)
    sites = rng.uniform(0, 10_000.0 * n_cells_side, (n_radars, 2))
    radar = np.tile(np.arange(n_radars), tuples)
    tid = np.repeat(np.arange(tuples), n_radars)
    sets, rows = [], []
    for col in range(n_cells_side):
        for row in range(n_cells_side):
            z = rng.normal(0, 50, (radar.size, 2))
            L = rng.normal(0, 1, (radar.size, 2, 2))
            W = np.einsum("nij,nkj->nik", L, L) / 900 + np.eye(2) / 2500
            A, b, c, dof = accumulate_cell(z, W, radar, tid, n_radars)
            shift_map = None
            if split:
                d = 10_000.0 * (np.array([col, row]) + 0.5) - sites
                rho = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1.0)
                away = d / rho[:, None]
                clockwise = np.stack([away[:, 1], -away[:, 0]], axis=1) * (rho * np.pi / 180)[:, None]
                shift_map = np.stack([away, clockwise], axis=2)  # (radars, 2, terms: range, azimuth)
            sets.append(CellSet(f"{col}_{row}", col, row, tuple(range(n_radars)), A, b, c, (tuples,) * n_radars, dof,
                                shift_map))
            if sandwich:
                encounter = (row * (n_cells_side // cells_per_encounter) + col // cells_per_encounter) * tuples + tid
                rows.append((z, W, np.full(radar.size, col), np.full(radar.size, row), radar,
                             (col * n_cells_side + row) * tuples + tid, encounter))
    scores = None
    if sandwich:
        z, W, cols, rws, rad, tuple_id, encounter = (np.concatenate(x) for x in zip(*rows))

        def scores(shift, index):
            return tuple_scores(z, W, unknown_positions(index, cols, rws, rad), tuple_id, shift, encounter,
                                int(encounter.max()) + 1)

    return sets, scores


def run_benchmark(config: Config, scenario_name: str, scale: float, hours, variant: str, workdir, out,
                  parametric_only: bool = False, references: bool = True) -> list[Measure]:
    """Simulate a scenario at ``scale`` and time every pipeline step on it (in ``workdir``, or a temporary
    folder; a day already simulated there with the same scenario and seed is reused); ``parametric_only``:
    of the estimates, only the parametric one and its reference; ``references``: False leaves the plain
    reference fit out (it takes about 8x the estimate)."""
    base = scenario_by_name(scenario_name, hours)
    scenario = dataclasses.replace(base, n_flights=max(2, int(round(base.n_flights * scale))))
    work = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="radar-bias-bench-"))
    for left in ("warehouse", "floor"):  # a previous run's: every step is measured from the raw logs
        if (work / left).exists():
            out.print(f"removing {work / left} (a previous benchmark run's)")
            shutil.rmtree(work / left)
    config = config.override(warehouse__path=str(work / "warehouse"))
    bench = _Run(config, work, not parametric_only, references)
    # a scale above 1 is more days (each a day of scale / days times the flights): an
    # archive grows by days, and each day's simulation fits in memory
    n_days = max(1, int(scale)) if scenario.hours >= 24 else 1
    per_day = dataclasses.replace(scenario, n_flights=max(2, int(round(base.n_flights * scale / n_days))))
    logs, sites = bench.simulate(per_day, n_days)
    warehouse = bench.ingest_and_stages(logs, sites)
    parametric_version = bench.estimates(warehouse, variant)
    if not parametric_only:
        bench.correct_and_solve(warehouse, parametric_version)
    title = (f"benchmark: scenario {scenario.name}, {n_days} x {per_day.n_flights} flights, {n_days} x "
             f"{scenario.hours:g} h, {bench.n:,} plots")
    _print(bench.rows, title, work, out)
    return bench.rows


class _Run:
    """One benchmark run: its measures in order, and the steps that add them."""

    def __init__(self, config: Config, work: Path, all_estimators: bool = True, references: bool = True):
        self.config, self.work = config, work
        self.all_estimators, self.references = all_estimators, references
        self.rows: list[Measure] = []
        self.n = 0

    def record(self, stage: str, meter: TreeMeter, plots: int, note: str = "") -> None:
        self.rows.append(Measure(stage, meter.wall, meter.cpu, plots, meter.peak / 2**20, note))

    def detail(self, stage: str, seconds: float, plots: int, note: str = "") -> None:
        """A part of the step recorded next (its time only)."""
        self.rows.append(Measure(stage, seconds, float("nan"), plots, float("nan"), note))

    def simulate(self, per_day, n_days: int):
        """Simulate ``n_days`` days and write their raw logs; the simulation is freed before measuring on.
        A day whose folder already holds the same scenario and seed (``simulated.json``) is reused."""
        logs = []
        with TreeMeter() as m:
            for day in range(n_days):
                scenario, seed = dataclasses.replace(per_day, start=per_day.start + timedelta(days=day)), 1 + day
                folder = self.work / "sim" / f"day{day + 1}"
                marker, key = folder / "simulated.json", {"scenario": repr(scenario), "seed": seed}
                done = json.loads(marker.read_text()) if marker.exists() else {}
                if {k: done.get(k) for k in key} != key:
                    sim = simulate(scenario, seed=seed)
                    write_simulation(sim, folder, truth_tables=False)
                    done = {**key, "plots": sim.plots.height}
                    marker.write_text(json.dumps(done))
                    del sim  # what follows is measured without the simulation in memory
                    gc.collect()
                self.n += done["plots"]
                logs += sorted((folder / "logs").glob("*.csv.gz"))
        self.record(f"simulate {n_days} day(s) (not part of the pipeline)", m, self.n)
        return logs, folder / "sites.toml"

    def ingest_and_stages(self, logs, sites) -> Warehouse:
        """Ingest and the SQL stages, each beside its DuckDB floor."""
        import duckdb

        n, config = self.n, self.config
        with TreeMeter() as m:
            con = duckdb.connect()
            floor_dir = self.work / "floor"
            floor_dir.mkdir(exist_ok=True)
            for i, path in enumerate(logs):
                con.execute(f"COPY (SELECT * FROM read_csv('{path}', all_varchar = true)) TO '{floor_dir}/{i}.parquet' (FORMAT parquet)")
            con.close()
        self.record("floor: DuckDB read_csv -> Parquet", m, n)
        warehouse = Warehouse.from_config(config, create=True)
        with TreeMeter() as m:
            result = ingest(logs, load_sites(sites), warehouse, config)
        self.record("ingest", m, result.n_read, f"{result.n_accepted:,} accepted, {result.n_rejected:,} rejected")
        with TreeMeter() as m:
            warehouse.query("SELECT count(*), sum(range_m), sum(azimuth_deg), sum(east_m), sum(north_m) FROM plots")
        self.record("floor: DuckDB scan of the plots", m, n)
        with TreeMeter() as m:
            stats = run_stages(warehouse, config, force=True)
        for name, st in stats.items():
            self.detail(f"  sql {name}", st["seconds"], n, f"{st['rows']:,} rows")
        self.record("sql stages (all)", m, n)
        return warehouse

    def estimates(self, warehouse: Warehouse, variant: str) -> int:
        """The three estimators on one local cluster (its start timed apart); the parametric version."""
        config = self.config
        with TreeMeter() as m, dask_client(config) as client:
            client.wait_for_workers(config.dask.n_workers)
        self.record(f"dask: start local cluster ({config.dask.n_workers} workers)", m, 0)
        with dask_client(config) as client:
            client.wait_for_workers(config.dask.n_workers)
            with TreeMeter() as m:
                outcome = run_estimate(warehouse, config, "parametric", ("range", "azimuth"), variant, client=client)
            est = outcome.estimator
            n_enc = sum(r.n_plots_by_radar and sum(r.n_plots_by_radar.values()) for r in est.encounter_results_)
            self.detail(f"  fits ({est.evaluations_} passes, on Dask)", est.timings_["fits_s"], n_enc * est.evaluations_,
                        f"plots x passes ({est.rounds_} rounds; starts tried: {est.evaluations_ - est.rounds_ + 1} of "
                        f"{config.parametric.starts})")
            self.detail("  fusion", est.timings_["fusion_s"], n_enc)
            self.detail("  publish", outcome.timings["publish_s"], n_enc)
            self.record(f"estimate parametric {variant}", m, n_enc, f"version {outcome.version}")
            parametric_version = outcome.version
            if self.references:
                self.reference(warehouse, est, self.rows[-1])
            if not self.all_estimators:
                return parametric_version

            with TreeMeter() as m:
                outcome = run_estimate(warehouse, config, "nonparametric", client=client)
            est = outcome.estimator
            if est.fitted_heights_ is not None:
                where = ("in a map of its own (the pooled prior's two passes)" if est.height_pool is not None
                         else "in the tuples tasks")
                self.detail("  height pass (kept heights read, new ones kept)", est.timings_["heights_s"], n_enc,
                            f"{est.n_heights_fitted_:,} encounters fitted {where}, the others kept")
            self.detail("  stage 1: tuples (heights, smoothing, on Dask)", est.timings_["tuples_s"], n_enc,
                        f"{est.n_tuples_:,} tuples")
            self.detail("  stage 1: cell sets (on Dask)", est.timings_["cell_sets_s"], n_enc, f"{len(est.cell_rows_):,} cells")
            self.detail("  stage 2: lambda search + solve + sds", est.timings_["solve_s"], n_enc,
                        f"{2 * len(est.solution_.keys):,} unknowns, final solve {est.timings_['final_solve_s']:.2f} s; "
                        f"all {est.timings_['n_solves']} stage-2 solves {est.timings_['solves_s']:.2f} s")
            self.record("estimate nonparametric", m, n_enc, f"version {outcome.version}")
            if self.references:
                self.field_reference(warehouse, "nonparametric", est, self.rows[-1])

            with TreeMeter() as m:
                outcome = run_estimate(warehouse, config, "time-robust", client=client)
            est = outcome.estimator
            if est.fitted_heights_ is not None:
                self.detail("  height pass (on Dask)", est.timings_["heights_s"], n_enc,
                            f"{est.n_heights_fitted_:,} encounters fitted, the others kept")
            self.detail("  segment pairs (on Dask)", est.timings_["pairs_s"], n_enc,
                        f"{est.n_pairs_:,} pairs")
            self.detail("  cross-track sets + along-track pass (on Dask)",
                        est.timings_["cell_sets_s"] + est.timings_.get("along_track_pass_s", 0.0), n_enc,
                        f"{len(est.cell_rows_):,} cells")
            self.detail("  stage 2: the last solve (lambda search, sds)", est.timings_["solve_s"], n_enc,
                        f"{2 * len(est.solution_.keys):,} unknowns; all {est.timings_['n_solves']} stage-2 solves "
                        f"{est.timings_['solves_s']:.2f} s")
            self.record("estimate time-robust", m, n_enc, f"version {outcome.version}")
            if self.references:
                self.field_reference(warehouse, "time-robust", est, self.rows[-1])
        return parametric_version

    def reference(self, warehouse: Warehouse, est, estimate: Measure) -> None:
        """The plain single-process joint Gauss-Newton (``reference_fit``) with as many passes as the
        estimate made, beside it: the ratio of their wall times and how far apart their biases are."""
        from threadpoolctl import threadpool_limits

        from pipeline.jobs.reference_fit import reference_fit

        # BLAS on one thread, as in the Dask workers (their nannies set it so): the reference's
        # small matrices only wait on a BLAS thread pool (its time swung 12-22 s from run to run)
        with TreeMeter() as m, threadpool_limits(limits=1, user_api="blas"):
            ref = reference_fit(warehouse, self.config, est.evaluations_, tuple(est.terms))
        index = [est.geometry_.radars.index(r) for r in ref.radars]
        with np.errstate(invalid="ignore"):
            apart = np.nanmax(np.abs(ref.bias - est.bias_[index]) / est.sd_[index])
        self.record(f"reference: plain joint Gauss-Newton, 1 process ({ref.passes} passes)", m, ref.n_plots,
                    f"its biases {apart:.2g} sd from the estimate's")
        estimate.note += f"; {m.wall / estimate.wall_s:.2f}x as fast as the reference"

    def field_reference(self, warehouse: Warehouse, algorithm: str, est, estimate: Measure) -> None:
        """The same field estimator plain, in this process with its numpy kernels (``field_reference``),
        beside the estimate: the ratio of their wall times and how far apart their fields are."""
        from pipeline.jobs.field_reference import field_apart, field_reference

        with TreeMeter() as m:
            ref = field_reference(warehouse, self.config, algorithm)
        apart = field_apart(ref.estimator, est)
        note = f"its field {apart['shift']:.2g} sd from the estimate's"
        if "time_bias" in apart:
            note += f", its time biases {apart['time_bias']:.2g} sd"
        if apart["cells_only_one"]:
            note += f"; {int(apart['cells_only_one'])} (radar, cell) published by one of them only"
        self.record(f"reference: plain {algorithm}, 1 process, numpy kernels (heights as kept)", m, estimate.plots, note)
        estimate.note += f"; {m.wall / estimate.wall_s:.2f}x as fast as the reference"

    def correct_and_solve(self, warehouse: Warehouse, version: int) -> None:
        """Correction of a version, and stage 2 alone on a network-sized synthetic system."""
        with TreeMeter() as m:
            _, stats = run_correct(warehouse, self.config, version)
        self.record("correct (parametric version)", m, stats["n_plots"], f"{stats['n_corrected']:,} corrected")
        from pipeline.estimators.field_solve import solve_field

        t0 = time.perf_counter()
        sets, scores = synthetic_system()  # what stage 1 would make: not timed with the solve
        built_s = time.perf_counter() - t0
        with TreeMeter() as m:
            sol = solve_field(sets, gauge="mean", reference=None, method="fixed", fallback=1e-2, n_probes=48, scores=scores)
        self.record("stage 2 alone: 600x600 km, 10 km cells, 8 radars", m, 0,
                    f"{2 * len(sol.keys):,} unknowns: factorise + solve {sol.solve_s:.2f} s, with the sds {m.wall:.2f} s "
                    f"(fixed lambda; {sol.sd_method}); its synthetic cells built before in {built_s:.2f} s")


def _print(rows: list[Measure], title: str, work: Path, out) -> None:
    """The table of measures (with the end-to-end sum) and the machine."""
    pipeline = [r for r in rows if r.stage in ("ingest", "sql stages (all)") or r.stage.startswith("estimate ")]
    rows.append(Measure(
        "end to end: ingest, SQL stages, three estimators, publish", sum(r.wall_s for r in pipeline),
        sum(r.cpu_s for r in pipeline), rows[0].plots, max(r.peak_rss_mib for r in pipeline),
        "peak RSS: the largest of these steps",
    ))
    table = Table("stage", "wall s", "CPU s", "plots", "plots/s", "peak RSS MiB", "note", title=title, title_justify="left")
    for r in rows:
        table.add_row(
            r.stage, f"{r.wall_s:.2f}", "" if r.cpu_s != r.cpu_s else f"{r.cpu_s:.2f}", f"{r.plots:,}",
            f"{r.plots_per_s:,.0f}" if r.plots else "", "" if r.peak_rss_mib != r.peak_rss_mib else f"{r.peak_rss_mib:,.0f}", r.note,
        )
    out.print(table)
    out.print(
        f"machine: {platform.machine()}, {psutil.cpu_count()} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB, "
        f"Python {platform.python_version()}; files in {work}"
    )
