"""Biases that move within a window: piecewise-constant blocks in time, and a step search.

Pure maths over the encounters' reduced normal equations (``EncounterResult.S``, ``.g``: the
trajectory already eliminated), linearised at the whole-window constants ``b`` the parametric
estimator converged to (README, "Biases within the window").

**Blocks.** Time is cut into blocks of ``block_s`` seconds aligned to the epoch (1 h blocks
start on the hour, UTC). Block j has its own constants ``b + d_j``. An encounter whose plots
fall in several blocks measures the plot-weighted mean of their constants: with ``f_kj`` the
share of its plots in block j, its constants are ``sum_j f_kj d_j``, so it adds
``f_k f_k' (x) S_k`` to the information and ``f_k (x) g_k`` to the gradient. The shares sum to
1: constants equal in every block give exactly the whole-window fit. What this leaves out: the
shares are the encounter's over all its plots, not per radar, and within the encounter the
plots before and after a boundary are not told apart (exact would need the encounter's constants
duplicated per block inside its own fit, ``encounter_fit``). Neighbouring blocks are tied by
a Gaussian random walk, ``d_{j+1} - d_j ~ N(0, q^2)`` per term (``q`` a configuration value: how
far a constant may plausibly move from one block to the next). Blocks without plots are carried
by the walk (their sd grows away from the data). The gauge (time biases summing to zero, or a
reference radar) holds in every block. One linear solve, size blocks x parameters.

**Step search.** For one parameter (a term of a radar) the null model is the whole-window
constants of every radar plus a daily cycle (cos and sin of ``period_s``) of the searched one;
the alternative adds a step at a candidate time. An encounter whose span of that radar's plots
straddles the candidate sees the step over the share of that span after it. The likelihood
ratio at each candidate is z^2, z the fitted step over its sd, computed from the joint normal
equations (every other constant re-estimated with the step), not from each encounter's own
estimate alone (``pipeline.products.changes.step_search`` does that: the same model and
candidates, but one series per term, blind to what the encounters' constants share).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
from scipy.linalg import null_space

from pipeline.estimators.encounter_fit import EncounterResult

MAX_BLOCK_PARAMETERS = 20_000  # blocks x parameters: a dense solve beyond this is too slow for the driver

_UNITS = {"s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "d": 86400.0}


def parse_duration(text: str | float | int) -> float:
    """Seconds in ``text``: a number of seconds, or a number with a unit s, min (or m), h, d
    ("1h", "30min", "900"); 0 or "off": no blocks."""
    if isinstance(text, (int, float)):
        value = float(text)
    else:
        t = text.strip().lower()
        if t in ("off", "none", "0", ""):
            return 0.0
        m = re.fullmatch(r"([0-9]*\.?[0-9]+)\s*(s|sec|m|min|h|d)?", t)
        if not m:
            raise ValueError(f"cannot read the duration {text!r}: give e.g. 1h, 30min, 900s or 0 (off)")
        value = float(m.group(1)) * _UNITS[m.group(2) or "s"]
    if value < 0:
        raise ValueError(f"a duration must not be negative, not {text!r}")
    return value


@dataclass(frozen=True)
class Blocks:
    """The blocks' constants: ``start_s`` (J,) block starts, ``block_s`` their length, ``value`` and
    ``sd`` (J, n) per block and parameter (NaN where no data reaches), ``n_plots`` (J, n) plots of the
    parameter's radar in the block (encounters used)."""

    start_s: np.ndarray
    block_s: float
    value: np.ndarray
    sd: np.ndarray
    n_plots: np.ndarray
    spread: float = float("nan")  # the encounters' own estimates about the blocks, in their sds (1: fits)
    inflation: float = 1.0  # the factor the sds were multiplied by (the spread, above the limit)


def gradients_at(results: list[EncounterResult], b: np.ndarray, b_eval: np.ndarray) -> list[np.ndarray]:
    """Each encounter's gradient moved from the biases it was fitted at (``b_eval``) to ``b``."""
    d = b - b_eval
    return [r.g - r.S @ d[r.params] for r in results]


