"""The measurement model in the network frame: a horizontal position -> (range, azimuth).

A target at horizontal network-frame position ``x`` (east, north) with a known
ellipsoidal height sits at 3-D position ``(x, up(x))``; near a plot's measured
position ``m`` the surface of constant height is ``up(x) = up_m + slopes . (x - m)``
(error d^2 / 2R: 2 mm at 160 m). Sites are rigid transforms of the frame, so range
and azimuth are exact functions of ``x`` with closed-form Jacobians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import Frame, ecef_to_geodetic, height_slopes, horizontal_to_ecef, wrap_difference_deg
from pipeline.sites import Site

RAD_TO_DEG = 180.0 / np.pi
PSR_SUFFIX = ":psr"  # the PSR sensor of a PSR + SSR radar, as a radar of its own (never a site id: ids have no ':')


@dataclass(frozen=True)
class NetworkGeometry:
    """Sites in the network frame: positions (m, 3) and rotations network-ENU -> site-ENU (m, 3, 3)."""

    radars: tuple[str, ...]
    position: np.ndarray
    rotation: np.ndarray
    sigma_range_m: np.ndarray
    sigma_azimuth_deg: np.ndarray
    rotation_s: np.ndarray
    geometric_heights: np.ndarray  # bool per radar: its plots' altitudes are true heights (no height unknowns)
    combined_as_psr: bool = False  # with PSR sensors (``with_psr``): combined plots count as PSR

    @classmethod
    def from_sites(cls, sites: list[Site], frame: Frame) -> "NetworkGeometry":
        """The sites' positions and rotations in the network frame, with their noise sigmas and
        rotation periods."""
        positions = np.stack([frame.to_enu(s.frame.origin_ecef) for s in sites])
        rotations = np.stack([s.frame.rotation @ frame.rotation.T for s in sites])
        return cls(
            tuple(s.id for s in sites),
            positions,
            rotations,
            np.array([s.sigma_range_m for s in sites]),
            np.array([s.sigma_azimuth_deg for s in sites]),
            np.array([s.rotation_s for s in sites]),
            np.array([s.altitude_reference == "geometric" for s in sites]),
        )

    def with_psr(self, radars, combined_as_psr: bool = False) -> "NetworkGeometry":
        """The geometry with the PSR sensor of each of ``radars`` as a radar of its own,
        ``<radar>:psr`` (the same site), so that its PSR plots get constants of their own."""
        extra = [self.radars.index(r) for r in radars]
        if not extra:
            return self
        pick = np.r_[np.arange(len(self.radars)), extra]
        return NetworkGeometry(
            self.radars + tuple(f"{r}{PSR_SUFFIX}" for r in radars), self.position[pick], self.rotation[pick],
            self.sigma_range_m[pick], self.sigma_azimuth_deg[pick], self.rotation_s[pick],
            self.geometric_heights[pick], combined_as_psr,
        )

    def plot_radars(self, radar_ids, sensors=None) -> np.ndarray:
        """Radar indices of plots: a PSR plot (``sensors``: 'psr', or 'combined' when combined plots
        count as PSR) of a radar with a PSR sensor of its own (``with_psr``) gets that sensor's index."""
        idx = self.index(radar_ids)
        if sensors is None or not any(r.endswith(PSR_SUFFIX) for r in self.radars):
            return idx
        psr_kinds = ("psr", "combined") if self.combined_as_psr else ("psr",)
        lookup = {r[: -len(PSR_SUFFIX)]: i for i, r in enumerate(self.radars) if r.endswith(PSR_SUFFIX)}
        for k, (radar, sensor) in enumerate(zip(radar_ids, sensors)):
            if sensor in psr_kinds and radar in lookup:
                idx[k] = lookup[radar]
        return idx

    def index(self, radar_ids) -> np.ndarray:
        """Radar indices of radar ids."""
        lookup = {r: i for i, r in enumerate(self.radars)}
        return np.array([lookup[r] for r in radar_ids], dtype=np.int64)


@dataclass(frozen=True)
class PlotPoints:
    """What the model needs of each plot besides the trajectory."""

    radar: np.ndarray  # index into NetworkGeometry
    measured_xy: np.ndarray  # (n, 2) measured horizontal position, network frame
    measured_up: np.ndarray  # (n,)
    slopes: np.ndarray  # (n, 2) d(up)/d(east, north) at constant height


