"""The field height refit (``field_heights``): plots corrected by a field, and heights fitted from them.

A round trip on real encounters of the tiny network: one radar's plots moved by a known shift (its
range and azimuth those of the moved position, as a bias would make them), then corrected by a
field holding that shift in every cell, must give back the original plots (to the Newton-free
linear path's rounding: the shift is applied and removed on the same height surface), and the
heights fitted from them the original fit's. A field without rows for a radar leaves its plots alone.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest

from pipeline.estimators.encounter_heights import field_height_settings, fit_heights
from pipeline.estimators.field_heights import corrected_encounter, fit_corrected_heights
from pipeline.estimators.measurement import PlotPoints, predict
from pipeline.estimators.partitions import encounters_from_table
from pipeline.grid import cell_index
from pipeline.warehouse.cluster import WarehouseParts

SHIFT = np.array([35.0, -20.0])  # metres east, north


def moved(data, geom, radar: int, shift: np.ndarray):
    """``data`` with radar ``radar``'s plots moved by ``shift`` on their height surface, range and
    azimuth those the model predicts at the moved position (a bias of that shift)."""
    pts, xy = data.points, np.array(data.points.measured_xy, float)
    to = xy + np.where((pts.radar == radar)[:, None], shift, 0.0)
    r0, a0, _, _ = predict(geom, pts, xy)
    r1, a1, _, _ = predict(geom, pts, to)
    up = pts.measured_up + np.einsum("ij,ij->i", pts.slopes, to - xy)
    return dataclasses.replace(data, range_m=data.range_m + (r1 - r0), azimuth_deg=data.azimuth_deg + (a1 - a0),
                               points=PlotPoints(pts.radar, to, up, pts.slopes))


def uniform_field(geom, radar: int, data, cell_size_m: float, shift: np.ndarray) -> pl.DataFrame:
    """bias_field rows giving ``radar`` the shift ``shift`` in every cell around the encounters' plots."""
    xy = np.concatenate([d.points.measured_xy for d in data])
    col, row = cell_index(xy[:, 0], xy[:, 1], cell_size_m)
    cells = [f"{int(cell_size_m)}_E{c}_N{r}" for c in range(col.min() - 2, col.max() + 3) for r in range(row.min() - 2, row.max() + 3)]
    return pl.DataFrame({"radar": geom.radars[radar], "cell": cells, "shift_east_m": shift[0], "shift_north_m": shift[1]})


def test_a_field_removes_the_shift_it_holds_and_the_heights_are_the_unshifted_fit(tiny_network):
    source = WarehouseParts(tiny_network["warehouse"], tiny_network["config"], None)
    geom, size = source.geometry, source.cell_size_m
    data = encounters_from_table(pq.read_table(source.part_files("encounter_plots")[0]), geom, source.frame)[:6]
    assert len(data) >= 3
    field = uniform_field(geom, 0, data, size, SHIFT)
    by_radar = {r: g for (r,), g in field.group_by(["radar"])}
    for d in data:
        assert np.any(d.points.radar == 0)
        back = corrected_encounter(moved(d, geom, 0, SHIFT), geom, by_radar, size)
        np.testing.assert_allclose(back.points.measured_xy, d.points.measured_xy, rtol=0, atol=1e-6)  # metres
        np.testing.assert_allclose(back.points.measured_up, d.points.measured_up, rtol=0, atol=1e-6)
        np.testing.assert_allclose(back.range_m, d.range_m, rtol=0, atol=1e-3)  # the surface's curvature: mm
        np.testing.assert_allclose(back.azimuth_deg, d.azimuth_deg, rtol=0, atol=1e-6)
        # the other radars' plots untouched, exactly
        other = d.points.radar != 0
        np.testing.assert_array_equal(back.range_m[other], d.range_m[other])
    settings = field_height_settings(tiny_network["config"])
    plain = {r["encounter_id"]: np.array(r["values"]) for r in fit_heights(data, geom, settings)}
    shifted = [moved(d, geom, 0, SHIFT) for d in data]
    refit = {r["encounter_id"]: np.array(r["values"]) for r in fit_corrected_heights(shifted, geom, settings, field, size)}
    unfixed = {r["encounter_id"]: np.array(r["values"]) for r in fit_heights(shifted, geom, settings)}
    assert refit.keys() == plain.keys()
    for e in plain:
        np.testing.assert_allclose(refit[e], plain[e], rtol=0, atol=0.05)  # metres, m per km
    # without the correction the shift moves the heights (else the round trip would prove nothing)
    assert max(np.max(np.abs(unfixed[e] - plain[e])) for e in plain) > 1.0


