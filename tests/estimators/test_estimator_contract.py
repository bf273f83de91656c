"""The contract every estimator keeps (style.md): it recovers a known bias from simulated
data, is deterministic for a seed (and whatever the number of workers), and fails
clearly on too little data.

What every estimator publishes is a bias field; radar data sees only the shifts of the
radars relative to each other, so the field is compared with the truth after removing
the mean shift of each cell (pipeline/evaluation.py). Tolerances: the tiny network
(~35k plots, one hour, true relative shifts of ~340 m RMS) must be recovered within
15% RMS, and the errors must be consistent with the reported standard deviations
(RMS of error / sd below 3), so that neither a loose fit nor an inflated sd passes.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipeline.warehouse.cluster import WarehouseParts
from pipeline.estimators import ESTIMATORS, make_estimator
from pipeline.estimators.base import EstimationError
from pipeline.products.evaluation import CELL_HEIGHTS_SQL, field_truth, relative_shift_error
from pipeline.ingest import ingest
from pipeline.run import run_stages
from pipeline.simulation.simulate import SCENARIOS
from pipeline.sites import load_sites
from pipeline.warehouse import Warehouse


def fit(name, network, client=None):
    cfg = network["config"]
    source = WarehouseParts(network["warehouse"], cfg, client)
    est = make_estimator(name, cfg).fit(source)
    field = est.tables().bias_field
    # the field estimators leave out thin cells themselves; the parametric field is thinned like them
    min_support = getattr(est, "min_count_", cfg.nonparametric.min_tuples)
    return est, field.filter(pl.col("n_samples") >= min_support), source


def truth_for(field, source):
    radars = {r.site.id: r for r in SCENARIOS["tiny"].radars}
    return field_truth(field, radars, source.frame, source.cell_size_m, source.query(CELL_HEIGHTS_SQL))


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_recovers_known_bias(name, tiny_network, dask_client):
    est, field, source = fit(name, tiny_network, dask_client)
    assert sorted(field["radar"].unique()) == ["BERZ", "KOLT", "SYSE"]
    truth = truth_for(field, source)
    result = relative_shift_error(field, truth[:, 0], truth[:, 1])
    assert result["n_cells"] > 50
    assert 250 < result["rms_true_m"] < 450  # the scenario's biases, seen relative to each other
    assert result["ratio"] < 0.15, result
    # errors consistent with the reported standard deviations
    rel = field.with_columns(pl.Series("te", truth[:, 0]), pl.Series("tn", truth[:, 1]))
    rel = rel.with_columns(pl.len().over("cell").alias("k")).filter(pl.col("k") >= 2)
    k = rel["k"].to_numpy()
    centred = {c: (rel[c] - rel.select(pl.col(c).mean().over("cell"))[c]).to_numpy() for c in ("shift_east_m", "shift_north_m", "te", "tn")}
    z_e = (centred["shift_east_m"] - centred["te"]) / (rel["sd_east_m"].to_numpy() * np.sqrt((k - 1) / k))
    z_n = (centred["shift_north_m"] - centred["tn"]) / (rel["sd_north_m"].to_numpy() * np.sqrt((k - 1) / k))
    assert np.sqrt(np.mean(np.concatenate([z_e, z_n]) ** 2)) < 3.0


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_deterministic_and_independent_of_workers(name, tiny_network, dask_client):
    _, serial_a, _ = fit(name, tiny_network)
    _, serial_b, _ = fit(name, tiny_network)
    _, on_dask, _ = fit(name, tiny_network, dask_client)
    assert serial_a.equals(serial_b)
    cols = ["shift_east_m", "shift_north_m", "sd_east_m", "sd_north_m"]
    assert on_dask.select("radar", "cell").equals(serial_a.select("radar", "cell"))
    np.testing.assert_allclose(on_dask.select(cols).to_numpy(), serial_a.select(cols).to_numpy(), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_too_little_data_fails_clearly(name, tiny_network, tmp_path):
    cfg = tiny_network["config"].override(warehouse__path=str(tmp_path / "one-radar"))
    warehouse = Warehouse.open(cfg.warehouse.path, create=True)
    sites = load_sites(tiny_network["files"]["sites"])
    ingest([tiny_network["files"]["logs"] / "KOLT.csv.gz"], sites, warehouse, cfg)
    run_stages(warehouse, cfg)
    with pytest.raises(EstimationError, match="at least two radars"):
        make_estimator(name, cfg).fit(WarehouseParts(warehouse, cfg))
