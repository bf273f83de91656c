"""Parametric estimator: terms, variants, outliers, gauge, warnings, and a separately started cluster.

Tolerances are argued from the noise as in test_estimator_contract.py: an error within
4 reported standard deviations, the standard deviation itself capped by what the
amount of data allows, so that neither can pass by being loose.
"""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest

from pipeline.warehouse.cluster import WarehouseParts
from pipeline.estimators.base import EstimationError
from pipeline.estimators.parametric import ParametricEstimator, parse_terms
from pipeline.run import run_estimate
from pipeline.simulation.simulate import SCENARIOS

from conftest import build_network, free_port, truth_of


def _fit(network, terms=("range", "azimuth"), variant="nonlinear", client=None, **overrides):
    cfg = network["config"]
    if overrides:
        cfg = cfg.override(**overrides)
    est = ParametricEstimator.from_config(cfg, terms=terms, variant=variant)
    return est.fit(WarehouseParts(network["warehouse"], cfg, client))


def _value(est, radar, term):
    i = est.geometry_.radars.index(radar)
    j = est.terms.index(term)
    return est.bias_[i, j], est.sd_[i, j]


def test_range_gain_and_relative_time_biases(time_gain_network, dask_client):
    est = _fit(time_gain_network, ("range", "gain", "azimuth", "time"), client=dask_client)
    radars = est.geometry_.radars
    true_tau = np.array([truth_of(time_gain_network, r)["time_bias_s"] for r in radars])
    true_tau_gauge = true_tau - true_tau.mean()  # the default gauge: time biases sum to zero
    for k, radar in enumerate(radars):
        truth = truth_of(time_gain_network, radar)
        gain, gain_sd = _value(est, radar, "gain")
        assert gain_sd < 20.0 and abs(gain - truth["range_gain_ppm"]) < 4 * gain_sd
        tau, tau_sd = _value(est, radar, "time")
        assert abs(tau - true_tau_gauge[k]) < 0.1 and abs(tau - true_tau_gauge[k]) < 4 * max(tau_sd, 0.005)
        for term, key, cap in (("range", "range_bias_m", 3.0), ("azimuth", "azimuth_bias_deg", 0.003)):
            value, sd = _value(est, radar, term)
            assert sd < cap and abs(value - truth[key]) < 4 * sd, (radar, term, value, truth[key], sd)
    assert abs(np.nansum(est.bias_[:, est.terms.index("time")])) < 1e-9
    assert "sum to zero" in est.gauge_


def test_reference_radar_gauge(time_gain_network):
    est = _fit(time_gain_network, ("range", "azimuth", "time"), gauge__kind="reference", gauge__reference_radar="SYSE")
    tau = {r: _value(est, r, "time")[0] for r in est.geometry_.radars}
    assert tau["SYSE"] == pytest.approx(0.0, abs=1e-12)
    true = {r: truth_of(time_gain_network, r)["time_bias_s"] for r in tau}
    for r in ("KOLT", "BERZ"):
        assert abs((tau[r] - tau["SYSE"]) - (true[r] - true["SYSE"])) < 0.1
    assert "SYSE" in est.gauge_


def test_linearized_variant_recovers_the_biases(tiny_network):
    est = _fit(tiny_network, variant="linearized")
    assert est.rounds_ == 1
    for radar in est.geometry_.radars:
        truth = truth_of(tiny_network, radar)
        for term, key in (("range", "range_bias_m"), ("azimuth", "azimuth_bias_deg")):
            value, sd = _value(est, radar, term)
            assert abs(value - truth[key]) < 4 * sd


@pytest.fixture(scope="module")
def outlier_network(tmp_path_factory, config):
    scenario = dataclasses.replace(SCENARIOS["outliers"], hours=1.0, n_flights=110)
    return build_network(tmp_path_factory, "outliers", scenario, 11, config)


