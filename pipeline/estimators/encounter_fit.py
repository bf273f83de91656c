"""One encounter: the trajectory and the radars' bias constants, by Gauss-Newton.

Unknowns: the horizontal trajectory (``trajectory.Spline``: a uniform cubic B-spline in
time, 2 coefficients per knot) and the bias constants of the radars in the encounter. For given biases the
trajectory is fitted (robust Gauss-Newton, a roughness penalty standing for the limits
on acceleration); then the trajectory is eliminated by the Schur complement, leaving
the encounter's reduced normal equations for the biases: information ``S`` and
gradient ``g`` (``S db = g`` is this encounter's Gauss-Newton step for the biases).

The trajectory block is banded (each plot touches 4 consecutive knots: half-bandwidth
7 in interleaved east/north order), so the elimination is a banded Cholesky: O(plots).
The Gauss-Newton runs in compiled loops (``encounter_kernels``); ``EncounterModel``'s numpy
methods are the same maths written plainly, the reference those loops are tested against.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.linalg import solveh_banded

from pipeline.estimators.measurement import NetworkGeometry, PlotPoints, predict, raised
from pipeline.estimators.trajectory import BAND, HeightProfile, Spline, band_accumulate, scatter_rows
from pipeline.geometry import wrap_difference_deg
from pipeline.met import MetTable, prior_offsets_m, read_met

TERMS = ("range", "gain", "azimuth", "time")  # canonical order of the constants per radar


@dataclass(frozen=True)
class FitSettings:
    """How one encounter is fitted: the terms, the trajectory's knots and roughness, the robust
    loss, the weak priors of its own estimate and the speed limit."""
    terms: tuple[str, ...]
    knot_spacing_s: float
    sigma_acceleration_mps2: float
    huber_threshold: float
    reject_sd: float | None  # residuals beyond this (normalised) drop the plot; None: no rejection
    trajectory_iterations: int
    prior_sd: dict[str, float]  # weak prior per term, for each encounter's own estimate
    max_speed_mps: float
    height_terms: tuple[str, ...] = ()  # the encounter's height unknowns (trajectory.HEIGHT_TERMS); () trusts the reports
    prior_height_sd: dict[str, float] = field(default_factory=dict)  # their prior sd (offset m, slope m per km)
    met: MetTable | None = None  # the day's weather: the prior mean of the height unknowns (None: 0)
    compiled: bool = True  # the Gauss-Newton in compiled loops (encounter_kernels); False: plain numpy

    @classmethod
    def from_config(cls, parametric, heights, terms: tuple[str, ...], reject: bool) -> "FitSettings":
        """From the ``[parametric]`` and ``[heights]`` sections; ``reject``: leave out gross outliers."""
        c = parametric
        return cls(
            terms=terms,
            knot_spacing_s=c.knot_spacing_s,
            sigma_acceleration_mps2=c.sigma_acceleration_mps2,
            huber_threshold=c.huber_threshold,
            reject_sd=c.reject_sd if reject else None,
            trajectory_iterations=c.trajectory_iterations,
            prior_sd={
                "range": c.prior_range_bias_m, "gain": c.prior_range_gain_ppm,
                "azimuth": c.prior_azimuth_bias_deg, "time": c.prior_time_bias_s,
            },
            max_speed_mps=c.max_speed_mps,
            height_terms=heights.term_tuple,
            prior_height_sd={"offset": heights.prior_offset_m, "slope": heights.prior_slope_m_per_km},
            met=read_met(heights.met_file, heights.met_length_km, heights.met_hours)
            if heights.met_file and heights.term_tuple else None,
            compiled=c.compiled_fits,
        )


@dataclass(frozen=True)
class EncounterData:
    """One encounter's plots in time order: measured time, range, azimuth, the plot points (radar
    index, measured position, height surface), the reported heights and the plot ids."""
    encounter_id: str
    time_s: np.ndarray  # measured plot times
    range_m: np.ndarray
    azimuth_deg: np.ndarray
    points: PlotPoints  # radar index, measured position, height surface
    height_m: np.ndarray | None = None  # reported height of each plot
    lat_lon_deg: tuple[float, float] | None = None  # mean position (for the weather prior)
    plot_id: np.ndarray | None = None  # each plot's id (which plot another table's row is: the segment plots)

    @property
    def n_plots(self) -> int:
        """Number of plots."""
        return self.time_s.size


@dataclass
class EncounterResult:
    """One encounter's reduced normal equations for the biases (S, g over global parameters
    ``params``), its own estimate's covariance, and fit statistics."""
    encounter_id: str
    radars: np.ndarray  # global radar indices taking part
    params: np.ndarray  # global parameter indices of S and g
    S: np.ndarray
    g: np.ndarray
    own_cov: np.ndarray  # (S + prior)^-1
    rss: float  # weighted sum of squared normalised residuals, trajectory re-optimised (quadratic model)
    n_residuals: int  # residuals with non-zero weight
    n_trajectory: int  # trajectory unknowns
    cost: float = 0.0  # robust (Huber) cost at the fitted trajectory; a rejected plot counts as at reject_sd
    n_plots_by_radar: dict[int, int] = field(default_factory=dict)
    n_rejected: int = 0
    max_speed_mps: float = 0.0
    height: np.ndarray = field(default_factory=lambda: np.zeros(0))  # height unknowns fitted at the biases b
    height_gain: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # d(height)/d(b local): height(b + db) = height - gain db
    height_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))  # their covariance given b (unscaled)
    height_reference_m: float = 0.0  # the encounter's mean reported height (the slope's origin)
    rss_by_radar: dict[int, float] = field(default_factory=dict)  # sum of weighted squared normalised residuals
    height_own: np.ndarray = field(default_factory=lambda: np.zeros(0))  # height unknowns with this encounter's own biases free


