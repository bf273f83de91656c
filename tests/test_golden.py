"""The golden run: the whole pipeline on a small pinned network, compared row for row.

``tests/fixtures/golden/input/`` holds a small simulated network as a user would hand it
over: the plots of 3 radars over 30 minutes as one Parquet file (README, "Input") and
the sites TOML. ``expected/`` holds, as Parquet, every table the pipeline made from it:
the SQL stage tables, the estimators' own stage tables, the bias tables of four published
versions (parametric nonlinear with all four terms, parametric linearized, nonparametric,
time-robust), the catalog rows and the corrected plots of two versions.

The comparison is exact (every value, every bit): the same code on the same input gives
the same tables, so a refactoring that claims to change no behaviour is held to it. A
change that is meant to move the numbers regenerates the expected tables, on purpose:

    python -m pytest tests/test_golden.py --regenerate-golden

(delete ``input/`` as well to simulate the input anew).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import polars as pl
import pytest
from polars.testing import assert_frame_equal

from pipeline.run import run_correct, run_estimate, run_ingest
from pipeline.warehouse import Warehouse

GOLDEN = Path(__file__).parent / "fixtures" / "golden"
INPUT, EXPECTED = GOLDEN / "input", GOLDEN / "expected"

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
    assert_frame_equal(actual, expected, check_exact=True, check_dtypes=True)


def test_every_run_published_a_version(golden_run):
    versions = golden_run["versions"]
    assert versions["version"].to_list() == [1, 2, 3, 4]
    assert versions["algorithm"].to_list() == [r[0] for r in RUNS]
    corrected = golden_run["corrected_plots"]
    assert sorted(corrected["version"].unique().to_list()) == list(CORRECTED_VERSIONS)
