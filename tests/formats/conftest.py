"""Fixtures of the format tests: the real recordings of asterix_decoder's source package."""

from __future__ import annotations

import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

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
