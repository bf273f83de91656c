"""Adding an estimator: a toy one registered in a few lines runs through ``estimate``, ``sql``,
``correct`` and ``report`` (the real command line, in process) without any other module knowing it."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from click.testing import CliRunner

from pipeline.cli import main
from pipeline.estimators import ESTIMATORS, Estimator, register

GOLDEN_INPUT = Path(__file__).parents[1] / "fixtures" / "golden" / "input"


class ZeroBias(Estimator):
    """Every radar unbiased: the smallest estimator there is."""

    name = "zero-bias"
    corrects_by = "constants"

    @classmethod
    def from_config(cls, config):
        return cls()

    def _fit(self, source):
        self.radars_ = source.geometry.radars
        self.used_encounters_ = source.query("SELECT DISTINCT encounter_id FROM encounters ORDER BY 1")["encounter_id"].to_list()
        self.n_encounters_ = len(self.used_encounters_)
        self.warnings_, self.gauge_, self.residual_sd_, self.timings_ = [], "none: nothing is estimated", None, {}

    def _radar_bias(self, counts):
        zero = {c: 0.0 for c in ("range_bias_m", "range_bias_sd_m", "azimuth_bias_deg", "azimuth_bias_sd_deg")}
        rows = pl.DataFrame([{"version": 0, "algorithm": self.name, "radar": r, **zero} for r in self.radars_])
        return rows.join(counts, on="radar", how="left").with_columns(
            *[pl.lit(None, pl.Float64).alias(c) for c in ("range_gain_ppm", "range_gain_sd_ppm", "time_bias_s", "time_bias_sd_s")])

    def _bias_field(self):
        return pl.DataFrame()


@pytest.fixture
def toy_registered():
    register(ZeroBias)
    yield
    del ESTIMATORS["zero-bias"]


def run(*args):
    result = CliRunner().invoke(main, list(map(str, args)), catch_exceptions=False)
    assert result.exit_code == 0, result.output
    return result.output


def test_a_registered_estimator_runs_through_every_command(toy_registered, tmp_path):
    wh = tmp_path / "wh"
    run("ingest", GOLDEN_INPUT / "plots.parquet", "--radars", GOLDEN_INPUT / "sites.toml", "--warehouse", wh)
    assert "published version 1 (zero-bias)" in run("estimate", "--algorithm", "zero-bias", "--warehouse", wh)
    rows = json.loads(run("sql", "SELECT radar, range_bias_m, n_plots FROM radar_bias_latest WHERE algorithm = 'zero-bias' "
                          "ORDER BY radar", "--format", "json", "--warehouse", wh))
    assert [r["radar"] for r in rows] == ["BERZ", "KOLT", "SYSE"]
    assert all(r["range_bias_m"] == 0.0 and r["n_plots"] > 0 for r in rows)
    run("correct", "--version", 1, "--warehouse", wh)
    moved = json.loads(run("sql", "SELECT count(*) AS n, max(abs(c.east_m - p.east_m)) AS east, max(abs(c.north_m - p.north_m)) "
                           "AS north, bool_and(c.corrected) AS all_corrected FROM corrected_plots c JOIN plots p USING (plot_id)",
                           "--format", "json", "--warehouse", wh))[0]
    # a zero correction re-places each plot from its own range and azimuth: the same point to rounding
    assert moved["n"] > 3000 and moved["all_corrected"] and moved["east"] < 1e-6 and moved["north"] < 1e-6
    run("report", "--version", 1, "--out", tmp_path / "report", "--warehouse", wh)
    figures = json.loads((tmp_path / "report" / "report.json").read_text())
    assert figures["version"]["algorithm"] == "zero-bias"
    assert figures["consistency_rms_before_m"] == pytest.approx(figures["consistency_rms_after_m"], rel=1e-9)


def test_an_unregistered_algorithm_is_refused_with_the_choices(tmp_path):
    result = CliRunner().invoke(main, ["estimate", "--algorithm", "zero-bias", "--warehouse", str(tmp_path)])
    assert result.exit_code == 2
    assert "parametric" in result.output and "time-robust" in result.output
