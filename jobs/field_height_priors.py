"""What the field estimators' height pass costs and gains, one of its settings changed at a time.

    python jobs/field_height_priors.py --scenario position-b [--seed N] [--variants a,b]
        [--algorithms nonparametric,time-robust] [--workdir DIR]

One simulation, one warehouse; each variant is one field estimate on it (its own height pass:
the kept heights are keyed by the fit settings), its relative-shift error against the truth
(as `jobs/field_accuracy.py`), and what the pass fitted: the RMS and 5/50/95th percentiles of
the encounters' height offsets and their median sd (site sigmas), from `encounter_heights`.
The variants (`VARIANTS`): the default (the pooled height prior, `heights.pooled_prior`),
`first-pass` (the pooled prior off: the plots at the first pass's heights), no height unknowns,
and, all with the pooled prior off, other constants left free beside
the heights (`encounter_heights.FIELD_HEIGHT_TERMS`), the offset alone, tighter priors on the
offset and slope, and the day's weather table (the simulator's `weather.csv`) as their prior
mean; a scenario without weather has the standard atmosphere, so there the weather variants
run with the prior centred on 0. `pooled-150`: the first pass's own offsets pooled over the
area (`pooled_weather`, the encounter's own among them) as the prior mean, sd 150 m: a weather
prior made from the data, the measurement the built pooled prior came from. The figures and
what they say: README, "The field estimators' height pass under misfit".
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl
from rich.console import Console
from rich.table import Table

from pipeline.config import load_config
from pipeline.estimators import encounter_heights
from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
from pipeline.run import run_estimate, simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS
from pipeline.warehouse.cluster import WarehouseParts, dask_client

ALL_FREE = encounter_heights.FIELD_HEIGHT_TERMS
MET = "the day's weather"  # stands for the simulation's weather.csv
POOLED = "the default pass's offsets"  # stands for them pooled over the area as a weather table (pooled_weather)
OFF = {"heights__pooled_prior": False}  # the first pass's heights (the variants measured before it was built)
# name: (config overrides, constants left free beside the heights; None: the default)
VARIANTS = {
    "default": ({}, None),
    "first-pass": (OFF, None),
    "pooled-altitude-1.5": ({"heights__pooled_altitude_km": 1.5}, None),
    "pooled-altitude-3": ({"heights__pooled_altitude_km": 3.0}, None),
    "pooled-sd-100": ({"heights__pooled_offset_m": 100.0}, None),
    "pooled-sd-250": ({"heights__pooled_offset_m": 250.0}, None),
    "no-heights": ({"heights__terms": ""}, None),
    "no-gain": (OFF, ("range", "azimuth", "time")),
    "no-time": (OFF, ("range", "gain", "azimuth")),
    "range-azimuth": (OFF, ("range", "azimuth")),
    "offset-only": ({**OFF, "heights__terms": "offset"}, None),
    "offset-300": ({**OFF, "heights__prior_offset_m": 300.0}, None),
    "offset-150": ({**OFF, "heights__prior_offset_m": 150.0}, None),
    "offset-300-slope-20": ({**OFF, "heights__prior_offset_m": 300.0, "heights__prior_slope_m_per_km": 20.0}, None),
    "offset-50-slope-20": ({**OFF, "heights__prior_offset_m": 50.0, "heights__prior_slope_m_per_km": 20.0}, None),
    "weather-150": ({**OFF, "heights__prior_offset_m": 150.0, "heights__met_file": MET}, None),
    "weather-50": ({**OFF, "heights__prior_offset_m": 50.0, "heights__met_file": MET}, None),
    "pooled-150": ({**OFF, "heights__prior_offset_m": 150.0, "heights__met_file": POOLED}, None),
}


def pooled_weather(warehouse, config, client, path: Path) -> Path:
    """The default height pass's offsets (fitted first if not kept) pooled over the area: written
    as a weather table (one row per encounter at its mean time and position, the QNH that makes
    its offset in a standard-temperature atmosphere, about 8.3 m per hPa; clipped to 901-1099 hPa),
    so that the weather prior's Gaussian weighting (``heights.met_length_km``, ``met_hours``)
    makes each encounter's prior mean from its neighbours' offsets (its own among them)."""
    settings = encounter_heights.field_height_settings(config)
    key = encounter_heights.settings_key(settings, WarehouseParts(warehouse, config).geometry)
    kept = lambda: WarehouseParts(warehouse, config).query(  # noqa: E731
        "SELECT * FROM encounter_heights").filter(pl.col("settings_key") == key)
    if kept().is_empty():
        run_estimate(warehouse, config, "nonparametric", client=client)
    source = WarehouseParts(warehouse, config)
    rows = kept().select("encounter_id", pl.col("values").list.first().alias("offset_m")).join(
        source.query(encounter_heights.ENCOUNTER_SPANS_SQL), on="encounter_id")
    pl.DataFrame({"time": rows["mean_time_s"], "lat_deg": rows["mean_lat_deg"], "lon_deg": rows["mean_lon_deg"],
                  "qnh_hpa": np.clip(1013.25 + rows["offset_m"].to_numpy() / 8.3, 901.0, 1099.0),
                  "temperature_deviation_k": np.zeros(rows.height)}).write_csv(path)
    return path


def fitted_offsets(estimator) -> str:
    """The offsets the estimate placed its plots at (``fitted_heights_``: the pooled prior's second
    pass when it is on): RMS, percentiles, median sd."""
    heights = estimator.fitted_heights_
    if not heights:
        return ""
    off = np.array([f.values[0] for f in heights.values()])
    sd = np.array([np.sqrt(f.cov[0, 0]) for f in heights.values()])
    p = np.percentile(off, [5, 50, 95])
    return f"RMS {np.sqrt(np.mean(off**2)):.0f} m; {p[0]:.0f} / {p[1]:.0f} / {p[2]:.0f} m; sd {np.median(sd):.0f} m"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="position-b")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--variants", default="default,first-pass,no-heights,offset-150,weather-150",
                        help=f"comma-separated, from {', '.join(VARIANTS)}")
    parser.add_argument("--algorithms", default="nonparametric", help="comma-separated: nonparametric, time-robust")
    parser.add_argument("--workdir", default=None)
    args = parser.parse_args()
    variants, algorithms = args.variants.split(","), args.algorithms.split(",")
    if unknown := [v for v in variants if v not in VARIANTS]:
        parser.error(f"unknown variant {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    if not set(algorithms) <= {"nonparametric", "time-robust"}:
        parser.error("--algorithms: choose from nonparametric, time-robust")
    if args.scenario not in SCENARIOS:
        parser.error(f"unknown scenario {args.scenario}; choose from {', '.join(SCENARIOS)}")
    work = Path(args.workdir or tempfile.mkdtemp(prefix="radar-bias-heights-"))
    console = Console(width=160)
    config = load_config()
    table = Table("scenario", "seed", "variant", "field", "relative-shift error", "fitted offsets", "seconds",
                  title="field height pass variants", title_justify="left")
    with dask_client(config) as client:
        net = simulate_and_ingest(SCENARIOS[args.scenario], args.seed, work / args.scenario, config)
        radars = {r.site.id: r for r in net.sim.scenario.radars}
        source = WarehouseParts(net.warehouse, net.config)
        heights = source.query(CELL_HEIGHTS_SQL)
        met = net.files.get("weather")  # None: a scenario without weather (the standard atmosphere)
        for variant in variants:
            overrides, free = VARIANTS[variant]
            # without a weather file the scenario's atmosphere is the standard one: the prior stays centred on 0
            overrides = {k: str(met) if v == MET else v for k, v in overrides.items() if v != MET or met is not None}
            # the constants left free are a module constant (not configuration): set for this variant
            # (the pooled variant's, all free, are also the default pass's it pools)
            encounter_heights.FIELD_HEIGHT_TERMS = free or ALL_FREE
            if POOLED in overrides.values():
                pooled = pooled_weather(net.warehouse, net.config, client, work / args.scenario / "pooled_weather.csv")
                overrides = {k: str(pooled) if v == POOLED else v for k, v in overrides.items()}
            cfg = net.config.override(**overrides)
            for algorithm in algorithms:
                t0 = time.perf_counter()
                outcome = run_estimate(net.warehouse, cfg, algorithm, client=client)
                seconds = time.perf_counter() - t0
                truth = field_truth(outcome.bias_field, radars, source.frame, source.cell_size_m, heights)
                err = relative_shift_error(outcome.bias_field, truth[:, 0], truth[:, 1])
                offsets = fitted_offsets(outcome.estimator)
                line = (f"{100 * err['ratio']:.2f} % ({err['rms_error_m']:.1f} m of {err['rms_true_m']:.0f} m, "
                        f"{err['n_cells']} cells)")
                console.print(f"{args.scenario} seed {args.seed} {variant} {algorithm}: {line}; offsets {offsets}")
                table.add_row(args.scenario, str(args.seed), variant, algorithm, line, offsets, f"{seconds:.0f}")
    encounter_heights.FIELD_HEIGHT_TERMS = ALL_FREE
    console.print(table)
    console.print(f"files in {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
