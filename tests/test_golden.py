"""The golden run: the whole pipeline on a small pinned network, compared row for row.

``tests/fixtures/golden/input/`` holds a small simulated network as a user would hand it
over: the plots of 3 radars over 30 minutes as one Parquet file (README, "Input") and
the sites TOML. ``expected/`` holds, as Parquet, every table the pipeline made from it:
the SQL stage tables, the estimators' own stage tables, the bias tables of four published
versions (parametric nonlinear with all four terms, parametric linearized, nonparametric,
time-robust), the catalog rows and the corrected plots of two versions.

The comparison (``table_gap``): the same rows and columns, every non-float value equal, every
float within 1e-9 of its column's largest magnitude. Not every bit: numpy picks its SIMD kernels
of sin, cos, exp and sums by the CPU's features (AVX-512 or not), so the same code on the same
input moves the last bits from one machine to the next (seen: 1.7e-10 relative in
encounter_plots on an AMD EPYC without AVX-512 against tables pinned on another machine); on
one machine a refactoring that claims to change no behaviour still gives the same bits
(``python jobs/golden_close.py`` prints how far each table is). A change that is meant to move
the numbers regenerates the expected tables, on purpose:

    python -m pytest tests/test_golden.py --regenerate-golden

(delete ``input/`` as well to simulate the input anew).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipeline.run import run_correct, run_estimate, run_ingest
from pipeline.warehouse import Warehouse

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
INPUT, EXPECTED = GOLDEN / "input", GOLDEN / "expected"
RTOL = 1e-9  # a float's largest relative difference from the pinned one (module docstring)

# (algorithm, terms, variant) of the published versions, in publishing order: versions 1..4
RUNS = (
    ("parametric", ("range", "gain", "azimuth", "time"), "nonlinear"),
    ("parametric", ("range", "azimuth"), "linearized"),
    ("nonparametric", ("range", "azimuth"), "nonlinear"),
    ("time-robust", ("range", "azimuth"), "nonlinear"),
)
CORRECTED_VERSIONS = (1, 3)

# what each compared table is read as (ORDER BY ALL: every column, so the order is total)
TABLES = {
    name: f"SELECT * FROM {name} ORDER BY ALL"
    for name in ("tracks", "grid", "encounters", "encounter_plots", "epochs", "segments", "segment_plots",
                 "tuples", "segment_pairs", "radar_bias", "bias_field", "height_offsets", "corrected_plots")
}
# list columns sort poorly; their cells are keyed
TABLES["cell_sets"] = "SELECT * FROM cell_sets ORDER BY cell"
TABLES["cross_track_sets"] = "SELECT * FROM cross_track_sets ORDER BY cell"
# what a version records of its computation (not when it ran, where, or under which code version)
TABLES["versions"] = (
    "SELECT * EXCLUDE (created_at, config_sha256, config_json, code_version) FROM versions ORDER BY version"
)


def simulate_input() -> None:
    """The pinned input: the 'time' scenario (time biases +1.5 / -2 s) with range gains, 30 minutes."""
    from pipeline.simulation.simulate import SCENARIOS, simulate
    from pipeline.simulation.files import raw_log
    from pipeline.sites import sites_to_toml

    base = SCENARIOS["time"]
    radars = tuple(dataclasses.replace(r, range_gain_ppm=g) for r, g in zip(base.radars, (400.0, -250.0, 150.0)))
    scenario = dataclasses.replace(base, name="golden", radars=radars, hours=0.5, n_flights=30)
    sim = simulate(scenario, 11)
    INPUT.mkdir(parents=True, exist_ok=True)
    raw_log(sim.plots).write_parquet(INPUT / "plots.parquet")
    (INPUT / "sites.toml").write_text(sites_to_toml([r.site for r in scenario.radars]))


def golden_tables(workdir: Path, config, client) -> dict[str, pl.DataFrame]:
    """Run the pipeline on the pinned input: ingest (with the stages), four estimates, two corrections."""
    cfg = config.override(warehouse__path=str(workdir / "warehouse"))
    warehouse = Warehouse.from_config(cfg, create=True)
    run_ingest([INPUT / "plots.parquet"], INPUT / "sites.toml", warehouse, cfg)
    for algorithm, terms, variant in RUNS:
        run_estimate(warehouse, cfg, algorithm, terms, variant, client=client)
    for version in CORRECTED_VERSIONS:
        run_correct(warehouse, cfg, version)
    con = warehouse.connect()
    try:
        return {name: con.sql(query).pl() for name, query in TABLES.items()}
    finally:
        con.close()


@pytest.fixture(scope="module")
def golden_run(request, tmp_path_factory, config, dask_client):
    if request.config.getoption("--regenerate-golden"):
        if not (INPUT / "plots.parquet").exists():
            simulate_input()
        tables = golden_tables(tmp_path_factory.mktemp("golden"), config, dask_client)
        EXPECTED.mkdir(parents=True, exist_ok=True)
        for name, frame in tables.items():
            frame.write_parquet(EXPECTED / f"{name}.parquet")
        return tables
    return golden_tables(tmp_path_factory.mktemp("golden"), config, dask_client)


def test_pinned_input_is_small_and_complete(golden_run):
    plots = pl.read_parquet(INPUT / "plots.parquet")
    assert 3_000 <= plots.height <= 10_000
    assert sorted(plots["radar"].unique()) == ["BERZ", "KOLT", "SYSE"]
    assert set(plots.columns) >= {"radar", "time", "range_m", "azimuth_deg", "altitude_ft"}


@pytest.mark.parametrize("name", list(TABLES))
def test_pipeline_reproduces_the_pinned_tables(name, golden_run):
    expected = pl.read_parquet(EXPECTED / f"{name}.parquet")
    actual = golden_run[name]
    assert actual.height == expected.height, f"{name}: {actual.height} rows, expected {expected.height}"
    assert actual.height > 0, f"{name} is empty: the golden network no longer exercises it"
    assert actual.schema == expected.schema, f"{name}: columns {actual.schema}, expected {expected.schema}"
    gap, where = table_gap(actual, expected)
    assert gap <= RTOL, f"{name}: {where} is {gap:.2e} relative from the pinned table (at most {RTOL:g})"


def table_gap(actual: pl.DataFrame, expected: pl.DataFrame) -> tuple[float, str]:
    """The largest relative difference over the float columns (inf: rows, columns or other values differ)
    and the column where it is."""
    if actual.columns != expected.columns or actual.height != expected.height:
        return float("inf"), "shape"
    worst, where = 0.0, ""
    for name in actual.columns:
        a, e = actual[name], expected[name]
        if a.dtype == pl.String and a.str.starts_with("{").any():  # JSON of numbers (residual_rms_by_radar)
            a, e = (pl.Series([v for text in col for v in _json_values(text)], dtype=pl.Float64) for col in (a, e))
        while isinstance(a.dtype, pl.List):  # lists of floats (cell_sets.a, ...): their elements in turn
            if not a.list.len().equals(e.list.len()):
                return float("inf"), name
            a, e = a.explode(), e.explode()
        if a.dtype.is_float():
            x, y = a.to_numpy().astype(float), e.to_numpy().astype(float)
            if not np.array_equal(np.isnan(x), np.isnan(y)):
                return float("inf"), name
            ok = ~np.isnan(x)
            scale = np.max(np.abs(y[ok])) if ok.any() else 0.0
            gap = float(np.max(np.abs(x[ok] - y[ok])) / scale) if scale > 0 else float(np.any(x[ok] != y[ok]))
            if gap > worst:
                worst, where = gap, name
        elif not a.equals(e):
            return float("inf"), name
    return worst, where


def _json_values(text: str | None) -> list[float]:
    def numbers(value):
        if isinstance(value, dict):
            return [x for _, v in sorted(value.items()) for x in numbers(v)]
        if isinstance(value, list):
            return [x for v in value for x in numbers(v)]
        return [float(value)] if isinstance(value, (int, float)) else []
    return numbers(json.loads(text)) if text else []


def test_table_gap_sees_a_float_moved_and_any_other_value_changed():
    pinned = pl.DataFrame({"cell": ["a", "b"], "shift_m": [120.0, -3.5], "n": [4, 7], "a": [[1.0, 2.0], [3.0, 4.0]]})
    assert table_gap(pinned, pinned) == (0.0, "")
    moved = pinned.with_columns(pl.Series("shift_m", [120.0 * (1 + 1e-8), -3.5]))
    assert table_gap(moved, pinned)[0] > RTOL and table_gap(moved, pinned)[1] == "shift_m"
    listed = pinned.with_columns(pl.Series("a", [[1.0, 2.0], [3.0, 4.0 + 1e-6]]))
    assert table_gap(listed, pinned)[1] == "a" and table_gap(listed, pinned)[0] > RTOL
    assert table_gap(pinned.with_columns(pl.Series("n", [4, 8])), pinned) == (float("inf"), "n")
    assert table_gap(pinned.head(1), pinned)[0] == float("inf")


def test_every_run_published_a_version(golden_run):
    versions = golden_run["versions"]
    assert versions["version"].to_list() == [1, 2, 3, 4]
    assert versions["algorithm"].to_list() == [r[0] for r in RUNS]
    corrected = golden_run["corrected_plots"]
    assert sorted(corrected["version"].unique().to_list()) == list(CORRECTED_VERSIONS)
