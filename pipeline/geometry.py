"""Plot geometry: radar measurements <-> ECEF, geodetic and local East-North-Up.

Pure, vectorised functions over numpy arrays; nothing here reads a file.
Conventions (README, "Conventions"): WGS-84; slant range is the ECEF distance from
the site; azimuth is clockwise from true north in the site's local ENU frame, in
[0, 360); altitude is height above the ellipsoid.

The ellipsoid transforms (geodetic <-> ECEF) come from PROJ through pyproj. The
rest is rigid rotations, which are a few lines of numpy.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
from pyproj import Transformer

FT_TO_M = 0.3048
_MEAN_EARTH_RADIUS_M = 6_371_008.8

_local = threading.local()  # pyproj transformers are not thread-safe


def _transformers() -> tuple[Transformer, Transformer]:
    if not hasattr(_local, "pair"):
        _local.pair = (
            Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True),
            Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True),
        )
    return _local.pair


def geodetic_to_ecef(lat_deg, lon_deg, height_m) -> np.ndarray:
    """WGS-84 geodetic -> ECEF metres, shape (..., 3)."""
    to_ecef, _ = _transformers()
    x, y, z = to_ecef.transform(
        np.asarray(lon_deg, float), np.asarray(lat_deg, float), np.asarray(height_m, float)
    )
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF metres (..., 3) -> (lat_deg, lon_deg, height_m)."""
    _, to_geo = _transformers()
    ecef = np.asarray(ecef, float)
    lon, lat, h = to_geo.transform(ecef[..., 0], ecef[..., 1], ecef[..., 2])
    return np.asarray(lat), np.asarray(lon), np.asarray(h)


def enu_rotation(lat_deg, lon_deg) -> np.ndarray:
    """Rotation ECEF -> local ENU at (lat, lon): rows are east, north, up. Shape (..., 3, 3)."""
    lat = np.radians(np.asarray(lat_deg, float))
    lon = np.radians(np.asarray(lon_deg, float))
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    zero = np.zeros_like(lat)
    east = np.stack([-sl, cl, zero], axis=-1)
    north = np.stack([-sp * cl, -sp * sl, cp], axis=-1)
    up = np.stack([cp * cl, cp * sl, sp], axis=-1)
    return np.stack([east, north, up], axis=-2)


def enu_up(lat_deg, lon_deg) -> np.ndarray:
    """The up row of ``enu_rotation`` alone (the local vertical in ECEF), shape (..., 3)."""
    lat = np.radians(np.asarray(lat_deg, float))
    lon = np.radians(np.asarray(lon_deg, float))
    sl, cl, sp, cp = np.sin(lon), np.cos(lon), np.sin(lat), np.cos(lat)
    return np.stack([cp * cl, cp * sl, sp], axis=-1)


