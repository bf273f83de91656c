"""Change alarms: has a radar's constant stepped within a version's window, when, and by how much.

Pure maths over arrays and frames (README, "Biases over time"). The input is one series per
radar and term: every encounter's own estimate of the constant (the parametric estimator's
``own_estimates_``), at the middle of the radar's plots in it, with its standard deviation.
Those are independent (one aircraft each) and as many as the window has encounters, so a step
inside the window shows as a jump in the series, located to the spacing of the encounters.

The test, for one series: the null model is a constant plus a daily cycle (cos and sin of
``drift_period_s``: a thermal drift is not a step); the alternative adds one step at a
candidate time between two consecutive encounters. At each candidate the likelihood ratio of
the two (weighted least squares, the noise scaled by the robust spread of the null residuals
when that exceeds 1) is z^2, z the fitted step over its sd. The largest |z| over the
candidates must exceed the threshold that makes a false alarm rarer than
``false_alarm_rate`` over ``design_nights`` nights of every radar and term: the per-series
level is rate / (radars x terms x nights), shared between the candidates (Bonferroni: exact
when the candidates are independent, conservative as they are not). A step must also exceed
``min_delta`` of its term, so that a tiny significant wobble (model error) does not alarm.
"""

from __future__ import annotations


import numpy as np
import polars as pl
from scipy.stats import norm

from pipeline.config import ChangesConfig
from pipeline.estimators.time_blocks import StepFit


def threshold_z(config: ChangesConfig, n_series: int, n_candidates: int) -> float:
    """The |z| a step must exceed: two-sided normal level rate / (series x nights x candidates)."""
    alpha = config.false_alarm_rate / max(1, n_series * config.design_nights * max(1, n_candidates))
    return float(norm.isf(alpha / 2))


def nuisance(t_s: np.ndarray, period_s: float) -> np.ndarray:
    """The null model's columns at times ``t_s``: a constant, and cos and sin of the drift period."""
    cols = [np.ones_like(t_s)]
    if period_s > 0:
        phase = 2 * np.pi * t_s / period_s
        cols += [np.cos(phase), np.sin(phase)]
    return np.stack(cols, axis=1)


def step_search(start_s, end_s, value, sd, period_s: float = 86_400.0, min_side: int = 10,
                resolution_s: float = 60.0) -> StepFit | None:
    """The likelihood-ratio search for one step in the series of encounter estimates (each over
    ``start_s``..``end_s`` with ``value`` and ``sd``): the candidate time with the largest |z|
    (module docstring); None with too few encounters for one candidate with ``min_side`` on
    each side.

    An encounter that straddles a candidate time sees the step over the part of its span after
    it: its expected value is before + delta * u, u the fraction of its span after the time
    (its plots come at a steady rate). Candidates are every ``resolution_s`` over the spans."""
    t0, t1, y, s = (np.asarray(a, float) for a in (start_s, end_s, value, sd))
    n = y.size
    if n < 2 * min_side:
        return None
    mid = 0.5 * (t0 + t1)
    w = 1.0 / s**2
    X = nuisance(mid, period_s)
    M = np.linalg.pinv(X.T @ (w[:, None] * X))
    r = y - X @ (M @ (X.T @ (w * y)))
    # the noise scale: the robust spread of the null residuals in their own sds, never below 1
    scale2 = max(1.0, (1.4826 * float(np.median(np.abs(r / s)))) ** 2)
    taus = np.arange(np.floor(t0.min() / resolution_s) * resolution_s, t1.max() + resolution_s, resolution_s)
    length = np.maximum(t1 - t0, 1e-9)
    U = np.clip((t1[None, :] - taus[:, None]) / length[None, :], 0.0, 1.0)  # (candidates, encounters)
    # a candidate in a gap of the traffic is the same as the next: one candidate per distinct split
    distinct = np.r_[True, np.any(U[1:] != U[:-1], axis=1)]
    sides = np.minimum((U < 0.5).sum(axis=1), (U > 0.5).sum(axis=1))
    keep = distinct & (sides >= min_side)
    if not keep.any():
        return None
    taus, U = taus[keep], U[keep]
    a = U @ (w * r)  # u'Wr
    B = U @ (w[:, None] * X)  # u'WX
    v = (U**2) @ w - np.einsum("kp,pq,kq->k", B, M, B)  # information of the step beyond the null
    ok = v > 1e-12 * w.sum()
    if not ok.any():
        return None
    taus, U, a, v = taus[ok], U[ok], a[ok], v[ok]
    z = a / np.sqrt(v * scale2)
    best = int(np.argmax(np.abs(z)))
    delta = float(a[best] / v[best])
    # where the likelihood ratio is within 1 of its largest: the change time's interval (its half
    # width as the sd), never below the spread of a time uniform over one candidate step
    near = taus[z[best] ** 2 - z**2 <= 1.0]
    time_sd = max(0.5 * float(near.max() - near.min()), resolution_s / np.sqrt(12.0))
    # the level before: the null part of the model with the step, averaged over the encounters
    # mostly before it
    u = U[best]
    beta = M @ (X.T @ (w * (y - delta * u)))
    pre = u < 0.5
    before = float(np.sum(w[pre] * (X[pre] @ beta)) / np.sum(w[pre]))
    return StepFit(change_time_s=float(taus[best]), change_time_sd_s=float(time_sd), before=before,
                   delta=delta, delta_sd=float(np.sqrt(scale2 / v[best])), z=float(abs(z[best])), n=n,
                   n_candidates=int(taus.size))


