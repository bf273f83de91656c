"""Biases that move within a window: piecewise-constant blocks in time, and a step search.

Pure maths over the encounters' reduced normal equations (``EncounterResult.S``, ``.g``: the
trajectory already eliminated), linearised at the whole-window constants ``b`` the parametric
estimator converged to (README, "Biases within the window").

**Blocks.** Time is cut into blocks of ``block_s`` seconds aligned to the epoch (1 h blocks
start on the hour, UTC). Block j has its own constants ``b + d_j``. An encounter's information
is split between the blocks its plots fall in, by the share of its plots in each (``f_kj``):
block j gets ``sum_k f_kj S_k`` and ``sum_k f_kj g_k``. The shares sum to 1, so the blocks
together hold exactly the whole-window information; what the split leaves out is the coupling of
a straddling encounter's two parts through their common trajectory (exact would need the
encounter's constants duplicated per block inside its own fit). Neighbouring blocks are tied by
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


def gradients_at(results: list[EncounterResult], b: np.ndarray, b_eval: np.ndarray) -> list[np.ndarray]:
    """Each encounter's gradient moved from the biases it was fitted at (``b_eval``) to ``b``."""
    d = b - b_eval
    return [r.g - r.S @ d[r.params] for r in results]


def _gauge_null(G: np.ndarray, idx: np.ndarray) -> np.ndarray:
    G_active = G[:, idx] if G.size else np.zeros((0, idx.size))
    return null_space(G_active) if G_active.shape[0] else np.eye(idx.size)


def solve_blocks(results: list[EncounterResult], shares: list[dict[int, float]], b: np.ndarray, b_eval: np.ndarray,
                 G: np.ndarray, first_block: int, n_blocks: int, block_s: float, walk_sd: np.ndarray,
                 sigma2: float, plots: np.ndarray) -> Blocks:
    """The blocks' constants ``b + d_j`` (module docstring). ``shares[k]``: block index (from
    ``first_block``) to the share of encounter k's plots in it; ``G``: the gauge rows over all
    parameters; ``walk_sd`` (n,): the random walk's sd per parameter and block; ``sigma2``: the
    residual variance the sds are scaled by; ``plots`` (n_blocks, n): plots per block and
    parameter (reported, not used in the solve)."""
    n = b.size
    J = n_blocks
    grads = gradients_at(results, b, b_eval)
    H = np.zeros((J, n, n))
    g = np.zeros((J, n))
    for r, grad, share in zip(results, grads, shares):
        for j, f in share.items():
            H[j - first_block][np.ix_(r.params, r.params)] += f * r.S
            g[j - first_block, r.params] += f * grad
    active = np.diag(H.sum(axis=0)) > 0
    idx = np.nonzero(active)[0]
    m = idx.size
    if J * m > MAX_BLOCK_PARAMETERS:
        raise ValueError(f"{J} time blocks x {m} constants is too many for one solve: choose longer blocks")
    Z = _gauge_null(G, idx)  # (m, m_free)
    # the full information over blocks x active parameters, then in the gauge's null space per block
    walk = 1.0 / np.asarray(walk_sd, float)[idx] ** 2
    A = np.zeros((J * m, J * m))
    for j in range(J):
        A[j * m:(j + 1) * m, j * m:(j + 1) * m] = H[j][np.ix_(idx, idx)]
    for j in range(J - 1):  # the random walk: (d_{j+1} - d_j)' W (d_{j+1} - d_j)
        a, c = slice(j * m, (j + 1) * m), slice((j + 1) * m, (j + 2) * m)
        A[a, a] += np.diag(walk)
        A[c, c] += np.diag(walk)
        A[a, c] -= np.diag(walk)
        A[c, a] -= np.diag(walk)
    ZJ = np.kron(np.eye(J), Z)
    M = ZJ.T @ A @ ZJ
    rhs = ZJ.T @ g[:, idx].ravel()
    M_inv = np.linalg.pinv(0.5 * (M + M.T), rcond=1e-13, hermitian=True)
    d = ZJ @ (M_inv @ rhs)
    cov_diag = np.einsum("ij,jk,ik->i", ZJ, M_inv, ZJ) * sigma2
    value = np.full((J, n), np.nan)
    sd = np.full((J, n), np.nan)
    value[:, idx] = b[idx][None, :] + d.reshape(J, m)
    sd[:, idx] = np.sqrt(np.maximum(cov_diag.reshape(J, m), 0.0))
    start = (first_block + np.arange(J)) * block_s
    return Blocks(start, block_s, value, sd, plots)


@dataclass(frozen=True)
class JointStep:
    """The best single step of one parameter, from the joint normal equations: as
    ``changes.StepFit`` (time, its sd, level before, step, its sd, |z|, encounters, candidates)."""

    change_time_s: float
    change_time_sd_s: float
    before: float
    delta: float
    delta_sd: float
    z: float
    n: int
    n_candidates: int