def _apply(rotation: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    if rotation.ndim == 2:  # one frame for all vectors: a plain matrix product
        return vectors @ rotation.T
    return np.einsum("...ij,...j->...i", rotation, vectors)


def _apply_transposed(rotation: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    if rotation.ndim == 2:
        return vectors @ rotation
    return np.einsum("...ji,...j->...i", rotation, vectors)


@dataclass(frozen=True)
class Frame:
    """A local ENU tangent frame: at a radar site, or at the network reference point."""

    lat_deg: float
    lon_deg: float
    height_m: float = 0.0

    @property
    def origin_ecef(self) -> np.ndarray:
        """The frame's origin in ECEF, metres."""
        return geodetic_to_ecef(self.lat_deg, self.lon_deg, self.height_m)

    @property
    def rotation(self) -> np.ndarray:
        """The rotation ECEF -> local East-North-Up."""
        return enu_rotation(self.lat_deg, self.lon_deg)

    def to_enu(self, ecef) -> np.ndarray:
        """ECEF points (n, 3) in this frame's East-North-Up, metres."""
        return _apply(self.rotation, np.asarray(ecef, float) - self.origin_ecef)

    def from_enu(self, enu) -> np.ndarray:
        """Points in this frame's East-North-Up back to ECEF."""
        return _apply_transposed(self.rotation, np.asarray(enu, float)) + self.origin_ecef


def direction_enu(azimuth_deg, elevation_rad) -> np.ndarray:
    """Unit line-of-sight vector in a site's ENU frame."""
    az = np.radians(azimuth_deg)
    ce = np.cos(elevation_rad)
    return np.stack([ce * np.sin(az), ce * np.cos(az), np.sin(elevation_rad)], axis=-1)


def wrap_azimuth_deg(azimuth_deg) -> np.ndarray:
    """Into [0, 360)."""
    a = np.mod(azimuth_deg, 360.0)
    return np.where(a >= 360.0, a - 360.0, a)


def wrap_difference_deg(delta_deg) -> np.ndarray:
    """Angle difference into (-180, 180]."""
    d = np.mod(np.asarray(delta_deg, float) + 180.0, 360.0) - 180.0
    return np.where(d == -180.0, 180.0, d)


_WGS84_A = 6_378_137.0
_WGS84_E2 = 6.69437999014e-3


def _gaussian_radius(lat_deg):
    """sqrt(M N) of WGS-84 at a latitude: the sphere that best fits the ellipsoid there."""
    s2 = np.sin(np.radians(lat_deg)) ** 2
    return _WGS84_A * np.sqrt(1.0 - _WGS84_E2) / (1.0 - _WGS84_E2 * s2)


def plot_to_ecef(
    site_ecef, site_rotation, range_m, azimuth_deg, height_m, iterations: int = 8
) -> np.ndarray:
    """Target ECEF position from a plot: slant range, azimuth and ellipsoidal height.

    Solves for the elevation so that the point ``site + range * u(azimuth, elevation)``
    has the given height (Newton on the elevation, started from the spherical-earth
    formula). ``site_ecef`` is (n, 3) and ``site_rotation`` (n, 3, 3), or broadcastable.
    Raises ValueError where no elevation reaches the height (range shorter than the
    height difference).
    """
    return plot_to_geodetic(site_ecef, site_rotation, range_m, azimuth_deg, height_m, iterations)[0]


def plot_to_geodetic(
    site_ecef, site_rotation, range_m, azimuth_deg, height_m, iterations: int = 8
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """As ``plot_to_ecef``, with the point's latitude and longitude (degrees): (ecef, lat, lon).

    The same arithmetic as ever, done once: the azimuth's sine and cosine are taken once,
    the Newton step needs only the up row of the local frame, and when the solve has
    converged the last point (and its geodetic position) is the answer, not computed again."""
    range_m = np.asarray(range_m, float)
    height_m = np.asarray(height_m, float)
    site_ecef = np.asarray(site_ecef, float)
    site_lat, _, site_h = ecef_to_geodetic(site_ecef)
    # start from a sphere with the ellipsoid's Gaussian radius of curvature at the site
    radius = _gaussian_radius(site_lat)
    r_site = radius + site_h
    r_target = radius + height_m
    sin_e = (r_target**2 - r_site**2 - range_m**2) / (2.0 * range_m * r_site)
    if np.any(np.abs(sin_e) > 1.0 + 1e-9):
        raise ValueError("a plot's range is shorter than its height difference from the site")
    elevation = np.arcsin(np.clip(sin_e, -1.0, 1.0))
    az = np.radians(azimuth_deg)
    sin_az, cos_az = np.sin(az), np.cos(az)
    for _ in range(iterations):
        ce, se = np.cos(elevation), np.sin(elevation)
        los = _apply_transposed(site_rotation, np.stack([ce * sin_az, ce * cos_az, se], axis=-1))
        point = site_ecef + range_m[..., None] * los
        lat, lon, h = ecef_to_geodetic(point)
        error = h - height_m
        if np.all(np.abs(error) < 1e-5):
            return point, lat, lon
        normal = enu_up(lat, lon)
        d_los = np.stack([-se * sin_az, -se * cos_az, ce], axis=-1)
        dh_de = range_m * np.einsum("...i,...i->...", normal, _apply_transposed(site_rotation, d_los))
        elevation = np.clip(elevation - error / dh_de, -np.pi / 2, np.pi / 2)
    los = _apply_transposed(site_rotation, direction_enu(azimuth_deg, elevation))
    point = site_ecef + range_m[..., None] * los
    lat, lon, _ = ecef_to_geodetic(point)
    return point, lat, lon


def ecef_to_plot(site_ecef, site_rotation, ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Slant range (m), azimuth (deg, [0, 360)) and ellipsoidal height (m) of a point."""
    ecef = np.asarray(ecef, float)
    range_m, azimuth = enu_to_range_azimuth(_apply(site_rotation, ecef - site_ecef))
    _, _, h = ecef_to_geodetic(ecef)
    return range_m, azimuth, h


def enu_to_range_azimuth(enu) -> tuple[np.ndarray, np.ndarray]:
    """Slant range (m) and azimuth (deg, [0, 360)) of points (..., 3) in a site's East-North-Up."""
    enu = np.asarray(enu, float)
    return np.linalg.norm(enu, axis=-1), wrap_azimuth_deg(np.degrees(np.arctan2(enu[..., 0], enu[..., 1])))


def height_slopes(frame: Frame, lat_deg, lon_deg) -> np.ndarray:
    """d(up)/d(east, north) in ``frame`` along the surface of constant height at a point.

    Moving a point horizontally in the frame's tangent plane by (de, dn) at fixed
    ellipsoidal height changes its frame 'up' coordinate by ``slopes @ (de, dn)``
    (to first order; the second-order term is d^2 / (2 R), 2 mm for 160 m).
    """
    normal = _apply(frame.rotation, enu_rotation(lat_deg, lon_deg)[..., 2, :])
    return -normal[..., :2] / normal[..., 2:3]


SOLVE_BLOCK = 1 << 18  # points per block of a large horizontal_to_ecef: its temporaries stay some 50 MB


def horizontal_to_ecef(frame: Frame, east_m, north_m, height_m, iterations: int = 4) -> np.ndarray:
    """ECEF of the point at horizontal (east, north) in ``frame`` with the given ellipsoidal height.

    Newton on the frame's up coordinate until every point's height is within 1e-6 m. More than
    ``SOLVE_BLOCK`` points (1-D) are solved a block at a time with the iterations of the whole
    (the same arithmetic per point: the same bits as solving them at once, in a tenth the memory)."""
    east_m = np.asarray(east_m, float)
    north_m = np.asarray(north_m, float)
    height_m = np.asarray(height_m, float)
    if east_m.ndim == 1 and east_m.size > SOLVE_BLOCK and east_m.shape == north_m.shape == height_m.shape:
        return _horizontal_to_ecef_blocks(frame, east_m, north_m, height_m, iterations)
    r = _MEAN_EARTH_RADIUS_M + frame.height_m
    up = np.sqrt(np.maximum((r + height_m - frame.height_m) ** 2 - east_m**2 - north_m**2, 0.0)) - r
    for _ in range(iterations):
        point = frame.from_enu(np.stack([east_m, north_m, up], axis=-1))
        lat, lon, h = ecef_to_geodetic(point)
        error = h - height_m
        if np.all(np.abs(error) < 1e-6):
            break
        normal_in_frame = _apply(frame.rotation, enu_up(lat, lon))  # the up row alone: no (n, 3, 3) rotations
        up = up - error / normal_in_frame[..., 2]
    return frame.from_enu(np.stack([east_m, north_m, up], axis=-1))


def _horizontal_to_ecef_blocks(frame: Frame, east_m, north_m, height_m, iterations: int) -> np.ndarray:
    """``horizontal_to_ecef`` of many points a block at a time: each iteration's next up is made for
    every block, and taken unless every point had converged (the whole's stopping rule). No block is
    shorter than ``SOLVE_BLOCK`` (the remainder joins the last), as a one-row matrix product is
    computed otherwise."""
    n = east_m.size
    starts = list(range(0, n - SOLVE_BLOCK, SOLVE_BLOCK)) if n % SOLVE_BLOCK else list(range(0, n, SOLVE_BLOCK))
    blocks = [slice(a, b) for a, b in zip(starts, starts[1:] + [n])]
    r = _MEAN_EARTH_RADIUS_M + frame.height_m
    up, next_up = np.empty(n), np.empty(n)
    for b in blocks:
        up[b] = np.sqrt(np.maximum((r + height_m[b] - frame.height_m) ** 2 - east_m[b] ** 2 - north_m[b] ** 2, 0.0)) - r
    for _ in range(iterations):
        converged = True
        for b in blocks:
            lat, lon, h = ecef_to_geodetic(frame.from_enu(np.stack([east_m[b], north_m[b], up[b]], axis=-1)))
            error = h - height_m[b]
            converged = converged and bool(np.all(np.abs(error) < 1e-6))
            next_up[b] = up[b] - error / _apply(frame.rotation, enu_up(lat, lon))[..., 2]
        if converged:
            break
        up, next_up = next_up, up
    out = np.empty((n, 3))
    for b in blocks:
        out[b] = frame.from_enu(np.stack([east_m[b], north_m[b], up[b]], axis=-1))
    return out


def network_frame(site_lats, site_lons) -> Frame:
    """The default network reference point: the mean site position, at height 0.

    The mean of unit vectors, so that it is right across the antimeridian too.
    """
    lat = np.radians(np.asarray(site_lats, float))
    lon = np.radians(np.asarray(site_lons, float))
    v = np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1).mean(0)
    return Frame(
        float(np.degrees(np.arctan2(v[2], np.hypot(v[0], v[1])))),
        float(np.degrees(np.arctan2(v[1], v[0]))),
        0.0,
    )