def _gauge_null(G: np.ndarray, idx: np.ndarray) -> np.ndarray:
    G_active = G[:, idx] if G.size else np.zeros((0, idx.size))
    return null_space(G_active) if G_active.shape[0] else np.eye(idx.size)


def solve_blocks(results: list[EncounterResult], shares: list[dict[int, float]], b: np.ndarray, b_eval: np.ndarray,
                 G: np.ndarray, first_block: int, n_blocks: int, block_s: float, walk_sd: np.ndarray,
                 sigma2: float, plots: np.ndarray, inflate_above: float = float("inf")) -> Blocks:
    """The blocks' constants ``b + d_j`` (module docstring). ``shares[k]``: block index (from
    ``first_block``) to the share of encounter k's plots in it; ``G``: the gauge rows over all
    parameters; ``walk_sd`` (n,): the random walk's sd per parameter and block; ``sigma2``: the
    residual variance the sds are scaled by; ``plots`` (n_blocks, n): plots per block and
    parameter (reported, not used in the solve); ``inflate_above``: the misfit limit
    (``parametric.misfit_inflate_above``). Encounters count at full weight."""
    n = b.size
    J = n_blocks
    grads = gradients_at(results, b, b_eval)
    seen = np.zeros(n, bool)
    for r in results:
        seen[r.params] |= np.diag(r.S) > 0
    idx = np.nonzero(seen)[0]
    m = idx.size
    if J * m > MAX_BLOCK_PARAMETERS:
        raise ValueError(f"{J} time blocks x {m} constants is too many for one solve: choose longer blocks")
    loc = np.full(n, -1)
    loc[idx] = np.arange(m)
    Z = _gauge_null(G, idx)  # (m, m_free)
    # an encounter measures the plot-weighted mean of its blocks' constants: information f f' (x) S_k
    A = np.zeros((J * m, J * m))
    g = np.zeros(J * m)
    for r, grad, share in zip(results, grads, shares):
        keep = loc[r.params] >= 0
        cols = loc[r.params[keep]]
        S_k, g_k = r.S[np.ix_(keep, keep)], grad[keep]
        for j, f in share.items():
            rows = (j - first_block) * m + cols
            g[rows] += f * g_k
            for j2, f2 in share.items():
                A[np.ix_(rows, (j2 - first_block) * m + cols)] += f * f2 * S_k
    walk = 1.0 / np.asarray(walk_sd, float)[idx] ** 2
    for j in range(J - 1):  # the random walk: (d_{j+1} - d_j)' W (d_{j+1} - d_j)
        a, c = slice(j * m, (j + 1) * m), slice((j + 1) * m, (j + 2) * m)
        A[a, a] += np.diag(walk)
        A[c, c] += np.diag(walk)
        A[a, c] -= np.diag(walk)
        A[c, a] -= np.diag(walk)
    ZJ = np.kron(np.eye(J), Z)
    M = ZJ.T @ A @ ZJ
    rhs = ZJ.T @ g
    M_inv = np.linalg.pinv(0.5 * (M + M.T), rcond=1e-13, hermitian=True)
    d = ZJ @ (M_inv @ rhs)
    cov_diag = np.sum((ZJ @ M_inv) * ZJ, axis=1) * sigma2  # a product, not a cubic loop
    value = np.full((J, n), np.nan)
    sd = np.full((J, n), np.nan)
    value[:, idx] = b[idx][None, :] + d.reshape(J, m)
    sd[:, idx] = np.sqrt(np.maximum(cov_diag.reshape(J, m), 0.0))
    # the encounters' spread about the blocks (as the fusion's about the constants): above
    # ``inflate_above`` the sds are multiplied by it, a model that does not fit claims no precision
    step = np.zeros((J, n))
    step[:, idx] = d.reshape(J, m)
    d2 = dof = 0.0
    for r, grad, share in zip(results, grads, shares):
        d_k = sum(f * step[j - first_block, r.params] for j, f in share.items())
        disc = r.own_cov @ (grad - r.S @ d_k)
        d2 += float(disc @ r.S @ disc) / sigma2
        dof += max(float(np.trace(r.S @ r.own_cov)), 1.0)
    spread = float(np.sqrt(d2 / max(dof, 1.0)))
    inflation = spread if spread > inflate_above else 1.0
    start = (first_block + np.arange(J)) * block_s
    return Blocks(start, block_s, value, sd * inflation, plots, spread, inflation)