def height_basis(profile: HeightProfile, height_m: np.ndarray, geom: NetworkGeometry, radar: np.ndarray) -> np.ndarray:
    """(n_plots, n_unknowns): d(true height)/d(height unknowns) of plots reported at ``height_m`` by
    radars ``radar``; zero rows for a site whose altitudes are geometric (its plots have their true height)."""
    pressure = ~geom.geometric_heights[radar]
    return profile.basis(height_m) * pressure[:, None]


class EncounterModel:
    """The measurement model of one encounter at given biases, with its derivatives."""

    def __init__(self, data: EncounterData, geom: NetworkGeometry, settings: FitSettings):
        self.data, self.geom, self.settings = data, geom, settings
        self.radars = np.unique(data.points.radar)
        self.local_radar = np.searchsorted(self.radars, data.points.radar)
        nt = len(settings.terms)
        self.params = (self.radars[:, None] * nt + np.arange(nt)[None, :]).ravel()
        self.nb = self.params.size
        margin = 3.0 * settings.prior_sd.get("time", 0.0) if "time" in settings.terms else 0.0
        self.spline = Spline(float(data.time_s.min()), float(data.time_s.max()), settings.knot_spacing_s, margin)
        self.nc = 2 * self.spline.n_coef
        self.penalty_scale = 1.0 / (settings.knot_spacing_s**2 * settings.sigma_acceleration_mps2)
        self.sigma_r = geom.sigma_range_m[data.points.radar]
        self.sigma_a = geom.sigma_azimuth_deg[data.points.radar]
        self.heights = HeightProfile.of(settings.height_terms, data.height_m)
        self.nh = self.heights.n
        # a plot from a site whose altitudes are geometric has its true height: no correction
        self.height_basis = height_basis(self.heights, data.height_m, geom, data.points.radar)
        self.height_prior = np.array([1.0 / settings.prior_height_sd[t] ** 2 for t in self.heights.terms])
        self.height_prior_mean = self._height_prior_mean()

    @cached_property
    def penalty(self) -> np.ndarray:
        """The upper band of the roughness penalty (built on first use: the compiled path adds it itself)."""
        return self.spline.penalty_band(self.penalty_scale)

    def compiled_fit(self, b_local: np.ndarray, linearized: bool):
        """``fit_encounter``'s Gauss-Newton and spline elimination in compiled loops
        (``encounter_kernels``, a few calls per encounter): residuals e and weights w (n, 2), the
        reduced S and g over the heights and biases, rss, the largest speed and the height unknowns."""
        from pipeline.estimators import encounter_kernels as kernels

        d, geom, s, radars = self.data, self.geom, self.settings, self.radars
        c = np.ascontiguousarray
        sig_r, sig_a = c(geom.sigma_range_m[radars], float), c(geom.sigma_azimuth_deg[radars], float)
        b_local = c(b_local, float)
        codes = np.array([kernels.TERM_CODES[t] for t in s.terms], np.int64)
        time_bias = b_local.reshape(-1, len(s.terms))[:, s.terms.index("time")].copy() if "time" in s.terms \
            else np.zeros(radars.size)
        t, mxy, lr = c(d.time_s, float), c(d.points.measured_xy, float), c(self.local_radar, np.int64)
        spline = (float(self.spline.t0), float(self.spline.h), int(self.spline.k), int(self.spline.n_coef),
                  float(self.penalty_scale))
        pos, rot = c(geom.position[radars], float), c(geom.rotation[radars], float)
        coef = kernels.initial_trajectory(t, mxy, self._compiled_corrected_xy(b_local, pos, rot), lr, sig_r, sig_a,
                                          time_bias, *spline)
        hpar = c(self.height_prior_mean, float).copy()
        fixed = (t, c(d.range_m, float), c(d.azimuth_deg, float), lr, mxy, c(d.points.measured_up, float),
                 c(d.points.slopes, float), c(self.height_basis, float), pos, rot, sig_r, sig_a, b_local, codes)
        prior = (c(self.height_prior, float), c(self.height_prior_mean, float))
        robust = not linearized
        loss = (float(s.huber_threshold), -1.0 if s.reject_sd is None else float(s.reject_sd), robust)
        for _ in range(0 if linearized else s.trajectory_iterations):
            _, _, ab, g_c, h_ch, h_hh, g_h, _ = kernels.normal_equations(*fixed, coef, hpar, *prior, *spline, *loss, False)
            coef, hpar = kernels.trajectory_update(ab, g_c, h_ch, h_hh, g_h, coef, hpar)
        e, w, ab, g_c, h_cx, h_xx, g_x, max_speed = kernels.normal_equations(*fixed, coef, hpar, *prior, *spline, *loss, True)
        S, g, rss = kernels.eliminate_spline(e, w, ab, g_c, h_cx, h_xx, g_x)
        return e, w, S, g, rss, max_speed, hpar

    def _compiled_corrected_xy(self, b_local: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """``corrected_xy`` in compiled loops (``pos``, ``rot``: per local radar)."""
        from pipeline.estimators import encounter_kernels as kernels

        pts, terms = self.data.points, self.settings.terms
        per_radar = b_local.reshape(-1, len(terms))

        def term(name, default):
            return np.ascontiguousarray(per_radar[:, terms.index(name)], float) if name in terms \
                else np.full(self.radars.size, default)

        r_b, a_b, gain = term("range", 0.0), term("azimuth", 0.0), 1.0 + term("gain", 0.0) * 1e-6
        if not (np.any(r_b) or np.any(a_b) or np.any(gain != 1.0)):
            return np.ascontiguousarray(pts.measured_xy, float)
        c = np.ascontiguousarray
        return kernels.corrected_xy(c(pts.measured_xy, float), c(pts.measured_up, float), c(pts.slopes, float),
                                    c(self.local_radar, np.int64), pos, rot, r_b, gain, a_b, 3)

    def _height_prior_mean(self) -> np.ndarray:
        """The prior mean of the height unknowns: what the day's weather predicts at each plot
        (``pipeline.met``), projected on the unknowns; 0 (the standard atmosphere) without it."""
        d, met = self.data, self.settings.met
        if not self.nh or met is None or d.lat_lon_deg is None:
            return np.zeros(self.nh)
        offsets = prior_offsets_m(met, d.time_s, *d.lat_lon_deg, d.height_m)
        if offsets is None:
            return np.zeros(self.nh)
        return np.linalg.lstsq(self.heights.basis(d.height_m), offsets, rcond=None)[0]

    def term_values(self, b_local: np.ndarray, term: str) -> np.ndarray:
        """Per-plot value of one bias term (0 if the term is not estimated)."""
        if term not in self.settings.terms:
            return np.zeros(self.data.n_plots)
        nt = len(self.settings.terms)
        return b_local.reshape(-1, nt)[self.local_radar, self.settings.terms.index(term)]

    def height_change(self, hpar: np.ndarray) -> np.ndarray:
        """Per plot, its true height minus its reported one at height unknowns ``hpar``."""
        return self.height_basis @ hpar

    def evaluate(self, coef: np.ndarray, hpar: np.ndarray, b_local: np.ndarray, with_bias: bool = True):
        """Normalised residuals (n, 2), Jacobians wrt the spline (n, 2, 8) and wrt the border: the
        height unknowns and (``with_bias``) the biases, (n, 2, nh [+ nb]); spline column base, velocity."""
        d = self.data
        s = d.time_s - self.term_values(b_local, "time")
        base_idx, basis, dbasis = self.spline.basis(s)
        c = coef.reshape(-1, 2)
        window = c[base_idx[:, None] + np.arange(4)[None, :]]  # (n, 4, 2)
        xy = np.einsum("nk,nkd->nd", basis, window)
        velocity = np.einsum("nk,nkd->nd", dbasis, window)
        if self.nh:
            rho, az, d_rho, d_az, r_h, a_h = predict(self.geom, d.points, xy, self.height_change(hpar), with_height=True)
        else:
            rho, az, d_rho, d_az = predict(self.geom, d.points, xy)
        gain = 1.0 + self.term_values(b_local, "gain") * 1e-6
        pred_r = rho * gain + self.term_values(b_local, "range")
        pred_a = az + self.term_values(b_local, "azimuth")
        e = np.stack(
            [(d.range_m - pred_r) / self.sigma_r, wrap_difference_deg(d.azimuth_deg - pred_a) / self.sigma_a], axis=1
        )
        jx = np.stack([d_rho * (gain / self.sigma_r)[:, None], d_az / self.sigma_a[:, None]], axis=1)  # (n, 2, 2)
        jc = (jx[:, :, None, :] * basis[:, None, :, None]).reshape(-1, 2, 8)  # column 2k + d
        jh = np.zeros((d.n_plots, 2, 0))
        if self.nh:
            jh = np.stack([r_h * gain / self.sigma_r, a_h / self.sigma_a], axis=1)[:, :, None] * self.height_basis[:, None, :]
        if not with_bias:
            return e, jc, jh, 2 * base_idx, velocity
        jb = np.zeros((d.n_plots, 2, self.nb))
        nt = len(self.settings.terms)
        rows = np.arange(d.n_plots)
        for t_idx, term in enumerate(self.settings.terms):
            col = self.local_radar * nt + t_idx
            if term == "range":
                jb[rows, 0, col] = 1.0 / self.sigma_r
            elif term == "gain":
                jb[rows, 0, col] = rho * 1e-6 / self.sigma_r
            elif term == "azimuth":
                jb[rows, 1, col] = 1.0 / self.sigma_a
            elif term == "time":
                jb[rows, :, col] = -np.einsum("nrd,nd->nr", jx, velocity)
        border = np.concatenate([jh, jb], axis=2) if self.nh else jb
        return e, jc, border, 2 * base_idx, velocity

    def weights(self, e: np.ndarray) -> np.ndarray:
        """Huber weights per residual; a plot with any residual beyond reject_sd gets weight 0."""
        k = self.settings.huber_threshold
        a = np.abs(e)
        w = np.where(a <= k, 1.0, k / np.maximum(a, 1e-300))
        if self.settings.reject_sd is not None:
            w[(a > self.settings.reject_sd).any(axis=1)] = 0.0
        return w

    def initial_trajectory(self, b_local: np.ndarray) -> np.ndarray:
        """Least-squares spline through the positions corrected by the biases (the linearisation
        point): with biases of a degree the measured positions lie kilometres (many sds) apart
        between radars, and a robust fit started there would reject most plots as gross outliers."""
        return solveh_banded(*self.initial_equations(b_local), lower=False)

    def initial_equations(self, b_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``initial_trajectory``'s normal equations: the upper band and the right-hand side."""
        d = self.data
        s = d.time_s - self.term_values(b_local, "time")
        base_idx, basis, _ = self.spline.basis(s)
        xy = self.corrected_xy(b_local)
        sigma = np.hypot(self.sigma_r, np.radians(self.sigma_a) * np.linalg.norm(d.points.measured_xy, axis=1))
        jac = (np.eye(2)[None, :, None, :] * basis[:, None, :, None]).reshape(-1, 2, 8) / sigma[:, None, None]
        w = np.ones((d.n_plots, 2))
        ab = band_accumulate(self.nc, 2 * base_idx, jac, w) + self.penalty
        rhs = scatter_rows(self.nc, 2 * base_idx, np.einsum("prc,pr->pc", jac, xy / sigma[:, None]))
        return ab, rhs

    def corrected_xy(self, b_local: np.ndarray, iterations: int = 3) -> np.ndarray:
        """Each plot's position with its radar's range, gain and azimuth biases taken out (Newton on
        range and azimuth, as ``measurement.raised``); the measured positions when they are all 0."""
        pts = self.data.points
        r_b, a_b = self.term_values(b_local, "range"), self.term_values(b_local, "azimuth")
        gain = 1.0 + self.term_values(b_local, "gain") * 1e-6
        if not (np.any(r_b) or np.any(a_b) or np.any(gain != 1.0)):
            return pts.measured_xy
        rho0, az0, _, _ = predict(self.geom, pts, pts.measured_xy)
        target_r, target_a = (rho0 - r_b) / gain, az0 - a_b
        xy = pts.measured_xy.copy()
        for _ in range(iterations):
            rho, az, d_rho, d_az = predict(self.geom, pts, xy)
            miss = np.stack([target_r - rho, wrap_difference_deg(target_a - az)], axis=1)
            xy = xy + np.linalg.solve(np.stack([d_rho, d_az], axis=1), miss[:, :, None])[:, :, 0]
        return xy

    def normal_equations(self, coef: np.ndarray, hpar: np.ndarray, b_local: np.ndarray, robust: bool = True,
                         with_bias: bool = True):
        """Residuals, robust weights, the banded spline block and its gradient, the spline-border block,
        the border block and the border gradient (border: the height unknowns, then with ``with_bias``
        the biases; the height prior included), and the velocity."""
        e, jc, jx, base, velocity = self.evaluate(coef, hpar, b_local, with_bias)
        w = self.weights(e) if robust else np.ones_like(e)
        ab = band_accumulate(self.nc, base, jc, w) + self.penalty
        ab[BAND] += 1e-12 * (ab[BAND].max() or 1.0)
        we = w * e
        g_c = scatter_rows(self.nc, base, np.matmul(we[:, None, :], jc)[:, 0, :]) - self.spline.second_differences(
            coef.reshape(-1, 2), self.penalty_scale
        )
        if jx.shape[2] == 0:  # no border: no height unknowns, biases not asked for
            return e, w, ab, g_c, np.zeros((self.nc, 0)), np.zeros((0, 0)), np.zeros(0), velocity
        wjx = jx * w[:, :, None]
        h_cx = scatter_rows(self.nc, base, np.matmul(jc.transpose(0, 2, 1), wjx))
        h_xx = np.tensordot(jx, wjx, axes=([0, 1], [0, 1]))
        g_x = np.tensordot(jx, we, axes=([0, 1], [0, 1]))
        if self.nh:
            h_xx[: self.nh, : self.nh] += np.diag(self.height_prior)
            g_x[: self.nh] -= self.height_prior * (hpar - self.height_prior_mean)
        return e, w, ab, g_c, h_cx, h_xx, g_x, velocity

    def trajectory_step(self, coef: np.ndarray, hpar: np.ndarray, b_local: np.ndarray, robust: bool):
        """One Gauss-Newton step of the trajectory (spline and heights) at fixed biases."""
        _, _, ab, g_c, h_ch, h_hh, g_h, _ = self.normal_equations(coef, hpar, b_local, robust, with_bias=False)
        if not self.nh:
            return coef + solveh_banded(ab, g_c, lower=False), hpar
        solved = solveh_banded(ab, np.column_stack([g_c, h_ch]), lower=False)
        s_hh = h_hh - h_ch.T @ solved[:, 1:]
        step_h = np.linalg.solve(0.5 * (s_hh + s_hh.T), g_h - h_ch.T @ solved[:, 0])
        return coef + solved[:, 0] - solved[:, 1:] @ step_h, hpar + step_h


def _plain_fit(model: EncounterModel, b_local: np.ndarray, linearized: bool):
    """``EncounterModel.compiled_fit`` in plain numpy (the reference the compiled loops are tested
    against): the same outputs."""
    coef = model.initial_trajectory(b_local).ravel()
    hpar = model.height_prior_mean.copy()
    iterations = 0 if linearized else model.settings.trajectory_iterations
    robust = not linearized
    for _ in range(iterations):
        coef, hpar = model.trajectory_step(coef, hpar, b_local, robust)
    e, w, ab, g_c, h_cx, h_xx, g_x, velocity = model.normal_equations(coef, hpar, b_local, robust)
    solved, S, g = eliminate_spline(ab, g_c, h_cx, h_xx, g_x)
    rss = float(np.sum(w * e * e) - g_c @ solved[:, 0])
    return e, w, S, g, rss, float(np.max(np.linalg.norm(velocity, axis=1))), hpar


def eliminate_spline(ab: np.ndarray, g_c: np.ndarray, h_cx: np.ndarray, h_xx: np.ndarray, g_x: np.ndarray):
    """The spline eliminated from the normal equations (banded block ``ab``, gradient ``g_c``, border
    blocks ``h_cx``, ``h_xx``, border gradient ``g_x``): the solved columns [g_c, h_cx], and the border's
    reduced information S and gradient g."""
    solved = solveh_banded(ab, np.column_stack([g_c, h_cx]), lower=False)
    S = h_xx - h_cx.T @ solved[:, 1:]
    S = 0.5 * (S + S.T)
    g = g_x - h_cx.T @ solved[:, 0]
    return solved, S, g


@dataclass(frozen=True)
class HeightElimination:
    """The height unknowns eliminated from an encounter's reduced equations over (heights, biases)."""
    own: np.ndarray  # the heights with the encounter's own biases free under their weak priors
    cov: np.ndarray  # their covariance given the biases
    at_b: np.ndarray  # the heights at the biases of the fit
    gain: np.ndarray  # d(height)/d(b local)
    S: np.ndarray  # the biases' reduced information and gradient, heights eliminated
    g: np.ndarray
    rss_drop: float  # what eliminating them takes off the rss


def eliminate_heights(S: np.ndarray, g: np.ndarray, hpar: np.ndarray, nh: int, prior: np.ndarray) -> HeightElimination:
    """The first ``nh`` unknowns of (S, g) (the height unknowns, fitted at ``hpar``) eliminated; ``prior``:
    the biases' weak prior information (diagonal) for the encounter's own estimate of its heights."""
    own = hpar + np.linalg.solve(S + np.diag(np.r_[np.zeros(nh), prior]), g)[:nh]
    s_hh, s_hb = S[:nh, :nh], S[:nh, nh:]
    cov = np.linalg.inv(s_hh)
    k = cov @ np.column_stack([g[:nh], s_hb])
    reduced = S[nh:, nh:] - s_hb.T @ k[:, 1:]
    return HeightElimination(own, cov, hpar + k[:, 0], k[:, 1:], 0.5 * (reduced + reduced.T), g[nh:] - s_hb.T @ k[:, 0],
                             float(g[:nh] @ k[:, 0]))


def fit_encounter(
    data: EncounterData, geom: NetworkGeometry, settings: FitSettings, b_global: np.ndarray, linearized: bool,
    compiled: bool | None = None,
) -> EncounterResult:
    """Fit the trajectory at the given biases and return the encounter's reduced normal equations.

    ``linearized``: the model is linearised once at the positions corrected by ``b_global`` (one
    closed-form least-squares solve, no robust weights); otherwise the trajectory is
    refined by ``trajectory_iterations`` robust Gauss-Newton steps first. The trajectory
    (spline and height unknowns) is eliminated: the spline by a banded Cholesky, then the
    few height unknowns by a dense Schur complement, so the cost stays O(plots).
    ``compiled``: the Gauss-Newton in compiled loops (``encounter_kernels``); False: the plain
    numpy path (``EncounterModel.normal_equations``), the reference it is tested against;
    None: as ``settings.compiled`` (``parametric.compiled_fits``).
    """
    model = EncounterModel(data, geom, settings)
    b_local = b_global[model.params]
    if settings.compiled if compiled is None else compiled:
        e, w, S, g, rss, max_speed, hpar = model.compiled_fit(b_local, linearized)
    else:
        e, w, S, g, rss, max_speed, hpar = _plain_fit(model, b_local, linearized)
    nh = model.nh
    height = hpar
    height_gain = height_cov = np.zeros((nh, model.nb))
    prior = np.array([1.0 / settings.prior_sd[t] ** 2 for t in settings.terms] * model.radars.size)
    height_own = hpar
    if nh:  # the heights with the encounter's own biases free (weak priors), then the heights eliminated
        h = eliminate_heights(S, g, hpar, nh, prior)
        height_own, height_cov, height, height_gain, S, g = h.own, h.cov, h.at_b, h.gain, h.S, h.g
        rss -= h.rss_drop
    own_cov = np.linalg.inv(S + np.diag(prior))
    used = w > 0
    k = settings.huber_threshold
    a = np.abs(e) if settings.reject_sd is None else np.minimum(np.abs(e), settings.reject_sd)
    cost = float(np.sum(np.where(a <= k, a * a, 2 * k * a - k * k)))
    counts = np.bincount(model.local_radar, minlength=model.radars.size)
    return EncounterResult(
        encounter_id=data.encounter_id,
        radars=model.radars,
        params=model.params,
        S=S,
        g=g,
        own_cov=own_cov,
        rss=rss,
        n_residuals=int(used.sum()),
        n_trajectory=model.nc + nh,
        cost=cost,
        n_plots_by_radar={int(r): int(n) for r, n in zip(model.radars, counts)},
        n_rejected=int((~used).all(axis=1).sum()),
        max_speed_mps=float(max_speed),
        height=height,
        height_gain=height_gain,
        height_cov=height_cov if nh else np.zeros((0, 0)),
        height_reference_m=model.heights.reference_m,
        height_own=height_own,
        rss_by_radar={int(r): float(v) for r, v in zip(
            model.radars, np.bincount(model.local_radar, weights=np.sum(w * e * e, axis=1), minlength=model.radars.size))},
    )


def at_fitted_heights(encounters: list[EncounterData], geom: NetworkGeometry, settings: FitSettings,
                      known: dict[str, np.ndarray] | None = None, fitted_now: dict | None = None,
                      compiled: bool = True):
    """Each encounter with its plots placed again at their fitted true heights: the height unknowns
    estimated with the encounter's own biases free (one linearised fit each), so that what is
    built from the positions (synchronised positions, segment lines) carries no height error.
    ``known``: height unknowns already fitted, by encounter id (the same encounters corrected
    by a version: a correction moves plots, not heights). Returns the encounters and, per
    encounter, the fitted unknowns (``HeightProfile``, values). ``fitted_now``: if given, gets the
    fits of the encounters not in ``known`` (``height_batch.OwnHeights``, by encounter id).

    The heights are fitted by ``height_batch.own_heights`` (compiled, or the plain numpy fit in
    batches, as ``settings.compiled``) and every plot is placed in one ``measurement.raised`` call
    over all the encounters (``raised_plots``). ``compiled``: that call in a compiled loop (False: its numpy reference;
    the heights' fits follow ``settings.compiled``)."""
    if not settings.height_terms or not encounters:
        return encounters, []
    from pipeline.estimators.height_batch import own_heights  # it builds on this module

    new = [d for d in encounters if known is None or d.encounter_id not in known]
    fits = {d.encounter_id: f for d, f in zip(new, own_heights(new, geom, settings))} if new else {}
    if fitted_now is not None:
        fitted_now.update(fits)
    fitted, dh = [], []
    for d in encounters:
        if d.encounter_id in fits:
            f = fits[d.encounter_id]
            profile, values = f.model.heights, f.heights.own
            dh.append(f.model.height_basis @ values)
        else:
            values = known[d.encounter_id]
            profile, correction = height_correction(d, geom, settings.height_terms, values)
            dh.append(correction)
        fitted.append((profile, values))
    moved = raised_plots(encounters, geom, dh, compiled=compiled)
    out, lo = [], 0
    for d, h in zip(encounters, dh):
        sl = slice(lo, lo + d.n_plots)
        lo += d.n_plots
        placed = PlotPoints(d.points.radar, moved.measured_xy[sl], moved.measured_up[sl], d.points.slopes)
        out.append(dataclasses.replace(d, points=placed, height_m=d.height_m + h))
    return out, fitted


def height_correction(d: EncounterData, geom: NetworkGeometry, terms: tuple[str, ...],
                      values: np.ndarray) -> tuple[HeightProfile, np.ndarray]:
    """One encounter's height profile (of ``terms``) and, from its fitted height unknowns ``values``,
    each of its plots' true height minus reported altitude (zero at a site whose altitudes are geometric)."""
    profile = HeightProfile.of(terms, d.height_m)
    return profile, height_basis(profile, d.height_m, geom, d.points.radar) @ values


def raised_plots(encounters: list[EncounterData], geom: NetworkGeometry, dh: list[np.ndarray],
                 rows: list[np.ndarray] | None = None, compiled: bool = True) -> PlotPoints:
    """The plots of ``encounters`` (``rows``: of each, only these) placed ``dh`` (per encounter, per
    plot) above the heights they were placed at, end to end, in one ``measurement.raised`` call:
    per plot the same arithmetic as a call per encounter (the same bits), without its per-call cost."""
    pts = [d.points for d in encounters]
    if rows is not None:
        pts = [PlotPoints(p.radar[r], p.measured_xy[r], p.measured_up[r], p.slopes[r]) for p, r in zip(pts, rows)]
        dh = [h[r] for h, r in zip(dh, rows)]
    end_to_end = PlotPoints(*(np.concatenate([getattr(p, name) for p in pts])
                              for name in ("radar", "measured_xy", "measured_up", "slopes")))
    return raised(geom, end_to_end, np.concatenate(dh), compiled=compiled)


def height_fit_settings(config, terms: tuple[str, ...] = ("range", "azimuth")) -> FitSettings | None:
    """How the field estimators fit each encounter's heights (the constants ``terms`` free per
    encounter, no outlier rejection), or None when ``heights.terms`` is empty."""
    if not config.heights.term_tuple:
        return None
    return FitSettings.from_config(config.parametric, config.heights, terms, reject=False)