def test_a_radar_without_field_rows_is_left_as_it_was(tiny_network):
    source = WarehouseParts(tiny_network["warehouse"], tiny_network["config"], None)
    geom, size = source.geometry, source.cell_size_m
    d = encounters_from_table(pq.read_table(source.part_files("encounter_plots")[0]), geom, source.frame)[0]
    assert corrected_encounter(d, geom, {}, size) is d


@pytest.fixture(scope="module")
def field_fit(tiny_network):
    """A field estimator fitted on the tiny network with ``height_refits`` n and its correction c,
    each (algorithm, n, c) once for this module's tests."""
    from pipeline.estimators import make_estimator

    cfg, fitted = tiny_network["config"], {}

    def fit(algorithm: str, n: int, c: str):
        if (algorithm, n, c) not in fitted:
            est = make_estimator(algorithm, cfg.override(nonparametric__height_refits=n,
                                                         nonparametric__height_refit_correction=c))
            fitted[algorithm, n, c] = est.fit(WarehouseParts(tiny_network["warehouse"], cfg, None))
        return fitted[algorithm, n, c]

    return fit


def test_the_refit_estimates_again_from_refitted_heights(field_fit):
    """Both field estimators with ``height_refits = 1``, the plots corrected by the field itself, on the
    tiny network (constant biases, true heights reported): the heights fitted again (every encounter
    with height unknowns, none kept from the first pass), the same published (cell, radar)s, and a
    field that moved. How far is not bounded here: measured 0.95 sd RMS (7 sd at most) nonparametric and 1.9 sd RMS (13 sd)
    time-robust on this thin network, the cost on constant biases the README's table shows
    ("The field height refit"), why the refit is off by default."""
    for algorithm in ("nonparametric", "time-robust"):
        fits = [field_fit(algorithm, n, "field") for n in (0, 1)]
        plain, refit = (f.bias_field_.sort("cell", "radar") for f in fits)
        assert fits[1].timings_["height_refit_s"] > 0 and "height_refit_s" not in fits[0].timings_
        assert fits[1].n_heights_fitted_ == len(fits[1].fitted_heights_) > 0
        assert plain.select("cell", "radar").equals(refit.select("cell", "radar"))
        z = np.concatenate([(refit[c] - plain[c]).to_numpy() / plain[s].to_numpy()
                            for c, s in (("shift_east_m", "sd_east_m"), ("shift_north_m", "sd_north_m"))])
        assert np.all(np.isfinite(z)) and np.sqrt(np.mean(z ** 2)) > 0


def test_the_smooth_correction_moves_a_constant_field_less(field_fit):
    """On constant biases there is nothing along the track for the refit to remove: corrected by the
    field's varying low-order part (``height_refit_correction = "smooth"``), the refitted field stays
    closer to the first pass's than corrected by the field itself (which carries the field's
    constants and cell-to-cell error into the heights): by less than half as much. Nonparametric,
    tiny network."""
    runs = {"plain": (0, "field"), "field": (1, "field"), "smooth": (1, "smooth")}
    fields = {k: field_fit("nonparametric", n, c).bias_field_.sort("cell", "radar") for k, (n, c) in runs.items()}
    plain = fields["plain"]

    def moved(refit):
        assert refit.select("cell", "radar").equals(plain.select("cell", "radar"))
        z = np.concatenate([(refit[c] - plain[c]).to_numpy() / plain[s].to_numpy()
                            for c, s in (("shift_east_m", "sd_east_m"), ("shift_north_m", "sd_north_m"))])
        return float(np.sqrt(np.mean(z ** 2)))

    # measured: 0.95 sd RMS with the field, 0.16 sd with its varying part
    assert 0 < moved(fields["smooth"]) < 0.5 * moved(fields["field"])