@dataclass(frozen=True)
class StepFit:
    """The best single step in one series or of one parameter (``products.changes.step_search``
    over encounters' own estimates, or ``joint_step_search`` in the joint normal equations): when, the sd
    of that time, the level before, the step's size and sd, |z|, the encounters and the candidate
    times searched."""

    change_time_s: float
    change_time_sd_s: float
    before: float
    delta: float
    delta_sd: float
    z: float
    n: int
    n_candidates: int


class JointSystem:
    """The null's normal equations for step searches: every constant (in the gauge's null space)
    plus nuisance columns, each a parameter times a per-encounter multiplier (the daily cycle's cos
    and sin, a step already found). Built once per set of columns; ``rest`` are their unknowns."""

    def __init__(self, results: list[EncounterResult], b: np.ndarray, b_eval: np.ndarray, G: np.ndarray,
                 columns: list[tuple[int, np.ndarray]]):
        n = b.size
        self.results, self.b, self.n = results, b, n
        self.grads = gradients_at(results, b, b_eval)
        H = np.zeros((n, n))
        g = np.zeros(n)
        for r, grad in zip(results, self.grads):
            H[np.ix_(r.params, r.params)] += r.S
            g[r.params] += grad
        self.idx = np.nonzero(np.diag(H) > 0)[0]
        self.Z = _gauge_null(G, self.idx)
        self.columns = columns
        params = sorted({p for p, _ in columns})
        self._cols = {p: self.column(p) for p in params}
        Hc = np.stack([(h[:, None] * self._cols[p]).sum(axis=0) for p, h in columns], axis=1) if columns \
            else np.zeros((n, 0))  # (n, c): sum_k h_k S_k[:, p]
        Hcc = np.array([[np.sum(h1 * h2 * self.pair(p1, p2)) for p2, h2 in columns] for p1, h1 in columns]).reshape(
            len(columns), len(columns))
        Gc = np.array([np.sum(h * self.grad(p)) for p, h in columns])
        Zi = self.Z
        Hdd = Zi.T @ H[np.ix_(self.idx, self.idx)] @ Zi
        Hdc = Zi.T @ Hc[self.idx]
        Hrr = np.block([[Hdd, Hdc], [Hdc.T, Hcc]])
        self.G_r = np.r_[Zi.T @ g[self.idx], Gc]
        self.R = np.linalg.pinv(0.5 * (Hrr + Hrr.T), rcond=1e-13, hermitian=True)

    def column(self, p: int) -> np.ndarray:
        """(K, n): each encounter's S_k[:, p] over all parameters (0 where p is not in it)."""
        out = np.zeros((len(self.results), self.n))
        for k, r in enumerate(self.results):
            j = np.nonzero(r.params == p)[0]
            if j.size:
                out[k, r.params] = r.S[:, j[0]]
        return out

    def pair(self, p: int, q: int) -> np.ndarray:
        """(K,): each encounter's S_k[p, q]."""
        return (self._cols[p] if p in self._cols else self.column(p))[:, q]

    def grad(self, p: int) -> np.ndarray:
        """(K,): each encounter's gradient of p at b."""
        out = np.zeros(len(self.results))
        for k, (r, grad) in enumerate(zip(self.results, self.grads)):
            j = np.nonzero(r.params == p)[0]
            if j.size:
                out[k] = grad[j[0]]
        return out

    def cross(self, p: int, col_p: np.ndarray) -> np.ndarray:
        """(K, rest): per encounter, the rest's information with a unit column of parameter p."""
        colZ = col_p[:, self.idx] @ self.Z
        extra = [h * col_p[:, q] for q, h in self.columns]
        return np.concatenate([colZ, np.stack(extra, axis=1) if extra else np.zeros((colZ.shape[0], 0))], axis=1)


