"""One trajectory model: where the aircraft was, as a function of time, in the network frame.

Every estimator, the consistency figure and the correction check see the aircraft through
this module; only its form differs with what each needs:

- ``Spline``: the horizontal path as a uniform cubic B-spline in time (2 coefficients per
  knot), with a roughness penalty standing for the limits on acceleration. The
  parametric estimator fits it per encounter jointly with the biases (``encounter_fit``);
  ``smooth_spline`` fits it to one radar's plots and evaluates it, with its information,
  at given epochs: the synchronised positions of the nonparametric tuples.
- ``smooth_polyline``: the same with a piecewise-linear path (``nonparametric.smoothing =
  "linear"``).
- ``Line``: a straight stretch of flight, its direction by principal component analysis and
  its along-track position linear in time: the time-robust estimator compares lines.

The band helpers exploit the structure every form shares: each plot touches a few
consecutive coefficients, so the normal equations are banded and solved in O(plots).
The uniform cubic B-spline basis is four closed-form polynomials, written out here
because that form gives the band structure directly.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solveh_banded

BAND = 7  # upper bandwidth of the spline block: each plot touches 4 knots, interleaved east/north
POLY_BAND = 4  # the polyline's: second differences span 3 knots, 4 unknowns apart
REDUCE_ROWS = 1024  # sum_by_base reduces at most about this many plots in one call


class Spline:
    """Uniform cubic B-spline on [t0, t0 + h K]: K intervals, K + 3 coefficients per coordinate."""

    def __init__(self, t_min: float, t_max: float, spacing: float, margin: float):
        self.t0 = t_min - margin
        self.h = spacing
        self.k = max(1, int(np.ceil((t_max + margin - self.t0) / spacing)))
        self.n_coef = self.k + 3

    def basis(self, t: np.ndarray):
        """For times t: the first coefficient index of each, the 4 basis values and their time
        derivatives."""
        u = (np.asarray(t) - self.t0) / self.h
        i = np.clip(np.floor(u), 0, self.k - 1).astype(np.int64)
        f = np.clip(u - i, 0.0, 1.0)
        f2, f3 = f * f, f * f * f
        b = np.stack([(1 - f) ** 3, 3 * f3 - 6 * f2 + 4, -3 * f3 + 3 * f2 + 3 * f + 1, f3], axis=1) / 6.0
        scale = (6.0 * np.asarray(self.h))[..., None]  # t0, h, k may be per time: height_batch's concatenation
        db = np.stack([-3 * (1 - f) ** 2, 9 * f2 - 12 * f, -9 * f2 + 6 * f + 3, 3 * f2], axis=1) / scale
        return i, b, db

    def penalty_band(self, scale: float) -> np.ndarray:
        """Upper band of D^T D for second differences of the coefficients (each coordinate), times scale^2
        (read-only: one array per number of coefficients and scale, built once)."""
        return _penalty_band(self.n_coef, float(scale))

    def second_differences(self, coef: np.ndarray, scale: float) -> np.ndarray:
        """(P c) for the penalty: D^T D c times scale^2, flattened like the coefficients."""
        acc = coef[:-2] - 2 * coef[1:-1] + coef[2:]
        out = np.zeros_like(coef)
        out[:-2] += acc
        out[1:-1] -= 2 * acc
        out[2:] += acc
        return scale**2 * out.ravel()


@functools.lru_cache(maxsize=512)
def _penalty_band(n_coef: int, scale: float) -> np.ndarray:
    n = 2 * n_coef
    ab = np.zeros((BAND + 1, n))
    weights = np.array([1.0, -2.0, 1.0])
    j = np.arange(n_coef - 2)
    for d in (0, 1):
        for u in range(3):
            for v in range(u, 3):
                col = 2 * (j + v) + d
                np.add.at(ab, (BAND - 2 * (v - u), col), scale**2 * weights[u] * weights[v])
    ab.flags.writeable = False
    return ab


def sum_by_base(base: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum ``values`` (n_plots, ...) over plots sharing a base index: (unique bases, sums)."""
    if base.size > 1 and np.all(base[1:] >= base[:-1]):  # plots in time order: no sort needed
        sorted_base, sorted_values = base, values
    else:
        order = np.argsort(base, kind="stable")
        sorted_base, sorted_values = base[order], values[order]
    starts = np.flatnonzero(np.concatenate([[True], sorted_base[1:] != sorted_base[:-1]]))
    n = sorted_values.shape[0]
    if n <= 2 * REDUCE_ROWS:
        return sorted_base[starts], np.add.reduceat(sorted_values, starts, axis=0)
    # reduceat slows several times once its rows leave the cache (height_batch's many encounters):
    # in pieces cut at run starts, the same sums
    # (a multiple past the last run's start cuts there: a long last run is one piece)
    at = np.minimum(np.searchsorted(starts, np.arange(0, n, REDUCE_ROWS)), starts.size - 1)
    cuts = np.unique(np.r_[starts[at], n])
    first = np.searchsorted(starts, cuts)
    sums = [np.add.reduceat(sorted_values[a:b], starts[i:j] - a, axis=0)
            for a, b, i, j in zip(cuts[:-1], cuts[1:], first[:-1], first[1:])]
    return sorted_base[starts], np.concatenate(sums)


