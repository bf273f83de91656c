"""Heights in the measurement model: a height change against exact placement on the ellipsoid,
its derivatives against finite differences, and a plot placed again at a new height."""

from __future__ import annotations

import numpy as np

from pipeline import geometry
from pipeline.estimators.measurement import NetworkGeometry, plot_points, predict, raised
from pipeline.estimators.trajectory import HeightProfile
from pipeline.sites import Site

SITES = [Site("A", 57.0, 60.0, 300.0, 6.0, 40.0, 0.05), Site("B", 57.9, 61.1, 250.0, 5.0, 50.0, 0.06)]


def _setup(n=200, seed=0):
    frame = geometry.network_frame([s.lat_deg for s in SITES], [s.lon_deg for s in SITES])
    geom = NetworkGeometry.from_sites(SITES, frame)
    rng = np.random.default_rng(seed)
    east, north = rng.uniform(-150e3, 150e3, n), rng.uniform(-150e3, 150e3, n)
    height = rng.uniform(1_000.0, 12_000.0, n)
    radar = rng.integers(0, 2, n)
    ecef = geometry.horizontal_to_ecef(frame, east, north, height)
    lat, lon, _ = geometry.ecef_to_geodetic(ecef)
    pts = plot_points(frame, radar, east, north, frame.to_enu(ecef)[:, 2], lat, lon)
    return frame, geom, pts, east, north, height, radar


def _exact(frame, radar, east, north, height):
    """Slant range and azimuth of the points (east, north) at ellipsoidal ``height``, from pyproj."""
    ecef = geometry.horizontal_to_ecef(frame, east, north, height)
    rho, az = np.empty(east.size), np.empty(east.size)
    for i, site in enumerate(SITES):
        sel = radar == i
        rho[sel], az[sel], _ = geometry.ecef_to_plot(site.frame.origin_ecef, site.frame.rotation, ecef[sel])
    return rho, az


def test_a_height_change_moves_range_as_exact_placement_does():
    frame, geom, pts, east, north, height, radar = _setup()
    dh = np.random.default_rng(1).uniform(-500.0, 500.0, east.size)
    rho, az, *_ = predict(geom, pts, pts.measured_xy, dh)
    rho_exact, az_exact = _exact(frame, radar, east, north, height + dh)
    # the constant-height surface is taken as its tangent plane shifted along the vertical:
    # second order in the slope (dh |slopes|^2 / 2 with slopes ~ 2.4e-2 at 150 km) is below 0.2 m
    assert np.max(np.abs(rho - rho_exact)) < 0.2
    assert np.max(np.abs(geometry.wrap_difference_deg(az - az_exact))) < 1e-6


def test_height_derivatives_are_the_finite_differences():
    frame, geom, pts, *_ = _setup(seed=2)
    rho, az, _, _, r_h, a_h = predict(geom, pts, pts.measured_xy, with_height=True)
    step = 1.0  # central differences: the error is O(step^2 / range^2), far below the tolerances
    rho_up, az_up, *_ = predict(geom, pts, pts.measured_xy, np.full(rho.size, step))
    rho_dn, az_dn, *_ = predict(geom, pts, pts.measured_xy, np.full(rho.size, -step))
    np.testing.assert_allclose((rho_up - rho_dn) / (2 * step), r_h, atol=1e-7)
    np.testing.assert_allclose((az_up - az_dn) / (2 * step), a_h, atol=1e-10)
    # a metre of height moves the slant range by the sine of the elevation seen from the target
    # (negative beyond the radar's horizon, where the earth's curvature puts it below the radar)
    assert np.all(np.abs(r_h) < 1) and np.mean(r_h > 0) > 0.5


def test_a_raised_plot_keeps_its_range_and_azimuth():
    frame, geom, pts, east, north, height, radar = _setup(seed=3)
    rho, az, *_ = predict(geom, pts, pts.measured_xy)
    dh = np.random.default_rng(4).uniform(-400.0, 400.0, east.size)
    moved = raised(geom, pts, dh)
    rho_new, az_new = _exact(frame, radar, moved.measured_xy[:, 0], moved.measured_xy[:, 1], height + dh)
    # what is left: the constant-height surface taken as its tangent plane (the previous test)
    assert np.max(np.abs(rho_new - rho)) < 0.2
    assert np.max(np.abs(geometry.wrap_difference_deg(az_new - az))) < 1e-6
    # at the same slant range, higher means nearer the radar on the ground where the radar sees
    # the plot above its horizon (d range / d height > 0), farther beyond it
    r_h = predict(geom, pts, pts.measured_xy, with_height=True)[4]
    ground = lambda xy: np.hypot(*(xy - geom.position[radar, :2]).T)  # noqa: E731
    clear = np.abs(r_h) > 0.01  # at grazing elevations the move is centimetres, its sign the curvature's
    moved_out = np.sign(ground(moved.measured_xy) - ground(pts.measured_xy))
    assert clear.sum() > 150 and np.all(moved_out[clear] == -np.sign(dh * r_h)[clear])


def test_height_profile_basis():
    h = np.array([3000.0, 5000.0, 7000.0])
    profile = HeightProfile.of(("slope", "offset"), h)
    assert profile.terms == ("offset", "slope") and profile.reference_m == 5000.0
    np.testing.assert_allclose(profile.basis(h) @ np.array([100.0, 35.0]), [30.0, 100.0, 170.0])
    assert HeightProfile.of((), h).basis(h).shape == (3, 0)
