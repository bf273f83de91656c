"""The per-encounter maths against closed forms and dense linear algebra."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import solveh_banded

from pipeline import geometry
from pipeline.estimators.trajectory import BAND, Spline, band_accumulate
from pipeline.estimators.measurement import NetworkGeometry, plot_points, predict
from pipeline.sites import Site


def test_spline_basis_partition_of_unity_and_derivative():
    spline = Spline(0.0, 100.0, 20.0, 0.0)
    t = np.linspace(0, 100, 401)
    idx, b, db = spline.basis(t)
    np.testing.assert_allclose(b.sum(axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(db.sum(axis=1), 0.0, atol=1e-14)
    coef = np.random.default_rng(0).normal(size=(spline.n_coef, 2))
    window = coef[idx[:, None] + np.arange(4)]
    x = np.einsum("nk,nkd->nd", b, window)
    v = np.einsum("nk,nkd->nd", db, window)
    h = 1e-5
    i2, b2, _ = spline.basis(t[1:-1] + h)
    x2 = np.einsum("nk,nkd->nd", b2, coef[i2[:, None] + np.arange(4)])
    np.testing.assert_allclose((x2 - x[1:-1]) / h, v[1:-1], atol=1e-4)
    # a straight line at constant speed is represented exactly
    line = np.stack([5.0 + 3.0 * (np.arange(spline.n_coef) - 1) * 20.0, np.full(spline.n_coef, 7.0)], axis=1)
    xl = np.einsum("nk,nkd->nd", b, line[idx[:, None] + np.arange(4)])
    np.testing.assert_allclose(xl[:, 0], 5.0 + 3.0 * t, atol=1e-9)


def _dense_from_band(ab):
    n = ab.shape[1]
    full = np.zeros((n, n))
    for k in range(BAND + 1):
        diag = ab[BAND - k, k:]
        full[np.arange(n - k), np.arange(k, n)] = diag
        full[np.arange(k, n), np.arange(n - k)] = diag
    return full


def test_penalty_band_is_second_differences():
    spline = Spline(0.0, 200.0, 20.0, 0.0)
    m = spline.n_coef
    D = np.zeros((2 * (m - 2), 2 * m))
    for j in range(m - 2):
        for d in (0, 1):
            D[2 * j + d, [2 * j + d, 2 * (j + 1) + d, 2 * (j + 2) + d]] = [1, -2, 1]
    np.testing.assert_allclose(_dense_from_band(spline.penalty_band(0.5)), 0.25 * D.T @ D, atol=1e-14)
    c = np.random.default_rng(1).normal(size=(m, 2))
    np.testing.assert_allclose(spline.second_differences(c, 0.5), 0.25 * D.T @ D @ c.ravel(), atol=1e-12)


def test_band_accumulation_matches_dense_and_solves():
    rng = np.random.default_rng(2)
    n_coef, n_plots = 12, 50
    nc = 2 * n_coef
    base = 2 * rng.integers(0, n_coef - 3, n_plots)
    jac = rng.normal(size=(n_plots, 2, 8))
    w = rng.uniform(0.5, 1.0, (n_plots, 2))
    dense = np.zeros((nc, nc))
    for p in range(n_plots):
        cols = base[p] + np.arange(8)
        dense[np.ix_(cols, cols)] += jac[p].T @ np.diag(w[p]) @ jac[p]
    ab = band_accumulate(nc, base, jac, w)
    ab[BAND] += 1.0
    dense += np.eye(nc)
    np.testing.assert_allclose(_dense_from_band(ab), dense, atol=1e-12)
    rhs = rng.normal(size=nc)
    np.testing.assert_allclose(solveh_banded(ab, rhs), np.linalg.solve(dense, rhs), atol=1e-10)


def test_measurement_model_matches_geometry_and_finite_differences():
    frame = geometry.Frame(57.0, 60.0, 0.0)
    sites = [Site("A", 56.9, 59.3, 310.0, 6.0, 40.0, 0.05), Site("B", 57.7, 60.9, 250.0, 4.8, 55.0, 0.07)]
    geom = NetworkGeometry.from_sites(sites, frame)
    rng = np.random.default_rng(3)
    east, north = rng.uniform(-150e3, 150e3, (2, 20))
    height = rng.uniform(3000, 12000, 20)
    radar = rng.integers(0, 2, 20)
    ecef = geometry.horizontal_to_ecef(frame, east, north, height)
    lat, lon, _ = geometry.ecef_to_geodetic(ecef)
    up = frame.to_enu(ecef)[:, 2]
    pts = plot_points(frame, radar, east, north, up, lat, lon)
    rho, az, d_rho, d_az = predict(geom, pts, pts.measured_xy)
    for k, site in enumerate(sites):
        sel = radar == k
        r_true, az_true, _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation, ecef[sel])
        np.testing.assert_allclose(rho[sel], r_true, atol=1e-6)
        np.testing.assert_allclose(geometry.wrap_difference_deg(az[sel] - az_true), 0.0, atol=1e-9)
    # Jacobians against the exact geometry moved +-1 m at constant height (central differences)
    for axis in (0, 1):
        step = np.zeros(2)
        step[axis] = 1.0
        plus = geometry.horizontal_to_ecef(frame, east + step[0], north + step[1], height)
        minus = geometry.horizontal_to_ecef(frame, east - step[0], north - step[1], height)
        for k, site in enumerate(sites):
            sel = radar == k
            r2, a2, _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation, plus[sel])
            r1, a1, _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation, minus[sel])
            np.testing.assert_allclose((r2 - r1) / 2, d_rho[sel, axis], atol=1e-6)
            np.testing.assert_allclose(geometry.wrap_difference_deg(a2 - a1) / 2, d_az[sel, axis], atol=1e-9)


@pytest.mark.parametrize("k", [1, 3])
def test_spline_short_spans(k):
    spline = Spline(10.0, 10.0 + k, 20.0, 0.0)
    idx, b, _ = spline.basis(np.array([10.0, 10.0 + k]))
    assert spline.n_coef >= 4 and np.all(idx + 3 < spline.n_coef)
