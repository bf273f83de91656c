"""The time-robust segment pairs as compiled loops (numba): the fast path of ``time_robust.pairs_part``.

For one encounter, every straight segment's line (``trajectory.segment_line``), every pair of
two radars' lines over one stretch, cut into pieces and refitted on each
(``cross_track.pair_lines``), and each piece's cross- and along-track offsets
(``cross_track._offsets``). Those numpy functions stay the reference the tests compare
against; here the same arithmetic runs as loops, one call per encounter instead of a few
dozen small numpy calls per piece. The line's direction is the principal eigenvector of the
2x2 scatter matrix in closed form where numpy takes an SVD, and sums run in loop order: the
results agree to about 1e-12 relative.

Compiled on first use and cached on disk (``cache=True``), as ``encounter_kernels``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# one line's numbers, as a row: centre, direction, extent along it, its fit in time, noise
CX, CY, DX, DY, ALONG_MIN, ALONG_MAX, SUM_ALONG2, CROSS_SD, N, T_MEAN, T_MIN, T_MAX, SUM_T2, ALPHA, SPEED, ALONG_SD, \
    HEIGHT = range(17)
LINE_FIELDS = 17
# one piece's numbers, as a row of the output
PIECE_COLUMNS = ("segment_a", "segment_b", "normal_east", "normal_north", "cross_m", "cross_var_m2", "along_m",
                 "along_var_m2", "direction_east", "direction_north", "speed_mps", "height_m", "middle_east_m",
                 "middle_north_m")


@njit(cache=True, error_model="numpy")
def _block_sum(a, lo, n):
    """numpy's sum of up to 128 contiguous values: eight accumulators, then the rest in order."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r = a[lo:lo + 8].copy()
    i = 8
    while i < n - n % 8:
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, error_model="numpy")
def _pairwise_sum(a, lo, n):
    """numpy's sum of ``a[lo:lo + n]`` (a contiguous float64 array), in its own order: halves (cut
    at a multiple of 8) down to blocks of at most 128 (``_block_sum``). Times in epoch seconds
    (~1.8e9) summed in another order give means that differ by ~1e-7 s, which moves along-track
    offsets by ~1e-4 m. numpy recurses; this walks the same tree with a stack, because numba's
    on-disk cache breaks recursive functions (a cached one crashed)."""
    if n <= 128:
        return _block_sum(a, lo, n)
    los, ns = np.empty(64, np.int64), np.empty(64, np.int64)
    left, right_done = np.empty(64), np.zeros(64, np.bool_)
    depth, los[0], ns[0] = 0, lo, n
    while True:
        if ns[depth] > 128:  # descend into the left half
            half = ns[depth] // 2
            half -= half % 8
            right_done[depth] = False
            los[depth + 1], ns[depth + 1] = los[depth], half
            depth += 1
            continue
        value = _block_sum(a, los[depth], ns[depth])
        while True:  # hand the value up until a node still needs its right half
            depth -= 1
            if depth < 0:
                return value
            if not right_done[depth]:
                left[depth], right_done[depth] = value, True
                half = ns[depth] // 2
                half -= half % 8
                los[depth + 1], ns[depth + 1] = los[depth] + half, ns[depth] - half
                depth += 1
                break
            value = left[depth] + value


@njit(cache=True, error_model="numpy")
def _fit_line(t, x, y, h, out):
    """``trajectory.segment_line`` of the points (t, x, y, h) into ``out`` (LINE_FIELDS); False where
    it gives none (fewer than 4 points, or no spread in time)."""
    n = t.size
    if n < 4:
        return False
    cx, cy = 0.0, 0.0
    for i in range(n):
        cx += x[i]
        cy += y[i]
    cx /= n
    cy /= n
    sxx, sxy, syy = 0.0, 0.0, 0.0
    for i in range(n):
        u, v = x[i] - cx, y[i] - cy
        sxx += u * u
        sxy += u * v
        syy += v * v
    # the principal axis of the scatter (numpy: the first right singular vector of the centred points)
    half = 0.5 * (sxx - syy)
    lam = 0.5 * (sxx + syy) + math.sqrt(half * half + sxy * sxy)
    e1x, e1y = sxy, lam - sxx
    e2x, e2y = lam - syy, sxy
    if e1x * e1x + e1y * e1y >= e2x * e2x + e2y * e2y:
        dx, dy = e1x, e1y
    else:
        dx, dy = e2x, e2y
    norm = math.sqrt(dx * dx + dy * dy)
    if norm == 0.0:  # no spread at all: any axis (numpy's SVD gives the first)
        dx, dy = 1.0, 0.0
    else:
        dx, dy = dx / norm, dy / norm
    if dx * (x[n - 1] - x[0]) + dy * (y[n - 1] - y[0]) < 0.0:
        dx, dy = -dx, -dy
    nx, ny = -dy, dx
    tm, hm = _pairwise_sum(t, 0, n) / n, _pairwise_sum(h, 0, n) / n  # numpy's mean, to the bit
    t_min, t_max = t[0], t[0]
    for i in range(n):
        t_min = min(t_min, t[i])
        t_max = max(t_max, t[i])
    along = np.empty(n)
    a_min, a_max, sum_a2, sum_r2, sum_t2, sum_ta = np.inf, -np.inf, 0.0, 0.0, 0.0, 0.0
    for i in range(n):
        u, v = x[i] - cx, y[i] - cy
        a = u * dx + v * dy
        r = u * nx + v * ny
        dt = t[i] - tm
        along[i] = a
        a_min = min(a_min, a)
        a_max = max(a_max, a)
        sum_a2 += a * a
        sum_r2 += r * r
        sum_t2 += dt * dt
        sum_ta += dt * a
    if sum_t2 <= 0.0:
        return False
    speed = sum_ta / sum_t2
    alpha = _pairwise_sum(along, 0, n) / n
    sum_e2 = 0.0
    for i in range(n):
        e = along[i] - alpha - speed * (t[i] - tm)
        sum_e2 += e * e
    dof = max(n - 2, 1)
    out[CX], out[CY], out[DX], out[DY] = cx, cy, dx, dy
    out[ALONG_MIN], out[ALONG_MAX], out[SUM_ALONG2], out[CROSS_SD] = a_min, a_max, sum_a2, math.sqrt(sum_r2 / dof)
    out[N], out[T_MEAN], out[T_MIN], out[T_MAX], out[SUM_T2] = n, tm, t_min, t_max, sum_t2
    out[ALPHA], out[SPEED], out[ALONG_SD], out[HEIGHT] = alpha, speed, math.sqrt(sum_e2 / dof), hm
    return True


