"""The command line, run as a user runs it: real files, real warehouse, one-line errors."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from pipeline.cli import main

COMMANDS = ["simulate", "ingest", "estimate", "sql", "correct", "report", "export", "nightly", "demo", "benchmark", "tables"]


@pytest.mark.parametrize("name", COMMANDS)
def test_every_command_has_help(name):
    result = CliRunner().invoke(main, [name, "--help"])
    assert result.exit_code == 0 and "Usage:" in result.output


def test_simulate_help_lists_every_scenario_from_the_one_list():
    from pipeline.simulation.simulate import SCENARIOS

    result = CliRunner().invoke(main, ["simulate", "--help"], terminal_width=200)
    listed = result.output.split("Scenarios:")[1].splitlines()
    names = [line.split()[0] for line in listed if line.startswith("  ") and not line.startswith("    ")]
    assert result.exit_code == 0 and names == list(SCENARIOS)


def test_simulate_is_reproducible(tmp_path):
    runner = CliRunner()
    for d in ("a", "b"):
        result = runner.invoke(main, ["simulate", "tiny", str(tmp_path / d), "--seed", "4"])
        assert result.exit_code == 0, result.output
    digest = lambda d: hashlib.sha256((tmp_path / d / "truth_plots.parquet").read_bytes()).hexdigest()  # noqa: E731
    assert digest("a") == digest("b")
    assert json.loads((tmp_path / "a" / "truth.json").read_text())["seed"] == 4


def test_ingest_estimate_sql_end_to_end(tmp_path):
    runner = CliRunner()
    sim, wh = tmp_path / "sim", tmp_path / "wh"
    assert runner.invoke(main, ["simulate", "tiny", str(sim), "--seed", "2"]).exit_code == 0
    result = runner.invoke(main, ["ingest", str(sim / "logs"), "--radars", str(sim / "sites.toml"), "--warehouse", str(wh)])
    assert result.exit_code == 0, result.output
    assert "total" in result.output and "stages:" in result.output
    again = runner.invoke(main, ["ingest", str(sim / "logs"), "--radars", str(sim / "sites.toml"), "--warehouse", str(wh)])
    assert again.output.count("already ingested") == 3
    bad = runner.invoke(main, ["estimate", "--algorithm", "parametric", "--time-blocks", "soon", "--warehouse", str(wh)])
    assert bad.exit_code == 2 and "cannot read the duration 'soon'" in bad.output
    result = runner.invoke(main, ["estimate", "--algorithm", "parametric", "--variant", "linearized", "--time-blocks", "30min",
                                  "--warehouse", str(wh)])
    assert result.exit_code == 0, result.output
    assert "published version 1" in result.output
    # the time blocks in SQL, every radar and term; the change alarm ran after the estimate (found none)
    result = runner.invoke(main, ["sql", "SELECT DISTINCT radar, term FROM radar_bias_blocks ORDER BY ALL", "--format", "csv",
                                  "--warehouse", str(wh)])
    assert result.output.splitlines() == ["radar,term"] + [f"{r},{t}" for r in ("BERZ", "KOLT", "SYSE")
                                                           for t in ("azimuth", "range")]
    assert (wh / "bias" / "bias_changes" / "version=1" / "part-0.parquet").exists()
    result = runner.invoke(main, ["sql", "SELECT radar, algorithm, version FROM radar_bias_latest ORDER BY radar",
                                  "--format", "csv", "--warehouse", str(wh)])
    assert result.output.splitlines() == ["radar,algorithm,version", "BERZ,parametric,1", "KOLT,parametric,1", "SYSE,parametric,1"]
    records = sorted(json.loads(p.read_text())["command"] for p in (wh / "runs").glob("*.json"))
    assert records == ["estimate", "ingest", "ingest"]  # every run records its configuration and outcome
    assert all("config" in json.loads(p.read_text()) for p in (wh / "runs").glob("*.json"))
    result = runner.invoke(main, ["sql", "SELECT count(*) AS n FROM plots", "--format", "json", "--warehouse", str(wh)])
    n_truth = json.loads((sim / "truth.json").read_text())["n_plots"]
    assert json.loads(result.output) == [{"n": n_truth}]


@pytest.mark.parametrize(
    "query",
    ["COPY plots TO 'x.csv'", "DROP VIEW plots", "CREATE TABLE t AS SELECT 1", "ATTACH 'x.db'", "SELECT 1; DELETE FROM t",
     "COPY (SELECT 1 AS version) TO 'bias/radar_bias/version=1/part-0.parquet' (FORMAT parquet)",
     "SET enable_external_access = true", "SELECT 1; DROP VIEW radar_bias", "INSTALL spatial", "PRAGMA version",
     "CREATE OR REPLACE VIEW versions AS SELECT 1"],
)
def test_sql_is_read_only(tmp_path, query):
    (tmp_path / "wh").mkdir()
    result = CliRunner().invoke(main, ["sql", query, "--warehouse", str(tmp_path / "wh")])
    assert result.exit_code == 1
    assert "read-only" in result.output and len(result.output.strip().splitlines()) == 1


def test_sql_cannot_read_outside_the_warehouse(tmp_path):
    (tmp_path / "wh").mkdir()
    result = CliRunner().invoke(main, ["sql", "SELECT * FROM read_csv('/etc/passwd')", "--warehouse", str(tmp_path / "wh")])
    assert result.exit_code == 1 and "Permission Error" in result.output


def test_errors_are_one_line(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["estimate", "--algorithm", "parametric", "--warehouse", str(tmp_path / "none")])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == [
        f"radar-bias: error: no warehouse at {tmp_path / 'none'}: run `radar-bias ingest ... --warehouse {tmp_path / 'none'}` first"
    ]
    result = runner.invoke(main, ["estimate", "--algorithm", "parametric", "--met", str(tmp_path / "met.csv"),
                                  "--warehouse", str(tmp_path / "none")])
    assert result.exit_code == 1 and result.output.strip().splitlines() == [
        f"radar-bias: error: weather table {tmp_path / 'met.csv'}: no such file (give a CSV or Parquet file; README, 'Weather prior')"]
    result = runner.invoke(main, ["simulate", "nowhere", str(tmp_path / "x")])
    assert result.exit_code == 1 and "unknown scenario 'nowhere'" in result.output
    result = runner.invoke(main, ["nightly", "--archive", str(tmp_path), "--radars", "x.toml", "--warehouse", str(tmp_path / "w")])
    assert result.exit_code == 1 and result.output.strip() == "radar-bias: error: sites file x.toml does not exist"


@pytest.mark.slow
def test_console_script_and_demo():
    """The README's first command: the installed console script runs the demo, estimates beside the truth."""
    result = subprocess.run([sys.executable, "-m", "pipeline.cli", "demo"], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    assert "estimate beside the truth" in result.stdout
    rows = [line.strip("│ ").split("│") for line in result.stdout.splitlines() if line.startswith("│")]
    constants = [row for row in rows if "_bias_" in row[1]]
    assert len(constants) == 8  # 4 radars, range and azimuth
    assert all(abs(float(row[-1])) < 4 for row in constants)  # every error within 4 reported sd
    fields = {row[0].strip(): float(row[-1].strip(" %")) for row in rows if "_bias_" not in row[1]}
    assert set(fields) == {"nonparametric", "time-robust", "parametric (piecewise constant)"}
    assert fields["nonparametric"] < 15.0 and fields["time-robust"] < 15.0  # relative-shift error, % of the truth
    # a report of each version published (parametric, nonparametric, time-robust), and their index
    reports = re.findall(r"report of version (\d+) \(([a-z-]+)\): (\S+)", result.stdout.replace("\n", " "))
    assert [(int(v), a) for v, a, _ in reports] == [(1, "parametric"), (2, "nonparametric"), (3, "time-robust")]
    assert all(Path(p).exists() and (Path(p).parent / "report.json").exists() for _, _, p in reports)
    index = Path(re.search(r"index of the reports: (\S+)", result.stdout).group(1)).read_text()
    assert index.count('href="../bias/radar_bias/version=') == 3


def test_user_mistakes_are_one_line_and_create_nothing(tmp_path):
    """The low rows of issue 20: each a one-line error (exit 1) and nothing left behind."""
    runner = CliRunner()
    empty = tmp_path / "empty"
    empty.mkdir()
    (tmp_path / "afile").write_text("x")
    (tmp_path / "truth.json").write_text("{")
    cases = {
        "holds no plots": ["estimate", "--algorithm", "parametric", "--warehouse", str(empty)],
        "is not a directory": ["sql", "SELECT 1", "--warehouse", str(tmp_path / "afile")],
        "does not exist": ["ingest", str(tmp_path), "--radars", str(tmp_path / "none.toml"), "--warehouse", str(tmp_path / "new")],
        "not JSON": ["report", "--version", "1", "--truth", str(tmp_path / "truth.json"), "--warehouse", str(tmp_path / "new")],
    }
    for expected, args in cases.items():
        result = runner.invoke(main, args)
        assert result.exit_code == 1 and expected in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1, result.output
    assert list(empty.iterdir()) == [] and not (tmp_path / "new").exists()
