"""One encounter's Gauss-Newton fit as compiled loops (numba): the fast path of ``encounter_fit``.

The model, the robust weights, the banded normal equations and the eliminations are those
of ``encounter_fit.EncounterModel`` (the plain numpy path, kept as the reference that
tests compare against), written as loops over the plots so that one encounter costs one
call instead of about forty small numpy calls per model evaluation. Only the order of the
sums and the banded Cholesky (written out here, the same unblocked algorithm as LAPACK's
``dpbtf2``) differ: results agree to about 1e-12 relative.

Compiled on first use and cached on disk (``cache=True``, in ``__pycache__``): a process
that finds the cache loads the compiled code (well under a second); the first compile
takes some seconds (README, "Fits in compiled loops").
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

BAND = 7  # trajectory.BAND: each plot touches 4 knots, interleaved east/north
RAD_TO_DEG = 180.0 / math.pi
TERM_CODES = {"range": 0, "gain": 1, "azimuth": 2, "time": 3}


@njit(cache=True, error_model="numpy")
def _wrap_difference_deg(d):
    d = (d + 180.0) % 360.0 - 180.0
    return 180.0 if d == -180.0 else d


@njit(cache=True, error_model="numpy")
def _basis(s, t0, h, k, out_b, out_db):
    """Spline.basis for one time: first coefficient index, 4 values and 4 time derivatives."""
    u = (s - t0) / h
    i = int(min(max(math.floor(u), 0.0), k - 1.0))
    f = min(max(u - i, 0.0), 1.0)
    f2, f3 = f * f, f * f * f
    g = 1.0 - f
    out_b[0] = g * g * g / 6.0
    out_b[1] = (3.0 * f3 - 6.0 * f2 + 4.0) / 6.0
    out_b[2] = (-3.0 * f3 + 3.0 * f2 + 3.0 * f + 1.0) / 6.0
    out_b[3] = f3 / 6.0
    den = 6.0 * h
    out_db[0] = -3.0 * g * g / den
    out_db[1] = (9.0 * f2 - 12.0 * f) / den
    out_db[2] = (-9.0 * f2 + 6.0 * f + 3.0) / den
    out_db[3] = 3.0 * f2 / den
    return i


@njit(cache=True, error_model="numpy")
def _add_penalty(ab, n_coef, scale):
    """Spline.penalty_band: the upper band of D^T D (second differences, each coordinate) times scale^2."""
    w = (1.0, -2.0, 1.0)
    s2 = scale * scale
    for j in range(n_coef - 2):
        for d in range(2):
            for u in range(3):
                for v in range(u, 3):
                    ab[BAND - 2 * (v - u), 2 * (j + v) + d] += s2 * w[u] * w[v]


@njit(cache=True, error_model="numpy")
def _subtract_second_differences(g, coef, n_coef, scale):
    """g -= Spline.second_differences(coef, scale) (coef interleaved east/north)."""
    s2 = scale * scale
    for j in range(n_coef - 2):
        for d in range(2):
            acc = coef[2 * j + d] - 2.0 * coef[2 * (j + 1) + d] + coef[2 * (j + 2) + d]
            g[2 * j + d] -= s2 * acc
            g[2 * (j + 1) + d] += 2.0 * s2 * acc
            g[2 * (j + 2) + d] -= s2 * acc


@njit(cache=True, error_model="numpy")
def band_cholesky(ab):
    """In place: the upper band ``ab`` (LAPACK storage, ab[BAND + i - j, j] = A[i, j]) of a positive
    definite matrix becomes its Cholesky factor U (A = U^T U); False if A is not positive definite."""
    n = ab.shape[1]
    for j in range(n):
        lo = max(0, j - BAND)
        for i in range(lo, j):
            s = ab[BAND + i - j, j]
            for k in range(max(lo, i - BAND), i):
                s -= ab[BAND + k - i, i] * ab[BAND + k - j, j]
            ab[BAND + i - j, j] = s / ab[BAND, i]
        s = ab[BAND, j]
        for k in range(lo, j):
            s -= ab[BAND + k - j, j] ** 2
        if not s > 0.0:
            return False
        ab[BAND, j] = math.sqrt(s)
    return True


@njit(cache=True, error_model="numpy")
def band_solve(u, rhs):
    """In place: rhs (n, m) becomes A^-1 rhs, with U the band Cholesky factor of A (``band_cholesky``)."""
    n, m = rhs.shape
    for c in range(m):
        for i in range(n):  # U^T y = rhs
            s = rhs[i, c]
            for k in range(max(0, i - BAND), i):
                s -= u[BAND + k - i, i] * rhs[k, c]
            rhs[i, c] = s / u[BAND, i]
        for i in range(n - 1, -1, -1):  # U x = y
            s = rhs[i, c]
            for k in range(i + 1, min(n, i + BAND + 1)):
                s -= u[BAND + i - k, k] * rhs[k, c]
            rhs[i, c] = s / u[BAND, i]


@njit(cache=True, error_model="numpy")
def _band_get(zb, i, j):
    """Element (i, j) of a symmetric matrix from its upper band (LAPACK storage)."""
    return zb[BAND + i - j, j] if i <= j else zb[BAND + j - i, i]


@njit(cache=True, error_model="numpy")
def band_inverse(u):
    """The upper band of A^-1 from the band Cholesky factor U of A (``band_cholesky``; A = U'U),
    by the Takahashi recurrences from the last row up: Z = U^-1 U^-T, so for j >= i
    Z[i, j] = (i == j) / U[i, i]^2 - sum_{k = i+1}^{i+BAND} U[i, k] Z[k, j] / U[i, i], and every Z
    needed lies within the band. O(n BAND^2), where solving for the band's columns is O(n^2 BAND)."""
    n = u.shape[1]
    zb = np.zeros_like(u)
    for i in range(n - 1, -1, -1):
        top = min(n - 1, i + BAND)
        uii = u[BAND, i]
        for j in range(top, i - 1, -1):
            acc = 0.0
            for k in range(i + 1, top + 1):
                acc += u[BAND + i - k, k] * _band_get(zb, k, j)
            value = -acc / uii
            if j == i:
                value += 1.0 / (uii * uii)
            zb[BAND + i - j, j] = value
    return zb


@njit(cache=True, error_model="numpy")
def _solve_band(ab, rhs):
    if not band_cholesky(ab):
        raise np.linalg.LinAlgError("the trajectory's normal matrix is not positive definite")
    band_solve(ab, rhs)


@njit(cache=True, error_model="numpy")
def initial_trajectory(t, mxy, xy, lr, sig_r, sig_a, time_bias, t0, h, k, n_coef, scale):
    """EncounterModel.initial_trajectory: least-squares spline through the positions ``xy`` (the
    plots corrected by the biases), weighted by the measured positions' ``mxy`` sigmas."""
    nc = 2 * n_coef
    ab = np.zeros((BAND + 1, nc))
    rhs = np.zeros((nc, 1))
    b = np.empty(4)
    db = np.empty(4)
    for p in range(t.size):
        r = lr[p]
        i = _basis(t[p] - time_bias[r], t0, h, k, b, db)
        x, y = mxy[p, 0], mxy[p, 1]
        sigma = math.hypot(sig_r[r], math.radians(sig_a[r]) * math.sqrt(x * x + y * y))
        x, y = xy[p, 0], xy[p, 1]
        w2 = 1.0 / (sigma * sigma)
        base = 2 * i
        for a in range(4):
            for c in range(a, 4):
                v = b[a] * b[c] * w2
                for d in range(2):
                    ab[BAND - 2 * (c - a), base + 2 * c + d] += v
            # the two coordinates are apart: (2a + 0, 2c + 1) entries are 0
            rhs[base + 2 * a, 0] += b[a] * w2 * x
            rhs[base + 2 * a + 1, 0] += b[a] * w2 * y
    _add_penalty(ab, n_coef, scale)
    _solve_band(ab, rhs)
    coef = np.empty(nc)
    for j in range(nc):
        coef[j] = rhs[j, 0]
    return coef


@njit(cache=True, error_model="numpy")
def _predict(x, y, lift, mxy, mup, slopes, p, pos, rot, r):
    """measurement.predict for plot ``p`` of local radar ``r`` at horizontal position (x, y), its
    constant-height surface lifted by ``lift`` metres in the network frame: range, azimuth (deg),
    d(range)/d(x, y), d(azimuth)/d(x, y), the unit line of sight (site ENU) and d(azimuth, rad)/d(site
    east, north)."""
    sx, sy = slopes[p, 0], slopes[p, 1]
    up = mup[p] + sx * (x - mxy[p, 0]) + sy * (y - mxy[p, 1])
    if lift != 0.0:
        up += lift
    rel0, rel1, rel2 = x - pos[r, 0], y - pos[r, 1], up - pos[r, 2]
    d0 = rot[r, 0, 0] * rel0 + rot[r, 0, 1] * rel1 + rot[r, 0, 2] * rel2
    d1 = rot[r, 1, 0] * rel0 + rot[r, 1, 1] * rel1 + rot[r, 1, 2] * rel2
    d2 = rot[r, 2, 0] * rel0 + rot[r, 2, 1] * rel1 + rot[r, 2, 2] * rel2
    rho = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    ground2 = d0 * d0 + d1 * d1
    az = math.degrees(math.atan2(d0, d1))
    u0, u1, u2 = d0 / rho, d1 / rho, d2 / rho
    ga0, ga1 = d1 / ground2, -d0 / ground2
    d_rho0 = d_rho1 = d_az0 = d_az1 = 0.0
    for q in range(3):
        m0 = rot[r, q, 0] + rot[r, q, 2] * sx
        m1 = rot[r, q, 1] + rot[r, q, 2] * sy
        uq = u0 if q == 0 else (u1 if q == 1 else u2)
        gq = ga0 if q == 0 else (ga1 if q == 1 else 0.0)
        d_rho0 += uq * m0
        d_rho1 += uq * m1
        d_az0 += gq * m0
        d_az1 += gq * m1
    return rho, az, d_rho0, d_rho1, d_az0 * RAD_TO_DEG, d_az1 * RAD_TO_DEG, u0, u1, u2, ga0, ga1


@njit(cache=True, error_model="numpy")
def corrected_xy(mxy, mup, slopes, lr, pos, rot, r_b, gain, a_b, iterations):
    """EncounterModel.corrected_xy: each plot's horizontal position with its local radar's range
    bias ``r_b``, gain factor ``gain`` and azimuth bias ``a_b`` taken out (Newton on range and
    azimuth from the measured position; the 2x2 steps by Cramer's rule)."""
    n = mxy.shape[0]
    xy = np.empty((n, 2))
    for p in range(n):
        r = lr[p]
        x, y = mxy[p, 0], mxy[p, 1]
        rho0, az0 = _predict(x, y, 0.0, mxy, mup, slopes, p, pos, rot, r)[:2]
        xy[p, 0], xy[p, 1] = _newton_to((rho0 - r_b[r]) / gain[r], az0 - a_b[r], x, y, 0.0, mxy, mup, slopes, p, pos,
                                        rot, r, iterations)
    return xy


@njit(cache=True, error_model="numpy")
def _newton_to(target_r, target_a, x, y, lift, mxy, mup, slopes, p, pos, rot, r, iterations):
    """Plot ``p``'s horizontal position (from x, y; its surface lifted by ``lift``) whose range and
    azimuth from radar ``r`` are ``target_r``, ``target_a``: Newton, the 2x2 steps by Cramer's rule."""
    for _ in range(iterations):
        rho, az, j00, j01, j10, j11 = _predict(x, y, lift, mxy, mup, slopes, p, pos, rot, r)[:6]
        m0, m1 = target_r - rho, _wrap_difference_deg(target_a - az)
        det = j00 * j11 - j01 * j10
        x += (m0 * j11 - j01 * m1) / det
        y += (j00 * m1 - j10 * m0) / det
    return x, y


@njit(cache=True, error_model="numpy")
def raised_xy(mxy, mup, slopes, radar, pos, rot, dh, iterations):
    """measurement.raised: each plot's horizontal position at true height ``dh`` above the height it
    was placed at, with the same slant range and azimuth (Newton from the placed position, the
    surface lifted by dh sqrt(1 + |slopes|^2); the 2x2 steps by Cramer's rule). ``radar``: each
    plot's index into ``pos`` and ``rot``."""
    n = mxy.shape[0]
    xy = np.empty((n, 2))
    for p in range(n):
        r = radar[p]
        x, y = mxy[p, 0], mxy[p, 1]
        rho0, az0 = _predict(x, y, 0.0, mxy, mup, slopes, p, pos, rot, r)[:2]
        lift = dh[p] * math.sqrt(1.0 + slopes[p, 0] * slopes[p, 0] + slopes[p, 1] * slopes[p, 1])
        xy[p, 0], xy[p, 1] = _newton_to(rho0, az0, x, y, lift, mxy, mup, slopes, p, pos, rot, r, iterations)
    return xy


@njit(cache=True, error_model="numpy")
def normal_equations(t, rng, azm, lr, mxy, mup, slopes, hb, pos, rot, sig_r, sig_a, b_local, codes,
                     coef, hpar, h_prior, h_prior_mean, t0, h, k, n_coef, scale, huber, reject_sd, robust,
                     with_bias):
    """EncounterModel.normal_equations in one pass over the plots.

    ``lr``: each plot's local radar; ``pos``, ``rot``, ``sig_r``, ``sig_a``: per local radar;
    ``hb`` (n, nh): the height basis (0 rows for geometric sites); ``codes``: the terms
    (``TERM_CODES``), ``b_local`` (n_radars * n_terms); ``reject_sd`` <= 0: no rejection.
    Returns e, w (n, 2), the band ``ab`` (with the penalty and the 1e-12 ridge), g_c, h_cx,
    h_xx, g_x (border: heights, then with ``with_bias`` the biases; height prior included)
    and the largest speed.
    """
    n = t.size
    nh = hb.shape[1]
    nt = codes.size
    nr = sig_r.size
    nb = nr * nt if with_bias else 0
    nx = nh + nb
    nc = 2 * n_coef
    # per local radar: the bias values of each term (0 when not estimated)
    t_range = np.zeros(nr)
    t_gain = np.zeros(nr)
    t_az = np.zeros(nr)
    t_time = np.zeros(nr)
    for r in range(nr):
        for q in range(nt):
            v = b_local[r * nt + q]
            if codes[q] == 0:
                t_range[r] = v
            elif codes[q] == 1:
                t_gain[r] = v
            elif codes[q] == 2:
                t_az[r] = v
            else:
                t_time[r] = v
    e = np.empty((n, 2))
    w = np.empty((n, 2))
    ab = np.zeros((BAND + 1, nc))
    g_c = np.zeros(nc)
    h_cx = np.zeros((nc, nx))
    h_xx = np.zeros((nx, nx))
    g_x = np.zeros(nx)
    b = np.empty(4)
    db = np.empty(4)
    jx = np.empty((2, 2))
    jc = np.empty((2, 8))
    border = np.empty((2, nx))
    max_speed2 = 0.0
    for p in range(n):
        r = lr[p]
        i = _basis(t[p] - t_time[r], t0, h, k, b, db)
        base = 2 * i
        x = y = vx = vy = 0.0
        for q in range(4):
            x += b[q] * coef[base + 2 * q]
            y += b[q] * coef[base + 2 * q + 1]
            vx += db[q] * coef[base + 2 * q]
            vy += db[q] * coef[base + 2 * q + 1]
        max_speed2 = max(max_speed2, vx * vx + vy * vy)
        kk = 0.0
        dh = 0.0
        if nh:
            sx, sy = slopes[p, 0], slopes[p, 1]
            kk = math.sqrt(1.0 + sx * sx + sy * sy)
            for q in range(nh):
                dh += hb[p, q] * hpar[q]
        rho, az, d_rho0, d_rho1, d_az0, d_az1, u0, u1, u2, ga0, ga1 = _predict(
            x, y, dh * kk, mxy, mup, slopes, p, pos, rot, r)
        sr, sa = sig_r[r], sig_a[r]
        gain = 1.0 + t_gain[r] * 1e-6
        e[p, 0] = (rng[p] - (rho * gain + t_range[r])) / sr
        e[p, 1] = _wrap_difference_deg(azm[p] - (az + t_az[r])) / sa
        jx[0, 0] = d_rho0 * (gain / sr)
        jx[0, 1] = d_rho1 * (gain / sr)
        jx[1, 0] = d_az0 / sa
        jx[1, 1] = d_az1 / sa
        for rr in range(2):
            for q in range(4):
                jc[rr, 2 * q] = jx[rr, 0] * b[q]
                jc[rr, 2 * q + 1] = jx[rr, 1] * b[q]
        if nh:
            up_r = rot[r, 0, 2] * kk
            up_u = rot[r, 1, 2] * kk
            up_z = rot[r, 2, 2] * kk
            r_h = u0 * up_r + u1 * up_u + u2 * up_z
            a_h = RAD_TO_DEG * (ga0 * up_r + ga1 * up_u)
            for q in range(nh):
                border[0, q] = r_h * gain / sr * hb[p, q]
                border[1, q] = a_h / sa * hb[p, q]
        if with_bias:
            for q in range(nb):
                border[0, nh + q] = 0.0
                border[1, nh + q] = 0.0
            for q in range(nt):
                col = nh + r * nt + q
                c = codes[q]
                if c == 0:
                    border[0, col] = 1.0 / sr
                elif c == 1:
                    border[0, col] = rho * 1e-6 / sr
                elif c == 2:
                    border[1, col] = 1.0 / sa
                else:
                    border[0, col] = -(jx[0, 0] * vx + jx[0, 1] * vy)
                    border[1, col] = -(jx[1, 0] * vx + jx[1, 1] * vy)
        # EncounterModel.weights
        if robust:
            a0, a1 = abs(e[p, 0]), abs(e[p, 1])
            w[p, 0] = 1.0 if a0 <= huber else huber / max(a0, 1e-300)
            w[p, 1] = 1.0 if a1 <= huber else huber / max(a1, 1e-300)
            if reject_sd > 0.0 and (a0 > reject_sd or a1 > reject_sd):
                w[p, 0] = 0.0
                w[p, 1] = 0.0
        else:
            w[p, 0] = 1.0
            w[p, 1] = 1.0
        # the normal equations
        for rr in range(2):
            wr = w[p, rr]
            if wr == 0.0:
                continue
            we = wr * e[p, rr]
            for a in range(8):
                ja = jc[rr, a] * wr
                g_c[base + a] += jc[rr, a] * we
                for c in range(a, 8):
                    ab[BAND + a - c, base + c] += ja * jc[rr, c]
                for c in range(nx):
                    h_cx[base + a, c] += ja * border[rr, c]
            for a in range(nx):
                wa = border[rr, a] * wr
                g_x[a] += border[rr, a] * we
                for c in range(nx):
                    h_xx[a, c] += wa * border[rr, c]
    _add_penalty(ab, n_coef, scale)
    top = 0.0
    for j in range(nc):
        top = max(top, ab[BAND, j])
    if top == 0.0:
        top = 1.0
    for j in range(nc):
        ab[BAND, j] += 1e-12 * top
    _subtract_second_differences(g_c, coef, n_coef, scale)
    for q in range(nh):
        h_xx[q, q] += h_prior[q]
        g_x[q] -= h_prior[q] * (hpar[q] - h_prior_mean[q])
    return e, w, ab, g_c, h_cx, h_xx, g_x, math.sqrt(max_speed2)


@njit(cache=True, error_model="numpy")
def _t_times(a, rhs, col0, out):
    """out (m, k) = a^T @ rhs[:, col0:col0 + k] for a (n, m): written out (numba's matmul and linalg
    compile for tens of seconds)."""
    n, m = a.shape
    for i in range(m):
        for j in range(out.shape[1]):
            s = 0.0
            for p in range(n):
                s += a[p, i] * rhs[p, col0 + j]
            out[i, j] = s


@njit(cache=True, error_model="numpy")
def _solve_spd(a, b):
    """x with a x = b for a small symmetric positive definite ``a`` (Cholesky)."""
    n = b.size
    low = np.zeros((n, n))
    for j in range(n):
        s = a[j, j]
        for k in range(j):
            s -= low[j, k] * low[j, k]
        if not s > 0.0:
            raise np.linalg.LinAlgError("the height unknowns' normal matrix is not positive definite")
        low[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = a[i, j]
            for k in range(j):
                s -= low[i, k] * low[j, k]
            low[i, j] = s / low[j, j]
    x = b.copy()
    for i in range(n):
        for k in range(i):
            x[i] -= low[i, k] * x[k]
        x[i] /= low[i, i]
    for i in range(n - 1, -1, -1):
        for k in range(i + 1, n):
            x[i] -= low[k, i] * x[k]
        x[i] /= low[i, i]
    return x


@njit(cache=True, error_model="numpy")
def _columns(first, rest):
    """[first, rest] as one (n, 1 + m) array (loops: numba's slice assignments compile slowly)."""
    n, m = rest.shape
    out = np.empty((n, 1 + m))
    for i in range(n):
        out[i, 0] = first[i]
        for j in range(m):
            out[i, 1 + j] = rest[i, j]
    return out


@njit(cache=True, error_model="numpy")
def trajectory_update(ab, g_c, h_ch, h_hh, g_h, coef, hpar):
    """EncounterModel.trajectory_step's solve: from the normal equations at fixed biases (``ab`` is
    factorised in place), the next spline coefficients and height unknowns."""
    nc, nh = h_ch.shape
    rhs = _columns(g_c, h_ch)
    _solve_band(ab, rhs)
    new = coef.copy()
    for j in range(nc):
        new[j] += rhs[j, 0]
    out_h = hpar.copy()
    if nh == 0:
        return new, out_h
    prod = np.empty((nh, 1 + nh))
    _t_times(h_ch, rhs, 0, prod)
    s_hh = np.empty((nh, nh))
    r_h = np.empty(nh)
    for i in range(nh):
        r_h[i] = g_h[i] - prod[i, 0]
        for j in range(nh):
            s_hh[i, j] = 0.5 * ((h_hh[i, j] - prod[i, 1 + j]) + (h_hh[j, i] - prod[j, 1 + i]))
    step_h = _solve_spd(s_hh, r_h)
    for j in range(nc):
        for q in range(nh):
            new[j] -= rhs[j, 1 + q] * step_h[q]
    for q in range(nh):
        out_h[q] += step_h[q]
    return new, out_h


@njit(cache=True, error_model="numpy")
def eliminate_spline(e, w, ab, g_c, h_cx, h_xx, g_x):
    """fit_encounter's elimination of the spline (``ab`` factorised in place): the reduced S and g
    over the border (heights, biases) and the rss of the quadratic model with the spline re-optimised."""
    nc, nx = h_cx.shape
    rhs = _columns(g_c, h_cx)
    _solve_band(ab, rhs)
    prod = np.empty((nx, 1 + nx))
    _t_times(h_cx, rhs, 0, prod)
    S = np.empty((nx, nx))
    g = np.empty(nx)
    for i in range(nx):
        g[i] = g_x[i] - prod[i, 0]
        for j in range(nx):
            S[i, j] = 0.5 * ((h_xx[i, j] - prod[i, 1 + j]) + (h_xx[j, i] - prod[j, 1 + i]))
    rss = 0.0
    for p in range(e.shape[0]):
        rss += w[p, 0] * e[p, 0] * e[p, 0] + w[p, 1] * e[p, 1] * e[p, 1]
    for j in range(nc):
        rss -= g_c[j] * rhs[j, 0]
    return S, g, rss


@njit(cache=True, error_model="numpy")
def smooth_spline(t, xy, info, epochs, t0, h, k, n_coef, scale):
    """trajectory.smooth_spline in compiled loops: the cubic B-spline through one radar's plots
    (t, xy, 2x2 information ``info`` each) under the roughness penalty ``scale``, and its positions
    (n_e, 2) and information matrices (n_e, 2, 2) at ``epochs``. The plots' whitening by the
    Cholesky factor of their information and the 2x2 inverses are written out."""
    nc = 2 * n_coef
    ab = np.zeros((BAND + 1, nc))
    rhs = np.zeros((nc, 1))
    b = np.empty(4)
    db = np.empty(4)
    jac = np.empty((2, 8))
    for p in range(t.size):
        i = _basis(t[p], t0, h, k, b, db)
        base = 2 * i
        l00 = math.sqrt(info[p, 0, 0])  # info = L L'
        l10 = info[p, 1, 0] / l00
        l11 = math.sqrt(info[p, 1, 1] - l10 * l10)
        # whitened residual L' (xy - x(t)): row 0 = l00 x + l10 y, row 1 = l11 y
        white0 = l00 * xy[p, 0] + l10 * xy[p, 1]
        white1 = l11 * xy[p, 1]
        for q in range(4):
            jac[0, 2 * q] = l00 * b[q]
            jac[0, 2 * q + 1] = l10 * b[q]
            jac[1, 2 * q] = 0.0
            jac[1, 2 * q + 1] = l11 * b[q]
        for a in range(8):
            rhs[base + a, 0] += jac[0, a] * white0 + jac[1, a] * white1
            for c in range(a, 8):
                ab[BAND + a - c, base + c] += jac[0, a] * jac[0, c] + jac[1, a] * jac[1, c]
    _add_penalty(ab, n_coef, scale)
    top = 0.0
    for j in range(nc):
        top = max(top, ab[BAND, j])
    for j in range(nc):
        ab[BAND, j] += 1e-12 * top
    if not band_cholesky(ab):
        raise np.linalg.LinAlgError("the track's normal matrix is not positive definite")
    band_solve(ab, rhs)
    n_e = epochs.size
    z = np.zeros((n_e, 2))
    zb = band_inverse(ab)  # the band of A^-1: all the epochs' 2x2 covariances need (4 knots apart at most)
    out = np.empty((n_e, 2, 2))
    cov = np.empty((2, 2))
    for e in range(n_e):
        i = _basis(epochs[e], t0, h, k, b, db)
        for d in range(2):
            for q in range(4):
                z[e, d] += b[q] * rhs[2 * (i + q) + d, 0]
        for d in range(2):
            for o in range(2):
                acc = 0.0
                for q in range(4):
                    for r in range(4):
                        acc += b[q] * b[r] * _band_get(zb, 2 * (i + q) + d, 2 * (i + r) + o)
                cov[d, o] = acc
        c01 = 0.5 * (cov[0, 1] + cov[1, 0])
        det = cov[0, 0] * cov[1, 1] - c01 * c01
        out[e, 0, 0] = cov[1, 1] / det
        out[e, 1, 1] = cov[0, 0] / det
        out[e, 0, 1] = out[e, 1, 0] = -c01 / det
    return z, out
