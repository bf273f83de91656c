"""Time-robust stage 1: straight segments as lines, paired across radars by geometry alone.

A time-stamp error moves a plot along the aircraft's direction of motion and nothing
else. So each radar's straight segment is reduced to a line (principal component
analysis of its points: centre ``c`` and direction ``d``), and two radars' lines of
one aircraft over the same stretch are compared only across ``d``: at the middle
``m`` of their common stretch, ``cross = n . (p_b(m) - p_a(m))`` measures
``n . (s_b - s_a)`` whatever the time biases. Segments of different headings in one
cell make the whole shift difference visible.

Along ``d``, at a common instant, ``along = d . (s_b - s_a) - v (tau_b - tau_a)``: once
the field is known, the radars' relative time biases follow (``time_biases``).
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import null_space

from pipeline.estimators.trajectory import Line, line_variance, restrict_line


def pair_lines(
    a: Line, b: Line, max_heading_deg: float, min_overlap_m: float, max_cross_m: float, piece_m: float,
    cov_a: np.ndarray | None = None, cov_b: np.ndarray | None = None,
) -> list[dict]:
    """The cross- and along-track offsets of line b from line a, if they are one stretch of flight.

    The common stretch is cut into pieces of at most ``piece_m`` (and at least
    ``min_overlap_m``), and both lines are refitted on each piece alone, so that each
    offset is measured locally, where both radars saw the aircraft: the bias field
    varies along a long segment, and each piece falls into its own grid cell.

    ``cov_a``, ``cov_b``: each plot's position covariance (n, 2, 2, from the sites' sigmas), in
    the lines' plot order. A piece's noise is then at least what they give across (and along)
    its direction: a line refitted on a few plots estimates its own scatter with a couple of
    degrees of freedom, and a scatter that happens to come out small would weigh its piece far
    beyond its information.
    """
    if a.radar == b.radar:
        return []
    if float(a.direction @ b.direction) < np.cos(np.radians(max_heading_deg)):
        return []
    ends_b = [b.center + b.direction * b.along_min, b.center + b.direction * b.along_max]
    lo_b, hi_b = sorted(float((e - a.center) @ a.direction) for e in ends_b)
    lo, hi = max(a.along_min, lo_b), min(a.along_max, hi_b)
    if hi - lo < min_overlap_m:
        return []
    k = max(1, min(int((hi - lo) // min_overlap_m), int(np.ceil((hi - lo) / piece_m))))
    edges = np.linspace(lo, hi, k + 1)
    out = []
    along_a, along_b = (a.xy - a.center) @ a.direction, (b.xy - a.center) @ a.direction
    for p_lo, p_hi in zip(edges[:-1], edges[1:]):
        pa = restrict_line(a, a.center, a.direction, p_lo, p_hi)
        pb = restrict_line(b, a.center, a.direction, p_lo, p_hi)
        if pa is not None and pb is not None:
            # the plots restrict_line kept (the same selection)
            ca = None if cov_a is None else cov_a[(along_a >= p_lo) & (along_a <= p_hi)]
            cb = None if cov_b is None else cov_b[(along_b >= p_lo) & (along_b <= p_hi)]
            piece = _offsets(pa, pb, max_cross_m, ca, cb)
            if piece is not None:
                out.append(piece)
    return out


def _noise_sd(empirical_sd: float, cov: np.ndarray | None, axis: np.ndarray) -> float:
    """A line's scatter along ``axis``: its own, but at least the plots' mean variance along it."""
    if cov is None or cov.shape[0] == 0:
        return empirical_sd
    return max(empirical_sd, float(np.sqrt(np.mean(np.einsum("i,pij,j->p", axis, cov, axis)))))


def _offsets(a: Line, b: Line, max_cross_m: float, cov_a: np.ndarray | None = None,
             cov_b: np.ndarray | None = None) -> dict | None:
    """Offsets of line b from line a at the middle of their common stretch (``cov_a``, ``cov_b``:
    the plots' position covariances, the floor of each line's noise)."""
    d = a.direction + b.direction
    d /= np.linalg.norm(d)
    normal = np.array([-d[1], d[0]])
    ends_b = [b.center + b.direction * b.along_min, b.center + b.direction * b.along_max]
    lo_b, hi_b = sorted(float((e - a.center) @ a.direction) for e in ends_b)
    lo, hi = max(a.along_min, lo_b), min(a.along_max, hi_b)
    if hi <= lo:
        return None
    a_mid = 0.5 * (lo + hi)
    m = a.center + a.direction * a_mid
    b_mid = float((m - b.center) @ b.direction)
    p_a = m
    p_b = b.center + b.direction * b_mid
    cross = float(normal @ (p_b - p_a))
    if abs(cross) > max_cross_m:
        return None
    cross_var = (line_variance(_noise_sd(a.cross_sd, cov_a, normal), a.n, a_mid, a.sum_along2)
                 + line_variance(_noise_sd(b.cross_sd, cov_b, normal), b.n, b_mid, b.sum_along2))
    out = {
        "normal": normal, "cross_m": cross, "cross_var_m2": cross_var, "direction": d, "middle": m,
        "speed_mps": 0.5 * (a.speed + b.speed), "height_m": 0.5 * (a.height + b.height),
        "along_m": None, "along_var_m2": None,
    }
    t0, t1 = max(a.t_min, b.t_min), min(a.t_max, b.t_max)
    if t1 > t0:
        t_star = 0.5 * (t0 + t1)
        pos_a = a.center + a.direction * (a.along_at_t_mean + a.speed * (t_star - a.t_mean))
        pos_b = b.center + b.direction * (b.along_at_t_mean + b.speed * (t_star - b.t_mean))
        out["along_m"] = float(d @ (pos_b - pos_a))
        out["along_var_m2"] = (line_variance(_noise_sd(a.along_sd, cov_a, d), a.n, t_star - a.t_mean, a.sum_t2)
                               + line_variance(_noise_sd(b.along_sd, cov_b, d), b.n, t_star - b.t_mean, b.sum_t2))
    return out


def accumulate_pairs(radar_a, radar_b, normal, cross, var, m: int):
    """A, b, c, dof of one cell from its pairs: each adds (cross - g's)^2 / var, g = n at b, -n at a."""
    g = np.zeros((radar_a.size, 2 * m))
    rows = np.arange(radar_a.size)
    for dcoord in (0, 1):
        g[rows, 2 * radar_a + dcoord] -= normal[:, dcoord]
        g[rows, 2 * radar_b + dcoord] += normal[:, dcoord]
    w = 1.0 / var
    A = (g * w[:, None]).T @ g
    b = (g * (w * cross)[:, None]).sum(axis=0)
    c = float(np.sum(w * cross * cross))
    return A, b, c, float(radar_a.size)


def pair_scores(unknown_a, unknown_b, vector, value, var, shift, cluster, n_clusters: int):
    """Per cluster (encounter), the score ``sum g (value - g's) / var`` of its pairs' measurements at
    the field ``shift`` (n_unknown_pairs, 2), ``g = vector`` at radar b's unknown pair and ``-vector``
    at radar a's (``unknown_a``, ``unknown_b``: (n,)), as a sparse (2 n_unknown_pairs, n_clusters)
    matrix: the gradient of -q/2 that the cluster contributes (``accumulate_pairs``), for the
    sandwich sds."""
    import scipy.sparse as sp

    r = (value - np.einsum("na,na->n", vector, shift[unknown_b] - shift[unknown_a])) / var
    rows, vals = [], []
    for unknown, sign in ((unknown_a, -1.0), (unknown_b, 1.0)):
        rows.append((2 * unknown[:, None] + np.arange(2)).ravel())
        vals.append((sign * r[:, None] * vector).ravel())
    cols = np.repeat(cluster, 2)
    n = 2 * shift.shape[0]
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate([cols, cols]))),
                         shape=(n, n_clusters))