def plot_points(frame: Frame, radar_index, east, north, up, lat_deg, lon_deg) -> PlotPoints:
    """PlotPoints of plots from their radar index, network-frame position (east, north, up) and
    geodetic position."""
    return PlotPoints(
        np.asarray(radar_index),
        np.stack([east, north], axis=-1),
        np.asarray(up, float),
        height_slopes(frame, lat_deg, lon_deg),
    )


def predict(geom: NetworkGeometry, pts: PlotPoints, xy: np.ndarray, dh: np.ndarray | None = None,
            with_height: bool = False):
    """Range (m), azimuth (deg, unwrapped) and their Jacobians d/d(east, north): (n,), (n,), (n, 2), (n, 2).

    ``dh`` (n,): the target's true height minus the one its plot was placed at (metres, along
    the local vertical): the surface of constant height moves up by ``dh * sqrt(1 + |slopes|^2)``
    in the network frame. ``with_height``: also d(range)/d(dh) and d(azimuth)/d(dh), (n,) each;
    a metre of height moves the slant range by about sin(elevation) and the azimuth hardly.
    """
    up = pts.measured_up + np.einsum("ij,ij->i", pts.slopes, xy - pts.measured_xy)
    k = np.sqrt(1.0 + np.einsum("ij,ij->i", pts.slopes, pts.slopes)) if (dh is not None or with_height) else None
    if dh is not None:
        up = up + dh * k
    xyz = np.concatenate([xy, up[:, None]], axis=1)
    rot = geom.rotation[pts.radar]
    d = np.einsum("nij,nj->ni", rot, xyz - geom.position[pts.radar])
    rho = np.linalg.norm(d, axis=1)
    ground2 = d[:, 0] ** 2 + d[:, 1] ** 2
    az = np.degrees(np.arctan2(d[:, 0], d[:, 1]))
    # d(site-ENU)/d(xy) = rot @ T with T = [[1, 0], [0, 1], slopes]
    m = rot[:, :, :2] + rot[:, :, 2:3] * pts.slopes[:, None, :]
    d_rho = np.einsum("ni,nij->nj", d / rho[:, None], m)
    grad_az = np.stack([d[:, 1], -d[:, 0], np.zeros_like(rho)], axis=1) / ground2[:, None]
    d_az = RAD_TO_DEG * np.einsum("ni,nij->nj", grad_az, m)
    if not with_height:
        return rho, az, d_rho, d_az
    up_dir = rot[:, :, 2] * k[:, None]  # d(site-ENU)/d(dh)
    return (rho, az, d_rho, d_az, np.einsum("ni,ni->n", d / rho[:, None], up_dir),
            RAD_TO_DEG * np.einsum("ni,ni->n", grad_az, up_dir))


def raised(geom: NetworkGeometry, pts: PlotPoints, dh: np.ndarray, iterations: int = 3,
           compiled: bool = True) -> PlotPoints:
    """The plots placed again at true heights ``dh`` above the heights they were placed at: the same
    slant range and azimuth, so the horizontal position moves (towards the radar as the height
    rises, by about dh tan(elevation)). Newton on (range, azimuth): three steps leave below a
    centimetre where the first (linear) one leaves metres, at steep elevations near the radar.
    ``compiled``: the Newton in a compiled loop over the plots (``encounter_kernels.raised_xy``,
    ~1e-9 m from this numpy path, the reference it is tested against)."""
    if compiled:
        from pipeline.estimators import encounter_kernels as kernels

        c = np.ascontiguousarray
        xy = kernels.raised_xy(c(pts.measured_xy, float), c(pts.measured_up, float), c(pts.slopes, float),
                               c(pts.radar, np.int64), c(geom.position, float), c(geom.rotation, float),
                               c(np.broadcast_to(dh, pts.radar.shape), float), iterations)
    else:
        rho0, az0, _, _ = predict(geom, pts, pts.measured_xy)
        xy = pts.measured_xy.copy()
        for _ in range(iterations):
            rho, az, d_rho, d_az = predict(geom, pts, xy, dh)
            miss = np.stack([rho0 - rho, wrap_difference_deg(az0 - az)], axis=1)
            xy = xy + np.linalg.solve(np.stack([d_rho, d_az], axis=1), miss[:, :, None])[:, :, 0]
    k = np.sqrt(1.0 + np.einsum("ij,ij->i", pts.slopes, pts.slopes))
    up = pts.measured_up + dh * k + np.einsum("ij,ij->i", pts.slopes, xy - pts.measured_xy)
    return PlotPoints(pts.radar, xy, up, pts.slopes)


