"""Shared fixtures: simulated networks written to real files, real warehouses, a real Dask cluster."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

from pipeline.config import load_config
from pipeline.run import simulate_and_ingest
from pipeline.simulation.simulate import SCENARIOS


@pytest.fixture(scope="session")
def config():
    return load_config()


@pytest.fixture(scope="session")
def dask_client(config):
    """A distributed.LocalCluster with two worker processes, shared by the suite."""
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0")
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()


def build_network(tmp_path_factory, name: str, scenario, seed: int, config, fmt: str = "csv"):
    """Simulate, write the files (CSV, ASTERIX or pcap), ingest them into a fresh warehouse (stages included)."""
    root = tmp_path_factory.mktemp(name)
    net = simulate_and_ingest(scenario, seed, root, config, fmt)
    truth = json.loads(net.files["truth"].read_text())
    return {"root": root, "files": net.files, "warehouse": net.warehouse, "config": net.config, "truth": truth,
            "ingest": net.ingest, "stages": net.stages, "sim": net.sim}


@pytest.fixture(scope="session")
def tiny_network(tmp_path_factory, config):
    """3 radars, 1 hour, constant biases (~35k plots)."""
    return build_network(tmp_path_factory, "tiny", SCENARIOS["tiny"], 3, config)


@pytest.fixture(scope="session")
def time_gain_network(tmp_path_factory, config):
    """3 radars, 1 hour: range gains and time-stamp biases on top of constant biases."""
    base = SCENARIOS["time"]
    radars = tuple(
        dataclasses.replace(r, range_gain_ppm=g) for r, g in zip(base.radars, (400.0, -250.0, 150.0))
    )
    scenario = dataclasses.replace(base, name="time-gain", radars=radars, hours=1.0, n_flights=110)
    return build_network(tmp_path_factory, "time_gain", scenario, 5, config)


def free_port() -> int:
    """A free TCP port on loopback (for a separate Dask scheduler)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def truth_of(network, radar: str) -> dict:
    return next(r for r in network["truth"]["radars"] if r["radar"] == radar)


def pytest_addoption(parser):
    parser.addoption(
        "--regenerate-golden", action="store_true", default=False,
        help="Rewrite tests/fixtures/golden/expected/ from the pinned input (tests/test_golden.py).",
    )


# --- the real ASTERIX recordings of asterix_decoder's source package (tests/formats) ---

SDIST = "asterix_decoder==0.7.11"
SAMPLES = {
    "pcap": "asterix_decoder-0.7.11/install/sample_data/cat_034_048.pcap",
    "cat048": "asterix_decoder-0.7.11/install/sample_data/cat048.raw",
    "cat034": "asterix_decoder-0.7.11/asterix/sample_data/cat034.raw",
}


@pytest.fixture(scope="session")
def samples(pytestconfig) -> dict[str, bytes]:
    """The real recordings shipped in the asterix_decoder source package (GPL, so not copied
    into this repository): downloaded from PyPI once, kept in pytest's cache."""
    cache = Path(pytestconfig.cache.mkdir("asterix_decoder"))
    tarballs = list(cache.glob("asterix_decoder-0.7.11.tar.gz"))
    if not tarballs:
        done = subprocess.run(
            [sys.executable, "-m", "pip", "download", SDIST, "--no-deps", "--no-binary", ":all:", "-d", str(cache), "-q"],
            capture_output=True, text=True, timeout=300,
        )
        assert done.returncode == 0, f"could not download the {SDIST} sample recording from PyPI: {done.stderr[-500:]}"
        tarballs = list(cache.glob("asterix_decoder-0.7.11.tar.gz"))
    with tarfile.open(tarballs[0]) as tar:
        return {k: tar.extractfile(member).read() for k, member in SAMPLES.items()}


# fixtures that download from PyPI: a test using one is marked `network` (`-m "not network"` offline)
NETWORK_FIXTURES = {"samples", "sample_pcap"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if NETWORK_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.network)
