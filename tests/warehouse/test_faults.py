"""Faults during a run: a Dask worker killed mid-estimate, a write that fails (a full disk),
and the same tables whatever the number of workers."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys

import numpy as np
import pytest

from pipeline.warehouse.cluster import WarehouseParts
from pipeline.estimators import make_estimator
from pipeline.warehouse import Warehouse


def _fit(network, client=None):
    est = make_estimator("parametric", network["config"]).fit(WarehouseParts(network["warehouse"], network["config"], client))
    return est


def test_a_dask_worker_killed_mid_estimate_changes_nothing(tiny_network, tmp_path, monkeypatch):
    """The first task to start kills its worker process (SIGKILL); the scheduler reruns the task
    on the other worker (the nanny restarts the dead one) and the estimate is the same."""
    from distributed import Client, LocalCluster

    marker = tmp_path / "killed"
    monkeypatch.setenv("RADAR_BIAS_KILL_AT", "dask-task")
    monkeypatch.setenv("RADAR_BIAS_KILL_ONCE", str(marker))
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    monkeypatch.delenv("RADAR_BIAS_KILL_AT")  # the workers have it; this process must not
    try:
        with Client(cluster) as client:
            pids_before = set(client.run(os.getpid).values())
            survived = _fit(tiny_network, client)
            pids_after = set(client.run(os.getpid).values())
    finally:
        cluster.close()
    assert marker.exists()  # a worker did die
    assert pids_before != pids_after  # and was replaced
    undisturbed = _fit(tiny_network)
    np.testing.assert_array_equal(survived.bias_, undisturbed.bias_)
    np.testing.assert_array_equal(survived.sd_, undisturbed.sd_)


def _limited(max_bytes: int):
    """preexec: writes beyond max_bytes fail with EFBIG, as on a full disk (SIGXFSZ ignored so the write returns an error)."""
    def apply():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (max_bytes, max_bytes))
    return apply


def _cli(*args, limit=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True, text=True, timeout=timeout,
                          preexec_fn=_limited(limit) if limit else None)


@pytest.mark.slow
def test_a_full_disk_during_ingest_and_publish_fails_clearly_and_publishes_nothing(tiny_network, tmp_path):
    logs, sites = tiny_network["files"]["logs"], tiny_network["files"]["sites"]
    wh = tmp_path / "wh"
    full = _cli("ingest", str(logs), "--radars", str(sites), "--warehouse", str(wh), limit=64_000)
    assert full.returncode == 1
    (message,) = full.stderr.strip().splitlines()  # one line
    assert message.startswith("radar-bias: error: cannot write ") and "File too large" in message, full.stdout + full.stderr
    assert "Traceback" not in full.stdout + full.stderr
    if (wh / "manifest.parquet").exists():  # files committed before the failure are whole; the failed one is not visible
        con = Warehouse.open(wh).connect()
        assert con.execute("SELECT count(*) FROM plots").fetchone() == con.execute("SELECT sum(n_accepted) FROM manifest").fetchone()
    ok = _cli("ingest", str(logs), "--radars", str(sites), "--warehouse", str(wh))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    con = Warehouse.open(wh).connect()
    n, distinct = con.execute("SELECT count(*), count(DISTINCT plot_id) FROM plots").fetchone()
    assert n == distinct == tiny_network["ingest"].n_accepted  # nothing lost, nothing twice

    # publish: the version's files are written in a staging folder first; a failure there leaves no version
    est = _cli("estimate", "--algorithm", "parametric", "--variant", "linearized", "--warehouse", str(wh), limit=20_000)
    assert est.returncode == 1 and "cannot write" in est.stderr and "Traceback" not in est.stdout + est.stderr, est.stdout + est.stderr
    assert not list((wh / "bias").glob("*/version=*")) and Warehouse.open(wh).read_catalog().num_rows == 0
    again = _cli("estimate", "--algorithm", "parametric", "--variant", "linearized", "--warehouse", str(wh))
    assert again.returncode == 0 and "published version 1" in again.stdout, again.stdout + again.stderr