def encounter_series(estimator, radar_spans: pl.DataFrame) -> pl.DataFrame:
    """Every used encounter's own estimate of every constant of every radar in it: encounter_id,
    radar, term, start_s, end_s, value, sd. The sds are the fit's (residual variance), not
    inflated for misfit: a step in the window is a misfit, and the search scales the noise by
    the robust spread itself. Encounters the fusion down-weighted are kept: disagreeing with the
    fused value is what a change looks like. ``estimator``: a fitted parametric estimator;
    ``radar_spans``: encounter_id, radar, start_s, end_s (the radar's first and last plot in it)."""
    geom, terms = estimator.geometry_, estimator.terms
    nt = len(terms)
    inflate2 = getattr(estimator, "sd_inflation_", 1.0) ** 2
    rows = {"encounter_id": [], "radar": [], "term": [], "value": [], "sd": []}
    for own in estimator.own_estimates_:
        sd = np.sqrt(np.diag(own.cov) / inflate2)
        for j, p in enumerate(own.params):
            rows["encounter_id"].append(own.encounter_id)
            rows["radar"].append(geom.radars[p // nt])
            rows["term"].append(terms[p % nt])
            rows["value"].append(float(own.value[j]))
            rows["sd"].append(float(sd[j]))
    frame = pl.DataFrame(rows, schema={"encounter_id": pl.Utf8, "radar": pl.Utf8, "term": pl.Utf8,
                                       "value": pl.Float64, "sd": pl.Float64})
    return frame.join(radar_spans, on=["encounter_id", "radar"], how="inner").filter(
        pl.col("sd").is_finite() & (pl.col("sd") > 0))


def find_changes(series: pl.DataFrame, config: ChangesConfig, n_series_network: int | None = None,
                 fits: dict | None = None) -> list[dict]:
    """The significant steps in ``series`` (encounter_series' columns), one per radar and term at
    most: dicts with radar, term, change_time_s, change_time_sd_s, before, after, delta, delta_sd,
    significance, threshold, n_encounters. ``n_series_network``: radars x terms the false-alarm
    rate is shared by (default: the series present). ``fits``: (radar, term) to the best step
    already found (the parametric estimator's search in its joint normal equations, with time
    blocks on: ``time_blocks.StepFit``); then those are judged
    instead of a search over ``series``, with the same threshold and smallest step."""
    if fits is not None:
        items = sorted(fits.items())
        n_series = n_series_network or len(items)
    else:
        groups = series.partition_by(["radar", "term"], as_dict=True, maintain_order=True)
        n_series = n_series_network or len(groups)
        items = [(key, step_search(part["start_s"].to_numpy(), part["end_s"].to_numpy(), part["value"].to_numpy(),
                                   part["sd"].to_numpy(), config.drift_period_s, config.min_encounters_each_side))
                 for key, part in sorted(groups.items())]
    found = []
    for (radar, term), fit in items:
        if fit is None:
            continue
        limit = threshold_z(config, n_series, fit.n_candidates)
        if fit.z <= limit or abs(fit.delta) <= config.min_delta(term):
            continue
        found.append({"radar": radar, "term": term, "change_time_s": fit.change_time_s,
                      "change_time_sd_s": fit.change_time_sd_s, "before": fit.before,
                      "after": fit.before + fit.delta, "delta": fit.delta, "delta_sd": fit.delta_sd,
                      "significance": fit.z, "threshold": limit, "n_encounters": fit.n})
    return found


def is_known(change: dict, known: pl.DataFrame, same_change_s: float) -> bool:
    """Whether ``change`` was reported already: a row of ``known`` (bias_changes) of the same radar
    and term, in the same direction, within max(same_change_s, 3 combined sds) of its time."""
    if known.height == 0:
        return False
    rows = known.filter((pl.col("radar") == change["radar"]) & (pl.col("term") == change["term"]))
    for row in rows.iter_rows(named=True):
        dt = abs(row["change_time"].timestamp() - change["change_time_s"])
        tol = max(same_change_s, 3.0 * float(np.hypot(row["change_time_sd_s"], change["change_time_sd_s"])))
        if dt <= tol and np.sign(row["delta"]) == np.sign(change["delta"]):
            return True
    return False
