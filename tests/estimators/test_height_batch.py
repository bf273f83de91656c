"""The field estimators' height fits: in numpy batches the plain fit to the last bit, compiled the compiled one.

``height_batch.own_heights`` fits every encounter's heights as ``fit_encounter(...,
linearized=True)`` would, compiled or plain as ``settings.compiled`` says. The batched plain
fit, the plots placed in one call (``encounter_fit.at_fitted_heights``) and ``sum_by_base`` in
pieces must give exactly the numbers of the one-encounter-at-a-time code they replace, and
the compiled path exactly ``fit_encounter(..., compiled=True)``'s: every comparison here is
equality, not a tolerance, except between the compiled and numpy paths of the fit and of the
placing (``measurement.raised``), whose sums are ordered differently.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow.parquet as pq
import pytest

from pipeline.estimators.encounter_fit import at_fitted_heights, fit_encounter
from pipeline.estimators.encounter_heights import field_height_settings
from pipeline.estimators import height_batch
from pipeline.estimators.height_batch import own_heights
from pipeline.estimators.measurement import raised
from pipeline.estimators.partitions import encounters_from_table
from pipeline.estimators.trajectory import REDUCE_ROWS, sum_by_base
from pipeline.warehouse.cluster import WarehouseParts


@pytest.fixture(scope="module")
def encounters(tiny_network):
    source = WarehouseParts(tiny_network["warehouse"], tiny_network["config"], None)
    parts = [encounters_from_table(pq.read_table(f), source.geometry, source.frame)
             for f in source.part_files("encounter_plots")]
    return source.geometry, field_height_settings(tiny_network["config"]), [e for p in parts[:6] for e in p]


@pytest.mark.parametrize("geometric_site, batch_plots", [(False, None), (True, 10**9)])
def test_batched_height_fits_are_the_plain_fits_bit_for_bit(encounters, geometric_site, batch_plots, monkeypatch):
    geom, settings, data = encounters
    if batch_plots:  # every encounter with as many radars in one batch
        monkeypatch.setattr(height_batch, "BATCH_PLOTS", batch_plots)
    if geometric_site:  # one site's altitudes are true heights: its plots get no height correction
        geom = dataclasses.replace(geom, geometric_heights=np.arange(len(geom.radars)) == 0)
    assert len(data) >= 10  # batches of many encounters
    settings = dataclasses.replace(settings, compiled=False)
    zeros = np.zeros(len(geom.radars) * len(settings.terms))
    for d, f in zip(data, own_heights(data, geom, settings)):
        r = fit_encounter(d, geom, settings, zeros, linearized=True, compiled=False)
        assert np.array_equal(f.heights.own, r.height_own)
        assert np.array_equal(f.heights.cov, r.height_cov) and np.array_equal(f.heights.gain, r.height_gain)
        assert np.array_equal(f.own_cov, r.own_cov)
        assert f.model.heights.reference_m == r.height_reference_m


def test_compiled_height_fits_are_fit_encounters_compiled_fits_and_near_the_plain_ones(encounters):
    geom, settings, data = encounters
    assert settings.compiled  # the default (parametric.compiled_fits): the field estimators' heights are compiled
    zeros = np.zeros(len(geom.radars) * len(settings.terms))
    plain = own_heights(data, geom, dataclasses.replace(settings, compiled=False))
    for d, f, p in zip(data, own_heights(data, geom, settings), plain):
        r = fit_encounter(d, geom, settings, zeros, linearized=True, compiled=True)
        assert np.array_equal(f.heights.own, r.height_own)
        assert np.array_equal(f.heights.cov, r.height_cov) and np.array_equal(f.heights.gain, r.height_gain)
        assert np.array_equal(f.own_cov, r.own_cov)
        # the plain fit's numbers but for the order of the sums, which the offset-and-slope normal
        # matrix's condition amplifies (seen: 2e-8 relative in the slope on an AMD EPYC without
        # AVX-512, 1e-13 elsewhere): far inside the estimate's own sd
        sd = np.sqrt(np.diag(p.heights.cov))
        assert np.all(np.abs(f.heights.own - p.heights.own) <= 1e-9 * sd)
        assert np.allclose(f.heights.cov, p.heights.cov, rtol=1e-9, atol=1e-12)


def test_plots_placed_in_one_call_are_placed_as_one_encounter_at_a_time(encounters):
    geom, settings, data = encounters
    fitted_now: dict = {}
    placed, fitted = at_fitted_heights(data, geom, settings, fitted_now=fitted_now)
    assert sorted(fitted_now) == sorted(d.encounter_id for d in data)
    known = {d.encounter_id: values for d, (_, values) in zip(data, fitted)}
    again, _ = at_fitted_heights(data, geom, settings, known)  # kept heights: no fit, the same placing
    for d, p, q, (profile, values) in zip(data, placed, again, fitted):
        dh = profile.basis(d.height_m) @ values
        one = raised(geom, d.points, dh)
        assert np.array_equal(p.points.measured_xy, one.measured_xy) and np.array_equal(p.points.measured_up, one.measured_up)
        assert np.array_equal(p.height_m, d.height_m + dh)
        assert np.array_equal(q.points.measured_xy, p.points.measured_xy) and np.array_equal(q.height_m, p.height_m)


def test_compiled_placing_is_the_numpy_placing(encounters):
    geom, _, data = encounters
    rng = np.random.default_rng(2)
    for d in data[:4]:
        dh = rng.uniform(-200.0, 700.0, d.n_plots)  # true heights up to 700 m above the reports
        fast, plain = raised(geom, d.points, dh), raised(geom, d.points, dh, compiled=False)
        assert np.abs(plain.measured_xy - d.points.measured_xy).max() > 10.0  # the plots did move
        # the same Newton steps, sums in another order: nanometres (the Newton stops at millimetres)
        assert np.abs(fast.measured_xy - plain.measured_xy).max() < 1e-6
        assert np.abs(fast.measured_up - plain.measured_up).max() < 1e-6


def test_sums_by_base_in_pieces_are_one_reduceat():
    rng = np.random.default_rng(5)
    n = 5 * REDUCE_ROWS + 17
    base = np.sort(rng.integers(0, n // 7, n))  # runs of ~7 plots, some of more than 8 (pairwise sums)
    values = rng.normal(size=(n, 8, 3)) * 10.0 ** rng.uniform(-6, 6, size=(n, 8, 3))
    bases, sums = sum_by_base(base, values)
    starts = np.flatnonzero(np.r_[True, base[1:] != base[:-1]])
    assert np.array_equal(bases, base[starts]) and np.array_equal(sums, np.add.reduceat(values, starts, axis=0))


def test_sums_by_base_with_a_last_run_past_a_piece_boundary():
    # an encounter whose last knot holds the plots across a multiple of REDUCE_ROWS (a
    # network-day's 2,050-plot encounter indexed past its run starts)
    rng = np.random.default_rng(6)
    n = 2 * REDUCE_ROWS + 2
    base = np.r_[np.sort(rng.integers(0, 200, REDUCE_ROWS + 500)), np.full(n - REDUCE_ROWS - 500, 250)]
    values = rng.normal(size=(n, 8, 3))
    bases, sums = sum_by_base(base, values)
    starts = np.flatnonzero(np.r_[True, base[1:] != base[:-1]])
    assert np.array_equal(bases, base[starts]) and np.array_equal(sums, np.add.reduceat(values, starts, axis=0))