def time_biases(radar_a, radar_b, difference, var, n_radars: int, gauge: str, reference: int | None):
    """Weighted least squares for tau from pairs measuring tau_b - tau_a, under the gauge.

    Returns tau (NaN for radars without pairs), its sd (scaled by the residual variance), and
    the residual variance factor.
    """
    k = radar_a.size
    D = np.zeros((k, n_radars))
    D[np.arange(k), radar_b] += 1.0
    D[np.arange(k), radar_a] -= 1.0
    w = 1.0 / var
    seen = np.zeros(n_radars, bool)
    seen[radar_a] = seen[radar_b] = True
    idx = np.nonzero(seen)[0]
    D = D[:, idx]
    if gauge == "reference" and reference is not None and seen[reference]:
        G = (idx == reference).astype(float)[None, :]
    else:
        G = np.ones((1, idx.size))
    Z = null_space(G)
    N = Z.T @ (D.T * w) @ D @ Z
    beta = np.linalg.solve(N, Z.T @ (D.T * w) @ difference)
    tau_a = Z @ beta
    resid = difference - D @ tau_a
    dof = max(k - (idx.size - 1), 1)
    factor = float(resid @ (w * resid) / dof)
    cov = Z @ np.linalg.inv(N) @ Z.T * factor
    tau = np.full(n_radars, np.nan)
    sd = np.full(n_radars, np.nan)
    tau[idx] = tau_a
    sd[idx] = np.sqrt(np.maximum(np.diag(cov), 0.0))
    return tau, sd, factor