def test_gross_outliers_are_rejected(outlier_network):
    """1% of plots off by 0.5-3 km and 0.5-2 deg: the robust fit still meets the noise bounds."""
    n_outliers = int(outlier_network["sim"].plots["outlier"].sum())
    assert n_outliers > 100
    est = _fit(outlier_network)
    rejected = sum(r.n_rejected for r in est.encounter_results_)
    # ~97% of plots are in encounters; the smallest outliers (500 m at 60 m noise: 8 sd) all exceed reject_sd
    assert 0.8 * n_outliers < rejected < 1.2 * n_outliers, (rejected, n_outliers)
    assert 0.9 < est.residual_sd_ < 1.15
    for radar in est.geometry_.radars:
        truth = truth_of(outlier_network, radar)
        for term, key, cap in (("range", "range_bias_m", 3.0), ("azimuth", "azimuth_bias_deg", 0.003)):
            value, sd = _value(est, radar, term)
            assert sd < cap and abs(value - truth[key]) < 4 * sd, (radar, term, value, truth[key], sd)


def test_weak_directions_and_correlations_are_reported(tiny_network):
    # range gain and range bias of one radar are strongly correlated over a one-hour network
    est = _fit(tiny_network, ("range", "gain", "azimuth"), parametric__warn_correlation=0.5)
    assert any("range_gain_ppm" in w and "range_bias_m" in w and "correlated" in w for w in est.warnings_)
    est = _fit(tiny_network, parametric__weak_direction_ratio=0.5)
    assert any(w.startswith("barely observable direction") for w in est.warnings_)


def test_terms_are_checked():
    assert parse_terms("time,range,azimuth") == ("range", "azimuth", "time")
    with pytest.raises(EstimationError, match="unknown term"):
        parse_terms("range,azimuth,scale")
    with pytest.raises(EstimationError, match="must include range and azimuth"):
        parse_terms("range")


@pytest.mark.slow
def test_separate_scheduler_gives_the_same_numbers(tiny_network, tmp_path, dask_client):
    """`dask scheduler` and two `dask worker` processes on loopback, used through --scheduler."""
    from distributed import Client

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    scheduler = subprocess.Popen(
        [*dask, "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    workers = []
    try:
        for _ in range(2):
            workers.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                 "--no-dashboard", "--local-directory", str(tmp_path)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            ))
        deadline = time.monotonic() + 60
        while True:
            try:
                with Client(address, timeout="5s") as c:
                    c.wait_for_workers(2, timeout=30)
                break
            except (OSError, TimeoutError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
        cfg = tiny_network["config"]
        remote = run_estimate(tiny_network["warehouse"], cfg, "parametric", scheduler=address)
        local = run_estimate(tiny_network["warehouse"], cfg, "parametric", client=dask_client)
        assert remote.version != local.version
        cols = ["range_bias_m", "azimuth_bias_deg", "range_bias_sd_m", "azimuth_bias_sd_deg"]
        np.testing.assert_allclose(remote.radar_bias.select(cols).to_numpy(), local.radar_bias.select(cols).to_numpy(), rtol=0, atol=1e-9)
    finally:
        for p in [*workers, scheduler]:
            p.terminate()
        for p in [*workers, scheduler]:
            p.wait(timeout=30)


@pytest.mark.slow
def test_several_starts_keep_the_best(tiny_network):
    one = _fit(tiny_network, parametric__starts=1)
    three = _fit(tiny_network, parametric__starts=3, parametric__start_accept_cost=0.0)  # every start tried
    assert three.start_ == 0  # the linearised seed has the lowest robust cost on clean data
    assert three.evaluations_ == one.evaluations_ + 2
    np.testing.assert_array_equal(one.bias_, three.bias_)
    # by default the seed, fitting to the noise, is taken without trying the others
    default = _fit(tiny_network, parametric__starts=3)
    assert default.evaluations_ == one.evaluations_ and default.start_ == 0


def test_recovers_the_constants_within_their_sd(tiny_network, dask_client):
    """~35k plots: the Cramer-Rao bound for 250k plots is ~0.3 m and 0.0003 deg (issue 3), so here
    ~2.7x that (sqrt(250k / 35k)): each sd must stay below twice that, each error within 4 sd.

    With time blocks of 30 min on (they come after the constants, which they leave as they are;
    one fit for both, for the suite's time): every radar and term has blocks, their plots add up
    to the radar's plots used, each block is within 4 sd of the (constant) truth, and the joint
    search finds no step in this steady data."""
    est = _fit(tiny_network, client=dask_client, parametric__time_block_s=1800.0)
    for radar in est.geometry_.radars:
        truth = truth_of(tiny_network, radar)
        for term, key, cap in (("range", "range_bias_m", 1.6), ("azimuth", "azimuth_bias_deg", 0.0016)):
            value, sd = _value(est, radar, term)
            assert 0 < sd < cap and abs(value - truth[key]) < 4 * sd, (radar, term, value, truth[key], sd)
    assert 0.9 < est.residual_sd_ < 1.15
    tables = est.tables()
    blocks = tables.radar_bias_blocks
    assert set(blocks["term"]) == {"range", "azimuth"}
    for r in tables.radar_bias.to_dicts():
        mine = blocks.filter(blocks["radar"] == r["radar"])
        assert mine.filter(mine["term"] == "azimuth")["n_plots"].sum() == r["n_plots"]
        truth = truth_of(tiny_network, r["radar"])
        for term, key in (("range", "range_bias_m"), ("azimuth", "azimuth_bias_deg")):
            part = mine.filter(mine["term"] == term)
            assert part.height >= 2
            err = (part["estimate"].to_numpy() - truth[key]) / part["sd"].to_numpy()
            assert np.all(np.abs(err) < 4), (r["radar"], term, err)
    assert est.joint_steps_ and all(fit.z < 5.0 for fit in est.joint_steps_.values())


def _relative_gap(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-300)) if a.size else 0.0


