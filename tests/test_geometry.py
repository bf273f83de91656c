"""Geometry against closed-form round trips and against pymap3d as an independent oracle."""

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings, strategies as st

from pipeline import geometry as g

SITES = [(0.0, 10.0, 50.0), (45.0, -73.0, 310.0), (70.0, 25.0, 1200.0)]


def _grid():
    rng = np.random.default_rng(7)
    ranges = np.concatenate([[1_000.0, 450_000.0], rng.uniform(1_000, 450_000, 398)])
    heights = rng.uniform(0, 15_000, ranges.size)
    az = np.concatenate([[359.99, 0.0, 0.005, 180.0], rng.uniform(0, 360, ranges.size - 4)])
    return ranges, az, heights


def _placed(site):
    """The site's frame, the grid's geometrically possible plots (range above the height difference), their ECEF."""
    lat0, lon0, h0 = site
    frame = g.Frame(lat0, lon0, h0)
    ranges, az, heights = _grid()
    ok = ranges > np.abs(heights - h0) + 1.0
    ranges, az, heights = ranges[ok], az[ok], heights[ok]
    return frame, ranges, az, heights, g.plot_to_ecef(frame.origin_ecef, frame.rotation, ranges, az, heights)


@pytest.mark.parametrize("site", SITES)
def test_plot_round_trip_within_1mm_and_1e7_deg(site):
    frame, ranges, az, heights, ecef = _placed(site)
    r2, az2, h2 = g.ecef_to_plot(frame.origin_ecef, frame.rotation, ecef)
    assert np.max(np.abs(r2 - ranges)) < 1e-3
    assert np.max(np.abs(g.wrap_difference_deg(az2 - az))) < 1e-7
    assert np.max(np.abs(h2 - heights)) < 1e-3
    assert np.all((az2 >= 0) & (az2 < 360))


@pytest.mark.parametrize("site", SITES)
def test_plot_to_position_matches_pymap3d(site):
    lat0, lon0, h0 = site
    frame, ranges, az, heights, ecef = _placed(site)
    lat, lon, h = g.ecef_to_geodetic(ecef)
    # oracle: pymap3d's own slant range and azimuth of that geodetic point from the site
    az_o, _el_o, range_o = pymap3d.geodetic2aer(lat, lon, h, lat0, lon0, h0)
    assert np.max(np.abs(range_o - ranges)) < 1e-3
    assert np.max(np.abs(g.wrap_difference_deg(az_o - az))) < 1e-7
    # and back: pymap3d's geodetic point for our (az, el, range) is ours
    x, y, z = pymap3d.geodetic2ecef(lat, lon, h)
    assert np.max(np.linalg.norm(np.stack([x, y, z], -1) - ecef, axis=-1)) < 1e-3


def test_frame_round_trip_and_oracle():
    frame = g.Frame(56.92, 59.32, 0.0)
    rng = np.random.default_rng(1)
    enu = rng.uniform(-400e3, 400e3, (200, 3))
    ecef = frame.from_enu(enu)
    assert np.max(np.abs(frame.to_enu(ecef) - enu)) < 1e-6
    e, n, u = pymap3d.ecef2enu(ecef[:, 0], ecef[:, 1], ecef[:, 2], 56.92, 59.32, 0.0)
    assert np.max(np.abs(np.stack([e, n, u], -1) - enu)) < 1e-6


def test_horizontal_to_ecef_keeps_height_and_horizontal_position():
    frame = g.Frame(45.0, 5.0, 0.0)
    rng = np.random.default_rng(2)
    east, north = rng.uniform(-300e3, 300e3, (2, 300))
    h = rng.uniform(0, 15_000, 300)
    ecef = g.horizontal_to_ecef(frame, east, north, h)
    _, _, h2 = g.ecef_to_geodetic(ecef)
    enu = frame.to_enu(ecef)
    assert np.max(np.abs(h2 - h)) < 1e-4
    assert np.max(np.abs(enu[:, 0] - east)) < 1e-6 and np.max(np.abs(enu[:, 1] - north)) < 1e-6