@njit(cache=True, error_model="numpy")
def _along(x, y, line):
    """The points' coordinates along ``line``'s direction from its centre."""
    out = np.empty(x.size)
    for i in range(x.size):
        out[i] = (x[i] - line[CX]) * line[DX] + (y[i] - line[CY]) * line[DY]
    return out


@njit(cache=True, error_model="numpy")
def _overlap(a, b):
    """(lo, hi): the stretch of line a (its along coordinates) that line b's extent covers."""
    e0 = (b[CX] + b[DX] * b[ALONG_MIN] - a[CX]) * a[DX] + (b[CY] + b[DY] * b[ALONG_MIN] - a[CY]) * a[DY]
    e1 = (b[CX] + b[DX] * b[ALONG_MAX] - a[CX]) * a[DX] + (b[CY] + b[DY] * b[ALONG_MAX] - a[CY]) * a[DY]
    return max(a[ALONG_MIN], min(e0, e1)), min(a[ALONG_MAX], max(e0, e1))


@njit(cache=True, error_model="numpy")
def _noise_sd(empirical_sd, cov, has_cov, ux, uy):
    """``cross_track._noise_sd``: at least the points' mean position variance along (ux, uy)."""
    if not has_cov or cov.shape[0] == 0:
        return empirical_sd
    total = 0.0
    for p in range(cov.shape[0]):
        total += ux * (cov[p, 0, 0] * ux + cov[p, 0, 1] * uy) + uy * (cov[p, 1, 0] * ux + cov[p, 1, 1] * uy)
    return max(empirical_sd, math.sqrt(total / cov.shape[0]))


@njit(cache=True, error_model="numpy")
def _line_variance(sd, n, offset, spread2):
    return sd * sd * (1.0 / n + offset * offset / spread2)


@njit(cache=True, error_model="numpy")
def _offsets(a, b, max_cross_m, cov_a, cov_b, has_cov, row):
    """``cross_track._offsets`` of piece lines a and b into ``row`` (from its third column); False
    where they give none."""
    dx, dy = a[DX] + b[DX], a[DY] + b[DY]
    norm = math.sqrt(dx * dx + dy * dy)
    dx, dy = dx / norm, dy / norm
    nx, ny = -dy, dx
    lo, hi = _overlap(a, b)
    if hi <= lo:
        return False
    a_mid = 0.5 * (lo + hi)
    mx, my = a[CX] + a[DX] * a_mid, a[CY] + a[DY] * a_mid
    b_mid = (mx - b[CX]) * b[DX] + (my - b[CY]) * b[DY]
    pbx, pby = b[CX] + b[DX] * b_mid, b[CY] + b[DY] * b_mid
    cross = nx * (pbx - mx) + ny * (pby - my)
    if abs(cross) > max_cross_m:
        return False
    row[2], row[3], row[4] = nx, ny, cross
    row[5] = (_line_variance(_noise_sd(a[CROSS_SD], cov_a, has_cov, nx, ny), a[N], a_mid, a[SUM_ALONG2])
              + _line_variance(_noise_sd(b[CROSS_SD], cov_b, has_cov, nx, ny), b[N], b_mid, b[SUM_ALONG2]))
    row[6], row[7] = np.nan, np.nan
    t0, t1 = max(a[T_MIN], b[T_MIN]), min(a[T_MAX], b[T_MAX])
    if t1 > t0:
        ts = 0.5 * (t0 + t1)
        sa = a[ALPHA] + a[SPEED] * (ts - a[T_MEAN])
        sb = b[ALPHA] + b[SPEED] * (ts - b[T_MEAN])
        pax, pay = a[CX] + a[DX] * sa, a[CY] + a[DY] * sa
        pbx, pby = b[CX] + b[DX] * sb, b[CY] + b[DY] * sb
        row[6] = dx * (pbx - pax) + dy * (pby - pay)
        row[7] = (_line_variance(_noise_sd(a[ALONG_SD], cov_a, has_cov, dx, dy), a[N], ts - a[T_MEAN], a[SUM_T2])
                  + _line_variance(_noise_sd(b[ALONG_SD], cov_b, has_cov, dx, dy), b[N], ts - b[T_MEAN], b[SUM_T2]))
    row[8], row[9] = dx, dy
    row[10], row[11] = 0.5 * (a[SPEED] + b[SPEED]), 0.5 * (a[HEIGHT] + b[HEIGHT])
    row[12], row[13] = mx, my
    return True