def position_information(geom: NetworkGeometry, pts: PlotPoints) -> np.ndarray:
    """Per plot, the 2x2 information (inverse covariance) of its measured horizontal position."""
    _, _, d_rho, d_az = predict(geom, pts, pts.measured_xy)
    J = np.stack([d_rho, d_az], axis=1)  # d(range, azimuth)/d(east, north)
    r_inv = np.stack([1.0 / geom.sigma_range_m[pts.radar] ** 2, 1.0 / geom.sigma_azimuth_deg[pts.radar] ** 2], axis=1)
    return np.einsum("pki,pk,pkj->pij", J, r_inv, J)


@dataclass(frozen=True)
class LocalView:
    """How radars see given network-frame points at given ellipsoidal heights (the cell-centre
    geometry of the bias fields): geodetic position, range and azimuth, and their Jacobians
    d(range, azimuth)/d(east, north), (n, 2) each."""

    lat_deg: np.ndarray
    lon_deg: np.ndarray
    range_m: np.ndarray
    azimuth_deg: np.ndarray
    d_range: np.ndarray
    d_azimuth: np.ndarray

    @property
    def jacobian(self) -> np.ndarray:
        """(n, 2, 2): rows d(range)/d(east, north) and d(azimuth)/d(east, north)."""
        return np.stack([self.d_range, self.d_azimuth], axis=1)


def local_view(geom: NetworkGeometry, frame: Frame, radar_index, east_m, north_m, height_m) -> LocalView:
    """Radar ``radar_index[k]``'s view of the point (east_m[k], north_m[k]) at height height_m[k]."""
    east, north = np.asarray(east_m, float), np.asarray(north_m, float)
    ecef = horizontal_to_ecef(frame, east, north, height_m)
    lat, lon, _ = ecef_to_geodetic(ecef)
    pts = plot_points(frame, np.asarray(radar_index), east, north, frame.to_enu(ecef)[:, 2], lat, lon)
    rho, az, d_rho, d_az = predict(geom, pts, pts.measured_xy)
    return LocalView(lat, lon, rho, az, d_rho, d_az)


def term_jacobian(range_m: np.ndarray, terms: tuple[str, ...]) -> np.ndarray:
    """(n, 2, n_terms): d(range bias m, azimuth bias deg)/d(constants ``terms``) at slant ranges
    ``range_m``: ``range`` (m) and ``azimuth`` (deg) one to one, ``gain`` (ppm) range x 1e-6, ``time``
    nothing (a time bias moves a plot along its aircraft's track: no fixed local bias)."""
    unknown = set(terms) - {"range", "azimuth", "gain", "time"}
    if unknown:
        raise ValueError(f"unknown term(s) {', '.join(sorted(unknown))}: use range, gain, azimuth, time")
    rho = np.asarray(range_m, float)
    J = np.zeros((rho.size, 2, len(terms)))
    for j, term in enumerate(terms):
        if term == "range":
            J[:, 0, j] = 1.0
        elif term == "gain":
            J[:, 0, j] = rho * 1e-6
        elif term == "azimuth":
            J[:, 1, j] = 1.0
    return J


def constant_shift_map(view: LocalView, terms: tuple[str, ...]) -> np.ndarray:
    """(n, 2, n_terms): how a radar's constants ``terms`` move its measured horizontal position
    (east, north) at the view's points: the inverse of the view's Jacobian times ``term_jacobian``
    (a range bias of 1 m moves it 1 m away from the radar along the ground, over the cosine of the
    elevation; an azimuth bias of 1 deg moves it clockwise by range x pi / 180)."""
    return np.einsum("kij,kjt->kit", np.linalg.inv(view.jacobian), term_jacobian(view.range_m, terms))
