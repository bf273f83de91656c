"""The nightly batch: one new day a night, nothing new, kill -9 anywhere, the lock, a separate cluster."""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import re
import shutil
import subprocess
import sys
from datetime import datetime, timezone

import numpy as np
import pytest
from distributed import Client

from pipeline.simulation.simulate import SCENARIOS, simulate
from pipeline.simulation.files import write_simulation
from pipeline.stages import STAGES
from pipeline.warehouse import Warehouse


# whole nightly runs on simulated days, several of them killed and resumed
pytestmark = pytest.mark.slow

@pytest.fixture(scope="module")
def days(tmp_path_factory):
    """Three simulated days of the same network, 25 minutes of traffic each (small: the module runs
    some 35 nightly commands, each paying the fixed cost of a cluster and a report)."""
    root = tmp_path_factory.mktemp("days")
    out = []
    for d in (1, 2, 3):
        scenario = dataclasses.replace(SCENARIOS["tiny"], hours=0.42, n_flights=40,
                                       start=datetime(2026, 3, d, 8, 0, tzinfo=timezone.utc))
        files = write_simulation(simulate(scenario, seed=d), root / f"day{d}")
        out.append(files)
    return out


def nightly(archive, sites, warehouse, *extra, kill_at=None, timeout=240):
    env = {**os.environ, "PYTHONPATH": os.getcwd()}
    if kill_at:
        env["RADAR_BIAS_KILL_AT"] = kill_at
    cmd = [sys.executable, "-m", "pipeline.cli", "nightly", "--archive", str(archive), "--radars", str(sites),
           "--warehouse", str(warehouse), "--algorithms", "parametric", *extra]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)


def counts(warehouse_path):
    wh = Warehouse.open(warehouse_path)
    con = wh.connect()
    try:
        n, distinct = con.execute("SELECT count(*), count(DISTINCT plot_id) FROM plots").fetchone()
        accepted = con.execute("SELECT coalesce(sum(n_accepted), 0) FROM manifest").fetchone()[0]
        versions = [r[0] for r in con.execute("SELECT version FROM versions ORDER BY version").fetchall()]
        rows = con.execute("SELECT count(DISTINCT version) FROM radar_bias").fetchone()[0]
    finally:
        con.close()
    assert n == distinct == accepted  # no plot duplicated or lost
    assert rows == len(versions)  # every listed version readable, nothing half-published visible
    return n, versions


def test_three_nights_then_nothing_new(days, tmp_path):
    archive, wh = tmp_path / "archive", tmp_path / "wh"
    archive.mkdir()
    seen = 0
    for k, files in enumerate(days, start=1):
        shutil.copytree(files["logs"], archive / f"day{k}")
        result = nightly(archive, files["sites"], wh)
        assert result.returncode == 0, result.stdout + result.stderr
        n, versions = counts(wh)
        day_plots = sum(json.loads(f["truth"].read_text())["n_plots"] for f in days[k - 1 : k])
        assert n - seen == day_plots  # exactly the new day's plots
        seen = n
        assert versions == list(range(1, k + 1))
    again = nightly(archive, days[0]["sites"], wh)
    assert again.returncode == 2 and "nothing new" in again.stdout
    assert counts(wh) == (seen, [1, 2, 3])
    records = [json.loads(line) for line in (wh / "nightly.jsonl").read_text().splitlines()]
    assert [r["status"] for r in records] == ["done", "done", "done", "nothing new"]
    assert len(records[1]["found"]) == 3 and records[1]["versions"] == {"parametric": 2}
    dry = nightly(archive, days[0]["sites"], wh, "--dry-run")
    assert dry.returncode == 0 and "nothing to do" in dry.stdout
    # a report of each version published, each compared with the one before, all in the index
    for version, record in zip((1, 2, 3), records):
        folder = wh / "bias" / "radar_bias" / f"version={version}"
        assert record["reports"] == [str(folder / "report.html")] and (folder / "report.html").exists()
        report = json.loads((folder / "report.json").read_text())
        comparison = report["sections"]["comparison"]
        assert comparison.get("previous_version") == (version - 1 if version > 1 else None)
    index = (wh / "reports" / "index.html").read_text()
    links = [int(v) for v in re.findall(r'href="../bias/radar_bias/version=(\d+)/report.html"', index)]
    assert links == [3, 2, 1]


STAGE_NAMES = [stage.name for stage in STAGES]