def test_height_slopes_match_finite_differences():
    frame = g.Frame(45.0, 5.0, 0.0)
    east, north, h = np.array([150e3, -80e3]), np.array([-120e3, 200e3]), np.array([9000.0, 3000.0])
    lat, lon, _ = g.ecef_to_geodetic(g.horizontal_to_ecef(frame, east, north, h))
    slopes = g.height_slopes(frame, lat, lon)
    step = 10.0
    up0 = frame.to_enu(g.horizontal_to_ecef(frame, east, north, h))[:, 2]
    up_e = frame.to_enu(g.horizontal_to_ecef(frame, east + step, north, h))[:, 2]
    up_n = frame.to_enu(g.horizontal_to_ecef(frame, east, north + step, h))[:, 2]
    fd = np.stack([(up_e - up0) / step, (up_n - up0) / step], -1)
    assert np.max(np.abs(fd - slopes)) < 1e-5  # second-order term: step / (2 R) ~ 1e-6


def test_impossible_plot_is_refused():
    frame = g.Frame(45.0, 5.0, 0.0)
    with pytest.raises(ValueError, match="shorter than its height"):
        g.plot_to_ecef(frame.origin_ecef, frame.rotation, np.array([1000.0]), np.array([10.0]), np.array([5000.0]))


def test_wraps():
    assert g.wrap_difference_deg(359.99 - 0.01) == pytest.approx(-0.02)
    assert g.wrap_difference_deg(-180.0) == 180.0
    assert g.wrap_azimuth_deg(-1e-15) < 360.0


@settings(max_examples=60, deadline=None)
@given(
    lat=st.floats(-85, 85),
    lon=st.floats(-180, 180),
    rng_km=st.floats(1, 450),
    az=st.floats(0, 359.9999999),
    h=st.floats(0, 15_000),
)
def test_round_trip_property(lat, lon, rng_km, az, h):
    frame = g.Frame(lat, lon, 0.0)
    range_m = rng_km * 1000.0
    if range_m <= h + 1.0:
        return
    ecef = g.plot_to_ecef(frame.origin_ecef, frame.rotation, np.array([range_m]), np.array([az]), np.array([h]))
    r2, az2, h2 = g.ecef_to_plot(frame.origin_ecef, frame.rotation, ecef)
    assert abs(r2[0] - range_m) < 1e-3
    assert abs(g.wrap_difference_deg(az2[0] - az)) < 1e-7
    assert abs(h2[0] - h) < 1e-3


def test_horizontal_to_ecef_in_blocks_gives_the_bits_of_the_whole(monkeypatch):
    # 10-300 km out the Newton stops after one step; the last 1,003 points, 1,000-1,200 km out, need
    # two, which the whole then takes for every point: blocks solved on their own would differ
    rng = np.random.default_rng(3)
    frame = g.Frame(57.0, 60.5, 0.0)
    distance = np.r_[rng.uniform(1e4, 3e5, 4_000), rng.uniform(1e6, 1.2e6, 1_003)]
    bearing = rng.uniform(0, 2 * np.pi, distance.size)
    east, north, h = distance * np.sin(bearing), distance * np.cos(bearing), rng.uniform(0.0, 20_000.0, distance.size)
    whole = g.horizontal_to_ecef(frame, east, north, h)
    own = g.horizontal_to_ecef(frame, east[:1000], north[:1000], h[:1000])
    assert not np.array_equal(own, whole[:1000])  # a block alone stops a step earlier
    monkeypatch.setattr(g, "SOLVE_BLOCK", 1_000)  # five blocks, the last of 1,003 points
    blocks = g.horizontal_to_ecef(frame, east, north, h)
    assert np.array_equal(blocks, whole)
    _, _, back = g.ecef_to_geodetic(blocks)
    assert np.abs(back - h).max() < 1e-6