def test_compiled_fits_equal_the_plain_numpy_fits(time_gain_network):
    """The compiled encounter fits (encounter_kernels) against the plain numpy path, which they replace:
    the same model, only sums in another order, so each encounter's reduced normal equations and the
    estimate agree to 1e-9 relative (they differ by ~1e-13: a wrong term or index would differ by far more)."""
    import pyarrow.parquet as pq

    from pipeline.estimators.encounter_fit import EncounterModel, FitSettings, fit_encounter
    from pipeline.estimators.partitions import encounters_from_table

    cfg = time_gain_network["config"]
    parts = WarehouseParts(time_gain_network["warehouse"], cfg, None)
    geom = parts.geometry
    encounters = encounters_from_table(pq.read_table(parts.part_files("encounter_plots")[0]), geom, parts.frame)[:12]
    terms = ("range", "gain", "azimuth", "time")
    settings = FitSettings.from_config(cfg.parametric, cfg.heights, terms, reject=True)
    assert settings.height_terms == ("offset", "slope")  # the border holds heights and biases
    b = np.tile([5.0, 100.0, 0.01, 0.05], len(geom.radars))  # away from 0: every Jacobian column is exercised
    for linearized in (True, False):
        for d in encounters:
            plain = fit_encounter(d, geom, settings, b, linearized, compiled=False)
            fast = fit_encounter(d, geom, settings, b, linearized, compiled=True)
            for name in ("S", "g", "rss", "cost", "height", "height_gain", "height_cov", "max_speed_mps"):
                assert _relative_gap(getattr(plain, name), getattr(fast, name)) < 1e-9, (d.encounter_id, name)
            assert (plain.n_residuals, plain.n_rejected) == (fast.n_residuals, fast.n_rejected)
    # the start of each fit: the plots corrected by large biases (1 km, 300 ppm, 1.5 deg), compiled
    # against numpy (three Newton steps each; the step solved by Cramer's rule, not LAPACK)
    large = np.tile([1000.0, 300.0, 1.5, 0.0], len(geom.radars))
    for d in encounters:
        model = EncounterModel(d, geom, settings)
        pos, rot = (np.ascontiguousarray(a[model.radars]) for a in (geom.position, geom.rotation))
        plain_xy = model.corrected_xy(large[model.params])
        assert np.abs(plain_xy - d.points.measured_xy).max() > 1000.0  # the biases moved the plots
        assert np.abs(model._compiled_corrected_xy(large[model.params], pos, rot) - plain_xy).max() < 1e-6
    # the whole estimate, linearised (one pass: the nonlinear rounds are checked on the golden network
    # by jobs/golden_close.py and in every `radar-bias benchmark` against the plain reference fit)
    plain_est = _fit(time_gain_network, terms, "linearized", parametric__compiled_fits=False)
    fast_est = _fit(time_gain_network, terms, "linearized")
    assert plain_est.evaluations_ == fast_est.evaluations_
    assert _relative_gap(plain_est.bias_, fast_est.bias_) < 1e-9 and _relative_gap(plain_est.sd_, fast_est.sd_) < 1e-9