def joint_step_search(system: JointSystem, param: int, start_s: np.ndarray, end_s: np.ndarray, sigma2: float,
                      noise_scale2: float = 1.0, min_side: int = 10, resolution_s: float = 60.0) -> StepFit | None:
    """The likelihood-ratio search for one step in parameter ``param`` (module docstring), the null
    being ``system`` (every constant, the daily cycle, steps already found). ``start_s``/``end_s``
    (per encounter, NaN where it has no plot of the parameter's radar): the span of that radar's
    plots in each; ``sigma2``: the residual variance; ``noise_scale2``: a further variance scale
    (>= 1, the robust spread of the encounters about the null). Candidates every ``resolution_s``
    over the spans, one per distinct split, with at least ``min_side`` encounters mostly on each
    side; None when there is none."""
    t0, t1 = np.asarray(start_s, float), np.asarray(end_s, float)
    col_p = system.column(param)
    s_pp = col_p[:, param]
    has = (s_pp > 0) & np.isfinite(t0) & np.isfinite(t1)
    k_idx = np.nonzero(has)[0]
    if k_idx.size < 2 * min_side:
        return None
    lo, hi = t0[k_idx], t1[k_idx]
    taus = np.arange(np.floor(lo.min() / resolution_s) * resolution_s, hi.max() + resolution_s, resolution_s)
    U = np.clip((hi[None, :] - taus[:, None]) / np.maximum(hi - lo, 1e-9)[None, :], 0.0, 1.0)
    distinct = np.r_[True, np.any(U[1:] != U[:-1], axis=1)]
    sides = np.minimum((U < 0.5).sum(axis=1), (U > 0.5).sum(axis=1))
    keep = distinct & (sides >= min_side)
    if not keep.any():
        return None
    taus, U = taus[keep], U[keep]
    cross = system.cross(param, col_p)[k_idx]  # (K, rest)
    H_rs = U @ cross
    H_ss = (U**2) @ s_pp[k_idx]
    G_s = U @ system.grad(param)[k_idx]
    R, G_r = system.R, system.G_r
    a = G_s - H_rs @ (R @ G_r)
    v = H_ss - np.sum((H_rs @ R) * H_rs, axis=1)
    ok = v > 1e-12 * max(float(s_pp.sum()), 1e-300)
    if not ok.any():
        return None
    taus, U, H_rs, a, v = taus[ok], U[ok], H_rs[ok], a[ok], v[ok]
    scale2 = sigma2 * max(noise_scale2, 1.0)
    z = a / np.sqrt(v * scale2)
    best = int(np.argmax(np.abs(z)))
    delta = float(a[best] / v[best])
    near = taus[z[best] ** 2 - z**2 <= 1.0]
    time_sd = max(0.5 * float(near.max() - near.min()), resolution_s / np.sqrt(12.0))
    # the level before: the constant and the null's columns of this parameter with the step fitted,
    # averaged (by information) over the encounters mostly before it
    rest = R @ (G_r - H_rs[best] * delta)
    nz = system.Z.shape[1]
    d_p = (system.Z @ rest[:nz])[np.nonzero(system.idx == param)[0][0]]
    level = np.zeros(k_idx.size)
    for c, (q, h) in enumerate(system.columns):
        if q == param:
            level += rest[nz + c] * h[k_idx]
    pre = U[best] < 0.5
    w = s_pp[k_idx]
    before = float(system.b[param] + d_p + np.sum(w[pre] * level[pre]) / np.sum(w[pre]))
    return StepFit(float(taus[best]), float(time_sd), before, delta, float(np.sqrt(scale2 / v[best])),
                     float(abs(z[best])), int(k_idx.size), int(taus.size))