# every kill point of a nightly run, in the order a run reaches them
KILL_POINTS = ["ingest-after-batch", "ingest-before-commit", "nightly-after-ingest",
               *[f"stage-{stage}-before-swap" for stage in STAGE_NAMES], "estimate-before-publish",
               "publish-before-catalog"]


def test_killed_at_each_point_in_turn_leaves_nothing_partial_then_the_next_run_completes(days, tmp_path):
    """kill -9 at every kill point (ingest, each SQL stage's swap, estimate, publish), one after the
    other on the same warehouse, each run starting from what the kill before it left: after each
    kill no plot is duplicated or lost, the stage tables readers see are whole and nothing is
    published; the run after the last kill completes with every plot and one version."""
    archive, wh = tmp_path / "archive", tmp_path / "wh"
    shutil.copytree(days[0]["logs"], archive / "day1")
    n_plots = json.loads(days[0]["truth"].read_text())["n_plots"]
    for point in KILL_POINTS:
        killed = nightly(archive, days[0]["sites"], wh, "--no-report", kill_at=point)
        assert killed.returncode == -9, (point, killed.stdout + killed.stderr)
        if (wh / "manifest.parquet").exists():
            n, versions = counts(wh)
            assert versions == [], point
            if point.startswith("stage-") or point in ("nightly-after-ingest", "estimate-before-publish"):
                assert n == n_plots, point  # the ingest was committed before this point
    resumed = nightly(archive, days[0]["sites"], wh, "--no-report")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    n, versions = counts(wh)
    # the version killed between its folder rename and the catalog append left an orphan folder
    # (README, "Known limits"): the version published next takes the next number
    assert n == n_plots and versions == [2]


def test_a_second_run_exits_at_once_while_the_first_holds_the_lock(days, tmp_path):
    archive, wh = tmp_path / "archive", tmp_path / "wh"
    shutil.copytree(days[0]["logs"], archive / "day1")
    wh.mkdir()
    with open(wh / ".nightly.lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        fh.write("nightly run (pid 1, since earlier)\n")
        fh.flush()
        result = nightly(archive, days[0]["sites"], wh, timeout=60)
    assert result.returncode == 3 and "another nightly run is in progress" in result.stdout + result.stderr
    assert not (wh / "manifest.parquet").exists()


def test_separate_scheduler_gives_the_same_tables(days, tmp_path):
    from conftest import free_port

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                  "--port", str(port), "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                 "--no-dashboard", "--local-directory", str(tmp_path)],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for _ in range(2)]
    try:
        tables, plots, stages = {}, {}, {}
        for name, extra in (("local", ()), ("remote", ("--scheduler", address))):
            archive, wh = tmp_path / name / "archive", tmp_path / name / "wh"
            shutil.copytree(days[0]["logs"], archive / "day1")
            result = nightly(archive, days[0]["sites"], wh, "--no-report", *extra)  # the tables, not the report
            assert result.returncode == 0, result.stdout + result.stderr
            con = Warehouse.open(wh).connect()
            tables[name] = con.execute(
                "SELECT range_bias_m, azimuth_bias_deg, range_bias_sd_m, azimuth_bias_sd_deg FROM radar_bias ORDER BY radar"
            ).fetchall()
            plots[name] = con.sql("SELECT * FROM plots ORDER BY plot_id").pl()
            stages[name] = {s.name: (lambda f: f.sort(f.columns))(con.sql(f"SELECT * FROM {s.name}").pl()) for s in STAGES}
            con.close()
        np.testing.assert_allclose(np.array(tables["remote"]), np.array(tables["local"]), rtol=0, atol=1e-9)
        # the files were converted on the workers (one task each), into the same plots
        with Client(address, timeout="20s") as client:
            prefixes = client.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
        assert "convert_on_worker" in prefixes  # (Dask drops the leading underscore)
        assert plots["remote"].height == plots["local"].height > 0
        assert plots["remote"].equals(plots["local"])
        # and the SQL stages were built per day on the workers, into the same tables
        assert {"day_task", "whole_task", "gather_part"} <= set(prefixes)
        for name, local in stages["local"].items():
            assert stages["remote"][name].equals(local), name
        assert stages["local"]["encounter_plots"].height > 0
    finally:
        for p in [*workers, scheduler]:
            p.terminate()
        for p in [*workers, scheduler]:
            p.wait(timeout=30)
