"""Concurrency: estimates, readers and ingests at the same time never mix or duplicate."""

from __future__ import annotations

import shutil
import threading

from pipeline.ingest import ingest
from pipeline.run import run_estimate
from pipeline.sites import load_sites
from pipeline.warehouse import Warehouse


def test_two_estimates_at_once_publish_two_distinct_versions(tiny_network, dask_client):
    wh, cfg = tiny_network["warehouse"], tiny_network["config"]
    before = set(wh.read_catalog().column("version").to_pylist())
    versions, errors = [], []

    def estimate():
        try:
            versions.append(run_estimate(wh, cfg, "parametric", variant="linearized", client=dask_client).version)
        except Exception as exc:  # surfaced below
            errors.append(exc)

    threads = [threading.Thread(target=estimate) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(set(versions)) == 2 and not (set(versions) & before)
    assert set(wh.read_catalog().column("version").to_pylist()) == before | set(versions)


def test_a_reader_during_publishes_sees_whole_versions_only(tiny_network, dask_client):
    wh, cfg = tiny_network["warehouse"], tiny_network["config"]
    outcome = run_estimate(wh, cfg, "parametric", variant="linearized", client=dask_client)
    radar_bias = outcome.radar_bias.to_arrow()
    field = outcome.bias_field.to_arrow()
    row = {k: v for k, v in wh.read_catalog().to_pylist()[-1].items() if k not in ("version", "created_at")}
    stop = threading.Event()
    seen, errors = [], []

    def read():
        while not stop.is_set():
            try:
                con = wh.connect()
                try:
                    seen.append(con.execute("SELECT count(*), count(DISTINCT version) FROM radar_bias").fetchone())
                finally:
                    con.close()
            except Exception as exc:  # a torn read would land here
                errors.append(exc)

    reader = threading.Thread(target=read)
    reader.start()
    for _ in range(30):
        wh.publish(radar_bias, field, row)
    stop.set()
    reader.join()
    assert not errors, errors[:1]
    assert len(seen) >= 5
    assert all(n == 3 * k for n, k in seen)  # 3 radars per version: never a half-visible version


def test_two_ingests_of_overlapping_files_at_once_duplicate_nothing(tiny_network, tmp_path, config):
    logs = tiny_network["files"]["logs"]
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(logs, a)
    b.mkdir()
    shutil.copy(logs / "KOLT.csv.gz", b / "KOLT-again.csv.gz")  # the same content under another name
    shutil.copy(logs / "SYSE.csv.gz", b / "SYSE.csv.gz")
    cfg = config.override(warehouse__path=str(tmp_path / "wh"))
    wh = Warehouse.open(cfg.warehouse.path, create=True)
    sites = load_sites(tiny_network["files"]["sites"])
    errors = []

    def run(folder):
        try:
            ingest([folder], sites, wh, cfg)
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(f,)) for f in (a, b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    con = wh.connect()
    try:
        n, distinct, files = con.execute(
            "SELECT count(*), count(DISTINCT plot_id), count(DISTINCT source_sha256) FROM plots").fetchone()
    finally:
        con.close()
    assert n == distinct == tiny_network["sim"].plots.height and files == 3