def search_steps(results: list[EncounterResult], b: np.ndarray, b_eval: np.ndarray, G: np.ndarray,
                 params: list[int], spans: dict[int, np.ndarray], sigma2: float, scales2: dict[int, float],
                 period_s: float, min_side: int, significant) -> dict[int, StepFit]:
    """The best single step of each parameter in ``params``, found greedily: the most significant
    step of any parameter first; if ``significant(param, step)`` holds it joins the null (its column
    fixed at its time) and the others are searched again, until none is significant. A step in one
    constant leaks into the others through the encounters they share, so searching each against a
    null without it would see echoes of it. ``spans[p]`` (K, 2): the span of p's radar in each
    encounter; ``scales2[p]``: the noise scale of p's search."""
    columns: list[tuple[int, np.ndarray]] = []
    for p in params:
        mid = spans[p].mean(axis=1)
        mid = np.where(np.isfinite(mid), mid, 0.0)
        if period_s > 0:
            columns += [(p, np.cos(2 * np.pi * mid / period_s)), (p, np.sin(2 * np.pi * mid / period_s))]
    found: dict[int, StepFit] = {}
    best_of: dict[int, StepFit] = {}
    while True:
        system = JointSystem(results, b, b_eval, G, columns)
        best_of = {}
        for p in params:
            if p in found:
                continue
            fit = joint_step_search(system, p, spans[p][:, 0], spans[p][:, 1], sigma2, scales2.get(p, 1.0), min_side)
            if fit is not None:
                best_of[p] = fit
        hits = [(fit.z, p) for p, fit in best_of.items() if significant(p, fit)]
        if not hits:
            break
        _, p = max(hits)
        fit = best_of[p]
        found[p] = fit
        t0, t1 = spans[p][:, 0], spans[p][:, 1]
        u = np.clip((t1 - fit.change_time_s) / np.maximum(t1 - t0, 1e-9), 0.0, 1.0)
        columns.append((p, np.where(np.isfinite(u), u, 0.0)))
    return {**best_of, **found}


def own_spread2(results: list[EncounterResult], own: dict, param: int, spans: np.ndarray, period_s: float,
                inflation: float = 1.0) -> float:
    """The squared robust spread (MAD, in their own sds) of the encounters' own estimates of
    ``param`` about the null (a constant and the daily cycle, weighted least squares), never below
    1: a model that fits worse than its sds say does not alarm. ``own``: encounter id to
    ``OwnEstimate``; ``spans`` (K, 2): the radar's span in each encounter; ``inflation``: the misfit
    factor the own estimates' sds carry, divided out (as ``changes.encounter_series`` does: the
    search's own scale is the guard)."""
    mids, values, sds = [], [], []
    for r, span in zip(results, spans):
        o = own.get(r.encounter_id)
        if o is None or param not in o.params or not np.all(np.isfinite(span)):
            continue
        j = int(np.nonzero(o.params == param)[0][0])
        mids.append(0.5 * (span[0] + span[1]))
        values.append(o.value[j])
        sds.append(np.sqrt(o.cov[j, j]) / inflation)
    if len(values) < 4:
        return 1.0
    t, y, s = np.array(mids), np.array(values), np.array(sds)
    cols = [np.ones_like(t)] + ([np.cos(2 * np.pi * t / period_s), np.sin(2 * np.pi * t / period_s)] if period_s > 0 else [])
    X = np.stack(cols, axis=1) / s[:, None]
    beta = np.linalg.lstsq(X, y / s, rcond=None)[0]
    r = y / s - X @ beta
    return max(1.0, (1.4826 * float(np.median(np.abs(r)))) ** 2)
