"""The contract every estimator keeps (style.md): it recovers a known bias from simulated
data, is deterministic for a seed, and fails clearly on too little data.

Tolerances. The tiny network has ~15k plots over 3 radars; the Cramer-Rao bound for
250k plots is about 0.3 m and 0.0003 deg (issue 3), so here it is about 4x larger
(sqrt(250k / 15k)): ~1.3 m and ~0.0013 deg. Each estimate must lie within 4 of its
own reported standard deviations of the truth, and the reported standard deviation
must not exceed twice that bound, so that an inflated sd cannot pass the first test.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.cluster import WarehouseParts
from pipeline.estimators import ESTIMATORS
from pipeline.estimators.base import EstimationError
from pipeline.ingest import ingest
from pipeline.run import run_stages
from pipeline.sites import load_sites
from pipeline.warehouse import Warehouse

from conftest import truth_of

SD_CAP = {"range_bias_m": 2.6, "azimuth_bias_deg": 0.0026}


def _fit(name, network, client=None):
    cfg = network["config"]
    est = ESTIMATORS[name](terms=("range", "azimuth"), config=cfg.parametric, gauge=cfg.gauge)
    return est.fit(WarehouseParts(network["warehouse"], cfg, client))


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_recovers_known_bias(name, tiny_network, dask_client):
    est = _fit(name, tiny_network, dask_client)
    table = est.radar_bias_table(_no_counts())
    assert sorted(table["radar"]) == ["BERZ", "KOLT", "SYSE"]
    for row in table.iter_rows(named=True):
        truth = truth_of(tiny_network, row["radar"])
        for col, sd_col in (("range_bias_m", "range_bias_sd_m"), ("azimuth_bias_deg", "azimuth_bias_sd_deg")):
            assert 0 < row[sd_col] < SD_CAP[col], (row["radar"], col, row[sd_col])
            assert abs(row[col] - truth[col]) < 4 * row[sd_col], (row["radar"], col, row[col], truth[col])
    # the residuals are as noisy as the site sigmas say: normalised residual sd near 1
    assert 0.9 < est.residual_sd_ < 1.15


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_deterministic_and_independent_of_workers(name, tiny_network, dask_client):
    serial_a = _fit(name, tiny_network)
    serial_b = _fit(name, tiny_network)
    on_dask = _fit(name, tiny_network, dask_client)
    assert np.array_equal(serial_a.bias_, serial_b.bias_)
    np.testing.assert_allclose(on_dask.bias_, serial_a.bias_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(on_dask.sd_, serial_a.sd_, rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_too_little_data_fails_clearly(name, tiny_network, tmp_path):
    cfg = tiny_network["config"].override(warehouse__path=str(tmp_path / "one-radar"))
    warehouse = Warehouse.open(cfg.warehouse.path, create=True)
    sites = load_sites(tiny_network["files"]["sites"])
    ingest([tiny_network["files"]["logs"] / "KOLT.csv.gz"], sites, warehouse, cfg)
    run_stages(warehouse, cfg)
    est = ESTIMATORS[name](terms=("range", "azimuth"), config=cfg.parametric, gauge=cfg.gauge)
    with pytest.raises(EstimationError, match="at least two radars"):
        est.fit(WarehouseParts(warehouse, cfg))


def _no_counts():
    import polars as pl

    return pl.DataFrame({"radar": [], "n_tracks": [], "n_plots": []}, schema={"radar": pl.Utf8, "n_tracks": pl.Int64, "n_plots": pl.Int64})