def joint_step_search(results: list[EncounterResult], b: np.ndarray, b_eval: np.ndarray, G: np.ndarray, param: int,
                      start_s: np.ndarray, end_s: np.ndarray, sigma2: float, noise_scale2: float = 1.0,
                      period_s: float = 86_400.0, min_side: int = 10, resolution_s: float = 60.0) -> JointStep | None:
    """The likelihood-ratio search for one step in parameter ``param`` (module docstring).
    ``start_s``/``end_s`` (per encounter, NaN where it has no plot of the parameter's radar): the span
    of that radar's plots in each; ``G``: the gauge rows; ``sigma2``: the residual variance;
    ``noise_scale2``: a further variance scale (>= 1, the robust spread of the encounters about the
    null). Candidates every ``resolution_s`` over the spans, one per distinct split, with at least
    ``min_side`` encounters mostly on each side; None when there is none."""
    n = b.size
    grads = gradients_at(results, b, b_eval)
    t0, t1 = np.asarray(start_s, float), np.asarray(end_s, float)
    has = np.array([param in r.params for r in results]) & np.isfinite(t0) & np.isfinite(t1)
    k_idx = np.nonzero(has)[0]
    if k_idx.size < 2 * min_side:
        return None
    # the null's blocks: every constant (H_dd, G_d) and the searched one's daily cycle (X per encounter)
    H_dd = np.zeros((n, n))
    G_d = np.zeros(n)
    for r, grad in zip(results, grads):
        H_dd[np.ix_(r.params, r.params)] += r.S
        G_d[r.params] += grad
    idx = np.nonzero(np.diag(H_dd) > 0)[0]
    Z = _gauge_null(G, idx)
    col = np.zeros((k_idx.size, n))  # S_k[:, p] scattered, per encounter with the parameter
    s_pp = np.zeros(k_idx.size)
    g_p = np.zeros(k_idx.size)
    for i, k in enumerate(k_idx):
        r = results[k]
        j = int(np.nonzero(r.params == param)[0][0])
        col[i, r.params] = r.S[:, j]
        s_pp[i] = r.S[j, j]
        g_p[i] = grads[k][j]
    mid = 0.5 * (t0[k_idx] + t1[k_idx])
    X = np.stack([np.cos(2 * np.pi * mid / period_s), np.sin(2 * np.pi * mid / period_s)], axis=1) \
        if period_s > 0 else np.zeros((k_idx.size, 0))
    colZ = col[:, idx] @ Z  # (K, q)
    H_rr = np.block([[Z.T @ H_dd[np.ix_(idx, idx)] @ Z, colZ.T @ X],
                     [X.T @ colZ, (X * s_pp[:, None]).T @ X]])
    G_r = np.r_[Z.T @ G_d[idx], X.T @ g_p]
    R = np.linalg.pinv(0.5 * (H_rr + H_rr.T), rcond=1e-13, hermitian=True)
    # candidates, and each encounter's share of the radar's span after each
    lo, hi = t0[k_idx], t1[k_idx]
    taus = np.arange(np.floor(lo.min() / resolution_s) * resolution_s, hi.max() + resolution_s, resolution_s)
    U = np.clip((hi[None, :] - taus[:, None]) / np.maximum(hi - lo, 1e-9)[None, :], 0.0, 1.0)
    distinct = np.r_[True, np.any(U[1:] != U[:-1], axis=1)]
    sides = np.minimum((U < 0.5).sum(axis=1), (U > 0.5).sum(axis=1))
    keep = distinct & (sides >= min_side)
    if not keep.any():
        return None
    taus, U = taus[keep], U[keep]
    H_rs = np.concatenate([U @ colZ, U @ (X * s_pp[:, None])], axis=1)  # (candidates, rest)
    H_ss = (U**2) @ s_pp
    G_s = U @ g_p
    a = G_s - H_rs @ (R @ G_r)
    v = H_ss - np.einsum("kp,pq,kq->k", H_rs, R, H_rs)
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
    # the level before: the constant and the cycle with the step fitted, over the encounters mostly before
    rest = R @ (G_r - H_rs[best] * delta)
    d_p = (Z @ rest[:Z.shape[1]])[np.nonzero(idx == param)[0][0]]
    cycle = X @ rest[Z.shape[1]:] if X.shape[1] else np.zeros(k_idx.size)
    pre = U[best] < 0.5
    before = float(b[param] + d_p + np.sum(s_pp[pre] * cycle[pre]) / np.sum(s_pp[pre]))
    return JointStep(float(taus[best]), float(time_sd), before, delta, float(np.sqrt(scale2 / v[best])),
                     float(abs(z[best])), int(k_idx.size), int(taus.size))


def own_spread2(results: list[EncounterResult], own: dict, param: int, spans: np.ndarray, period_s: float) -> float:
    """The squared robust spread (MAD, in their own sds) of the encounters' own estimates of
    ``param`` about the null (a constant and the daily cycle, weighted least squares), never below
    1: a model that fits worse than its sds say does not alarm. ``own``: encounter id to
    ``OwnEstimate``; ``spans`` (K, 2): the radar's span in each encounter."""
    mids, values, sds = [], [], []
    for r, span in zip(results, spans):
        o = own.get(r.encounter_id)
        if o is None or param not in o.params or not np.all(np.isfinite(span)):
            continue
        j = int(np.nonzero(o.params == param)[0][0])
        mids.append(0.5 * (span[0] + span[1]))
        values.append(o.value[j])
        sds.append(np.sqrt(o.cov[j, j]))
    if len(values) < 4:
        return 1.0
    t, y, s = np.array(mids), np.array(values), np.array(sds)
    cols = [np.ones_like(t)] + ([np.cos(2 * np.pi * t / period_s), np.sin(2 * np.pi * t / period_s)] if period_s > 0 else [])
    X = np.stack(cols, axis=1) / s[:, None]
    beta = np.linalg.lstsq(X, y / s, rcond=None)[0]
    r = y / s - X @ beta
    return max(1.0, (1.4826 * float(np.median(np.abs(r)))) ** 2)