def band_accumulate(n: int, base: np.ndarray, jac: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Upper band of sum_p jac_p^T W_p jac_p, jac (n_plots, n_res, 8) on columns base_p .. base_p + 7."""
    wj = jac * w[:, :, None]
    bases, local = sum_by_base(base, np.matmul(wj.transpose(0, 2, 1), jac))
    a_idx, b_idx = np.triu_indices(8)
    flat = (BAND + a_idx - b_idx)[None, :] * n + bases[:, None] + b_idx[None, :]
    return np.bincount(flat.ravel(), weights=local[:, a_idx, b_idx].ravel(), minlength=(BAND + 1) * n).reshape(
        BAND + 1, n
    )


def scatter_rows(n: int, base: np.ndarray, values: np.ndarray) -> np.ndarray:
    """sum over plots of values (n_plots, 8, ...) into rows base_p + 0..7 of an (n, ...) array."""
    bases, sums = sum_by_base(base, values)
    out = np.zeros((n,) + values.shape[2:])
    for k in range(8):  # bases are distinct, so each of these adds hits distinct rows
        out[bases + k] += sums[:, k]
    return out


def _hat(t: np.ndarray, t0: float, h: float, k: int):
    u = (t - t0) / h
    i = np.clip(np.floor(u), 0, k - 1).astype(np.int64)
    f = np.clip(u - i, 0.0, 1.0)
    return i, np.stack([1.0 - f, f], axis=1)


def smooth_polyline(
    t: np.ndarray, xy: np.ndarray, info: np.ndarray, epochs: np.ndarray, knot_s: float, sigma_acc: float
) -> tuple[np.ndarray, np.ndarray]:
    """Polyline through the plots (t, xy) with 2x2 weights ``info``; positions (n_e, 2) and
    information matrices (n_e, 2, 2) of the polyline at ``epochs``."""
    t0, t1 = float(t.min()), float(t.max())
    k = max(1, int(np.ceil((t1 - t0) / knot_s)))
    h = (t1 - t0) / k if t1 > t0 else knot_s
    n = 2 * (k + 1)
    idx, w = _hat(t, t0, h, k)
    # plot p touches unknowns 2i .. 2i+3: local Jacobian (2 x 4) = [w0 I, w1 I]
    jac = np.zeros((t.size, 2, 4))
    jac[:, 0, 0] = jac[:, 1, 1] = w[:, 0]
    jac[:, 0, 2] = jac[:, 1, 3] = w[:, 1]
    local = np.einsum("pra,prs,psb->pab", jac, info, jac)
    rhs_local = np.einsum("pra,prs,ps->pa", jac, info, xy)
    base = 2 * idx
    ab = np.zeros((POLY_BAND + 1, n))
    rhs = np.zeros(n)
    for a in range(4):
        np.add.at(rhs, base + a, rhs_local[:, a])
        for b in range(a, 4):
            np.add.at(ab, (POLY_BAND + a - b, base + b), local[:, a, b])
    # roughness: second differences of the knot positions, per coordinate (acceleration prior)
    scale2 = 1.0 / (h * h * sigma_acc) ** 2
    weights = np.array([1.0, -2.0, 1.0])
    j = np.arange(k - 1)
    for d in (0, 1):
        for u in range(3):
            for v in range(u, 3):
                np.add.at(ab, (POLY_BAND - 2 * (v - u), 2 * (j + v) + d), scale2 * weights[u] * weights[v])
    ab[POLY_BAND] += 1e-12 * ab[POLY_BAND].max()
    coef_xy = solveh_banded(ab, rhs, lower=False)
    e_idx, e_w = _hat(epochs, t0, h, k)
    n_e = epochs.size
    cols = 2 * e_idx[:, None] + np.arange(4)[None, :]  # (n_e, 4)
    B = np.zeros((n_e, 2, 4))
    B[:, 0, 0] = B[:, 1, 1] = e_w[:, 0]
    B[:, 0, 2] = B[:, 1, 3] = e_w[:, 1]
    z = np.einsum("era,ea->er", B, coef_xy[cols])
    # covariance at the epochs: B N^-1 B', from N^-1 applied to the epochs' basis columns
    rhs_e = np.zeros((n, 2 * n_e))
    out_cols = 2 * np.arange(n_e)[:, None, None] + np.arange(2)[None, :, None]  # (n_e, 2, 1)
    rhs_e[np.broadcast_to(cols[:, None, :], (n_e, 2, 4)), np.broadcast_to(out_cols, (n_e, 2, 4))] = B
    X = solveh_banded(ab, rhs_e, lower=False)
    gathered = X[cols[:, :, None], 2 * np.arange(n_e)[:, None, None] + np.arange(2)[None, None, :]]  # (n_e, 4, 2)
    cov = np.einsum("era,eas->ers", B, gathered)
    return z, np.linalg.inv(cov)


def smooth_spline(
    t: np.ndarray, xy: np.ndarray, info: np.ndarray, epochs: np.ndarray, knot_s: float, sigma_acc: float,
    compiled: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """As ``smooth_polyline``, with a uniform cubic B-spline instead of a polyline: it follows
    a turn to metres where a polyline with the same knots cuts the corner by tens of metres.
    ``compiled``: in compiled loops (``encounter_kernels.smooth_spline``); False: this numpy
    code, the reference the tests compare against."""
    spline = Spline(float(t.min()), float(t.max()), knot_s, 0.0)
    if compiled:
        from pipeline.estimators import encounter_kernels as kernels

        c = np.ascontiguousarray
        return kernels.smooth_spline(c(t, float), c(xy, float), c(info, float), c(epochs, float), float(spline.t0),
                                     float(spline.h), int(spline.k), int(spline.n_coef), 1.0 / (knot_s**2 * sigma_acc))
    nc = 2 * spline.n_coef
    idx, basis, _ = spline.basis(t)
    L = np.linalg.cholesky(info)  # info = L L'; whitened residual L' (xy - x(t))
    jac = np.einsum("pdr,pk->prkd", L, basis).reshape(t.size, 2, 8)  # column 2k + d
    ab = band_accumulate(nc, 2 * idx, jac, np.ones((t.size, 2))) + spline.penalty_band(
        1.0 / (knot_s**2 * sigma_acc)
    )
    ab[-1] += 1e-12 * ab[-1].max()
    white = np.einsum("pdr,pd->pr", L, xy)
    rhs = scatter_rows(nc, 2 * idx, np.einsum("pra,pr->pa", jac, white))
    coef = solveh_banded(ab, rhs, lower=False).reshape(-1, 2)
    e_idx, e_b, _ = spline.basis(epochs)
    n_e = epochs.size
    z = np.einsum("ek,ekd->ed", e_b, coef[e_idx[:, None] + np.arange(4)[None, :]])
    cols = (2 * (e_idx[:, None] + np.arange(4)[None, :]))[:, :, None] + np.arange(2)[None, None, :]  # (n_e, 4, 2)
    rhs_e = np.zeros((nc, 2 * n_e))
    for d in (0, 1):
        rhs_e[cols[:, :, d], (2 * np.arange(n_e) + d)[:, None]] = e_b
    X = solveh_banded(ab, rhs_e, lower=False)
    out = 2 * np.arange(n_e)[:, None, None] + np.arange(2)[None, None, :]  # (n_e, 1, 2)
    cov = np.empty((n_e, 2, 2))
    for d in (0, 1):
        cov[:, d, :] = np.einsum("ek,eko->eo", e_b, X[cols[:, :, d][:, :, None], out])
    return z, np.linalg.inv(0.5 * (cov + cov.transpose(0, 2, 1)))


def smooth_track(kind: str, t: np.ndarray, xy: np.ndarray, info: np.ndarray, epochs: np.ndarray, knot_s: float,
                 sigma_acc: float, compiled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """One radar's plots (t, xy, 2x2 information ``info``) smoothed by a ``kind`` ("cubic" or "linear")
    path with knots ``knot_s`` apart and an acceleration prior ``sigma_acc``; positions (n_e, 2)
    and information matrices (n_e, 2, 2) of the path at ``epochs``. ``compiled``: the cubic one in
    compiled loops (``smooth_spline``; False: its numpy reference; the polyline is numpy only)."""
    if kind == "cubic":
        return smooth_spline(t, xy, info, epochs, knot_s, sigma_acc, compiled=compiled)
    return smooth_polyline(t, xy, info, epochs, knot_s, sigma_acc)


@dataclass(frozen=True)
class Line:
    """A straight segment's line: centre, unit direction, extent along it, cross-track noise, and
    its along-track position as a linear function of time (speed, noise); the plots are kept
    to refit a piece."""
    segment_id: str
    radar: int
    center: np.ndarray  # (2,)
    direction: np.ndarray  # (2,) unit, along the motion
    along_min: float
    along_max: float
    sum_along2: float
    cross_sd: float
    n: int
    t_mean: float
    t_min: float
    t_max: float
    sum_t2: float
    along_at_t_mean: float  # the along-track coordinate at t_mean (the line fit in time)
    speed: float
    along_sd: float
    height: float
    t: np.ndarray  # the segment's plots, kept to refit on a common stretch
    xy: np.ndarray
    h: np.ndarray


def segment_line(segment_id: str, radar: int, t: np.ndarray, xy: np.ndarray, height: np.ndarray) -> Line | None:
    """PCA line of one segment's points, and its along-track position as a linear function of time."""
    n = t.size
    if n < 4:
        return None
    c = xy.mean(axis=0)
    _, _, vt = np.linalg.svd(xy - c, full_matrices=False)
    d = vt[0]
    if d @ (xy[-1] - xy[0]) < 0:
        d = -d
    normal = np.array([-d[1], d[0]])
    a = (xy - c) @ d
    r = (xy - c) @ normal
    tm = t.mean()
    dt = t - tm
    sum_t2 = float(dt @ dt)
    if sum_t2 <= 0:
        return None
    v = float(dt @ a / sum_t2)
    alpha = float(a.mean())
    resid = a - alpha - v * dt
    return Line(
        segment_id, radar, c, d, float(a.min()), float(a.max()), float(a @ a), float(np.sqrt(r @ r / max(n - 2, 1))), n,
        float(tm), float(t.min()), float(t.max()), sum_t2, alpha, v, float(np.sqrt(resid @ resid / max(n - 2, 1))),
        float(height.mean()), t, xy, height,
    )


def line_variance(sd: float, n: int, offset: float, spread2: float) -> float:
    """Variance of a fitted line's position at ``offset`` from its centre."""
    return sd * sd * (1.0 / n + offset * offset / spread2)


def restrict_line(line: Line, axis_center: np.ndarray, axis: np.ndarray, lo: float, hi: float) -> Line | None:
    """The line refitted to its plots whose position along ``axis`` lies in [lo, hi]."""
    along = (line.xy - axis_center) @ axis
    keep = (along >= lo) & (along <= hi)
    if keep.sum() < 4:
        return None
    return segment_line(line.segment_id, line.radar, line.t[keep], line.xy[keep], line.h[keep])


HEIGHT_TERMS = ("offset", "slope")  # canonical order of an encounter's height unknowns


@dataclass(frozen=True)
class HeightProfile:
    """The aircraft's true height as the reported (pressure) altitude plus an unknown correction.

    Reported altitudes are pressure altitudes: the true height differs by tens to hundreds
    of metres, nearly constant along one level flight and growing with the altitude flown
    (about 3.5 % of it per 10 K above the standard atmosphere). The correction of a plot
    reported at height ``h`` is ``offset + slope * (h - reference_m) / 1000`` with ``terms``
    the unknowns used (of ``HEIGHT_TERMS``); ``reference_m`` is the encounter's mean
    reported height, so offset and slope are nearly uncorrelated.
    """

    terms: tuple[str, ...]
    reference_m: float

    @classmethod
    def of(cls, terms: tuple[str, ...], reported_height_m: np.ndarray) -> "HeightProfile":
        """The profile of an encounter whose plots were reported at ``reported_height_m``."""
        return cls(tuple(t for t in HEIGHT_TERMS if t in terms), float(np.mean(reported_height_m)))

    @property
    def n(self) -> int:
        """Number of height unknowns."""
        return len(self.terms)

    def basis(self, reported_height_m: np.ndarray) -> np.ndarray:
        """(n_plots, n): d(correction)/d(unknowns) at each plot."""
        columns = {"offset": np.ones_like(reported_height_m), "slope": (reported_height_m - self.reference_m) / 1000.0}
        return np.stack([columns[t] for t in self.terms], axis=1) if self.terms else np.zeros((reported_height_m.size, 0))
