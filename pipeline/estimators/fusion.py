"""Fusing encounters: information-weighted, robust to encounters that disagree, with a gauge.

Each encounter gives reduced normal equations ``S_k d = g_k`` for the step ``d`` of
the global bias vector. The fused step solves ``(sum w_k S_k) d = sum w_k g_k``
subject to the gauge ``G (b + d) = 0``, by working in the null space of ``G``.
Encounter weights ``w_k`` are Huber weights on the Mahalanobis distance between
each encounter's own estimate and the fused one. Weak directions (small relative
eigenvalues of the scaled information) are reported, not silently inverted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import null_space

from pipeline.estimators.encounter_fit import EncounterResult


@dataclass(frozen=True)
class Fusion:
    """The fused Gauss-Newton step of the global biases, its covariance, the residual variance, the
    encounters' robust weights, which parameters the data sees and the weak directions."""
    step: np.ndarray  # update of the global bias vector (NaN where no data)
    cov: np.ndarray  # covariance of the biases, scaled by the residual variance
    sigma2: float  # residual variance of the normalised residuals
    weights: np.ndarray  # per encounter
    active: np.ndarray  # bool per parameter: seen by some data
    weak_directions: list[tuple[float, dict[int, float]]]  # relative eigenvalue, {param: loading}
    spread: float = float("nan")  # sqrt(sum w d2 / sum w dof): the encounters' own estimates about the fused one


def _sum_information(results: list[EncounterResult], n: int, weights: np.ndarray):
    S = np.zeros((n, n))
    g = np.zeros(n)
    for w, r in zip(weights, results):
        if w == 0:
            continue
        S[np.ix_(r.params, r.params)] += w * r.S
        g[r.params] += w * r.g
    return S, g


def _solve(S: np.ndarray, g: np.ndarray, Z: np.ndarray, weak_ratio: float):
    """Step and unscaled covariance in the gauge's null space, with the scaled eigenvalues."""
    M = Z.T @ S @ Z
    scale = 1.0 / np.sqrt(np.maximum(np.diag(M), 1e-300))
    Mn = M * scale[:, None] * scale[None, :]
    lam, V = np.linalg.eigh(Mn)
    top = max(lam.max(), 1e-300)
    keep = lam > 1e-14 * top
    inv = (V[:, keep] / lam[keep]) @ V[:, keep].T
    inv = inv * scale[:, None] * scale[None, :]
    step = Z @ (inv @ (Z.T @ g))
    cov = Z @ inv @ Z.T
    weak = []
    for value, vec in zip(lam / top, V.T):
        if value < weak_ratio:
            loading = Z @ (vec * scale)
            loading = loading / np.max(np.abs(loading))
            weak.append((float(value), {i: float(x) for i, x in enumerate(loading) if abs(x) > 0.2}))
    return step, cov, weak


def gauge_matrix(n_radars: int, terms: tuple[str, ...], active: np.ndarray, kind: str, reference: int | None) -> np.ndarray:
    """Constraints G b = 0: the time biases sum to zero over radars, or the reference radar's is zero."""
    nt = len(terms)
    rows = []
    if "time" in terms:
        t = terms.index("time")
        row = np.zeros(n_radars * nt)
        if kind == "reference":
            row[reference * nt + t] = 1.0
        else:
            for radar in range(n_radars):
                if active[radar * nt + t]:
                    row[radar * nt + t] = 1.0
        rows.append(row)
    return np.array(rows).reshape(len(rows), n_radars * nt)


def fuse(
    results: list[EncounterResult],
    b: np.ndarray,
    G: np.ndarray,
    outlier_sd: float,
    weak_ratio: float,
    reweight_iterations: int = 4,
) -> Fusion:
    """Fuse the encounters' reduced normal equations at biases ``b`` under the gauge ``G``, re-
    weighting encounters whose own estimate is more than ``outlier_sd`` from the fused one."""
    n = b.size
    weights = np.ones(len(results))
    S, g = _sum_information(results, n, weights)
    active = np.diag(S) > 0
    idx = np.nonzero(active)[0]
    # null space of the gauge restricted to the active parameters; the step keeps G (b + d) = G b
    G_active = G[:, idx] if G.size else np.zeros((0, idx.size))
    Z = null_space(G_active) if G_active.shape[0] else np.eye(idx.size)
    correction = np.zeros(idx.size)
    if G_active.shape[0]:  # move b onto the gauge if it is off it
        correction = -np.linalg.lstsq(G_active, G_active @ b[idx], rcond=None)[0]
    sigma2 = 1.0
    for _ in range(reweight_iterations + 1):
        S, g = _sum_information(results, n, weights)
        step_a, cov_a, weak = _solve(S[np.ix_(idx, idx)], g[idx] - S[np.ix_(idx, idx)] @ correction, Z, weak_ratio)
        step_a = step_a + correction
        step_a_full = np.zeros(n)
        step_a_full[idx] = step_a
        rss = sum(
            w * (r.rss - 2 * r.g @ step_a_full[r.params] + step_a_full[r.params] @ r.S @ step_a_full[r.params])
            for w, r in zip(weights, results)
        )
        dof = sum(w * (r.n_residuals - r.n_trajectory) for w, r in zip(weights, results)) - idx.size
        sigma2 = rss / dof if dof > 0 else float("nan")
        step = np.zeros(n)
        step[idx] = step_a
        new_weights = np.empty(len(results))
        d2_all, dof_all = np.empty(len(results)), np.empty(len(results))
        for k, r in enumerate(results):
            disc = r.own_cov @ (r.g - r.S @ step[r.params])  # own estimate minus the fused one
            d2 = float(disc @ r.S @ disc) / sigma2
            dof_k = max(float(np.trace(r.S @ r.own_cov)), 1.0)
            d2_all[k], dof_all[k] = d2, dof_k
            z = np.sqrt(d2 / dof_k)
            new_weights[k] = 1.0 if z <= outlier_sd else outlier_sd / z
        if np.allclose(new_weights, weights, atol=1e-3):
            weights = new_weights
            break
        weights = new_weights
    cov = np.full((n, n), np.nan)
    cov[np.ix_(idx, idx)] = cov_a * sigma2
    step_full = np.full(n, np.nan)
    step_full[idx] = step_a
    weak_global = [(v, {int(idx[i]): x for i, x in load.items()}) for v, load in weak]
    # the encounters' spread about the fused estimate, in their own sds, robustly weighted: a few
    # outlying encounters (down-weighted) barely move it, a model that does not fit moves it a lot
    spread = float(np.sqrt(np.sum(weights * d2_all) / max(float(np.sum(weights * dof_all)), 1.0)))
    return Fusion(step_full, cov, sigma2, weights, active, weak_global, spread)