@njit(cache=True, error_model="numpy")
def _restricted(t, x, y, h, cov, has_cov, along, lo, hi, out_line):
    """The line refitted to the points with ``lo <= along <= hi`` (``trajectory.restrict_line``),
    and those points' covariances; False where it gives none."""
    keep = (along >= lo) & (along <= hi)
    if keep.sum() < 4:
        return False, cov[:0]
    ok = _fit_line(t[keep], x[keep], y[keep], h[keep], out_line)
    return ok, (cov[keep] if has_cov else cov[:0])


@njit(cache=True, error_model="numpy")
def encounter_pieces(t, x, y, h, cov, has_cov, seg_start, seg_radar, cos_max_heading, min_overlap_m, max_cross_m,
                     piece_m):
    """All segment pairs' pieces of one encounter (``time_robust.pairs_part``'s loop).

    Points (t, x, y, h, cov (n, 2, 2); ``has_cov`` False: no covariance floor) in segment order;
    segment s holds points ``seg_start[s]:seg_start[s + 1]`` of radar ``seg_radar[s]``. Returns one
    row per piece (``PIECE_COLUMNS``: the two segments' indices, first the lower radar index, then
    the offsets; ``along_m`` and its variance NaN where the lines share no time), in the order of
    the reference: lines in segment order, pairs (i < j), pieces along the first line."""
    n_seg = seg_radar.size
    lines = np.empty((n_seg, LINE_FIELDS))
    has = np.zeros(n_seg, np.bool_)
    for s in range(n_seg):
        p0, p1 = seg_start[s], seg_start[s + 1]
        has[s] = _fit_line(t[p0:p1], x[p0:p1], y[p0:p1], h[p0:p1], lines[s])
    rows = np.empty((16, len(PIECE_COLUMNS)))
    count = 0
    pa, pb = np.empty(LINE_FIELDS), np.empty(LINE_FIELDS)
    for i in range(n_seg):
        if not has[i]:
            continue
        for j in range(i + 1, n_seg):
            if not has[j]:
                continue
            first, second = (i, j) if seg_radar[i] < seg_radar[j] else (j, i)
            if seg_radar[first] == seg_radar[second]:
                continue
            a, b = lines[first], lines[second]
            if a[DX] * b[DX] + a[DY] * b[DY] < cos_max_heading:
                continue
            lo, hi = _overlap(a, b)
            if hi - lo < min_overlap_m:
                continue
            k = max(1, min(int((hi - lo) // min_overlap_m), int(math.ceil((hi - lo) / piece_m))))
            step = (hi - lo) / k
            a0, a1 = seg_start[first], seg_start[first + 1]
            b0, b1 = seg_start[second], seg_start[second + 1]
            along_a = _along(x[a0:a1], y[a0:a1], a)
            along_b = _along(x[b0:b1], y[b0:b1], a)
            for q in range(k):
                p_lo = lo + q * step
                p_hi = hi if q == k - 1 else lo + (q + 1) * step
                ok_a, ca = _restricted(t[a0:a1], x[a0:a1], y[a0:a1], h[a0:a1], cov[a0:a1], has_cov, along_a, p_lo,
                                       p_hi, pa)
                if not ok_a:
                    continue
                ok_b, cb = _restricted(t[b0:b1], x[b0:b1], y[b0:b1], h[b0:b1], cov[b0:b1], has_cov, along_b, p_lo,
                                       p_hi, pb)
                if not ok_b:
                    continue
                if count == rows.shape[0]:
                    grown = np.empty((2 * count, rows.shape[1]))
                    grown[:count] = rows
                    rows = grown
                if _offsets(pa, pb, max_cross_m, ca, cb, has_cov, rows[count]):
                    rows[count, 0], rows[count, 1] = first, second
                    count += 1
    return rows[:count]
