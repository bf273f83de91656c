"""The field estimators' height fit over many encounters: compiled, or in numpy batches bit for bit the plain fit.

Each encounter's height unknowns come from one linearised fit at zero biases with the
encounter's own constants free (``encounter_heights.fit_heights``,
``encounter_fit.at_fitted_heights``): ``fit_encounter(..., linearized=True)``, in compiled
loops or in plain numpy as ``settings.compiled`` says (``parametric.compiled_fits``, one
setting for every encounter fit). The compiled fit is ``EncounterModel.compiled_fit`` and the
height elimination of ``fit_encounter``, one encounter at a time (its numbers are
``fit_encounter(..., compiled=True)``'s to the last bit, ~1e-13 from the plain fit's).

The plain fit of one encounter is a few hundred small numpy calls, and their per-call cost,
not the arithmetic, was its time. So here the per-plot work of all the encounters with the
same number of border unknowns is done in single calls over their plots put end to end, by
the same code (``EncounterModel.evaluate`` and ``initial_equations`` on a model of the
concatenation, whose spline numbers every encounter's coefficients apart); what sums over one
encounter's plots or solves its equations is still one call per encounter, with the same
operands. So every number is the plain fit's to the last bit
(``tests/estimators/test_height_batch.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solveh_banded

from pipeline.estimators.encounter_fit import (
    EncounterData, EncounterModel, FitSettings, HeightElimination, eliminate_heights, eliminate_spline,
)
from pipeline.estimators.measurement import NetworkGeometry, PlotPoints
from pipeline.estimators.trajectory import BAND, Spline, band_accumulate, scatter_rows


BATCH_PLOTS = 2048  # plots per batch: enough to spread the per-call cost, few enough for the cache (1.5x faster than 16k)


@dataclass(frozen=True)
class OwnHeights:
    """One encounter's heights from the linearised fit with its own constants free: the model (its
    ``heights`` profile and ``height_basis``), the elimination (``own``, ``cov``, ``gain``) and the own
    constants' covariance."""
    model: EncounterModel
    heights: HeightElimination
    own_cov: np.ndarray


def own_heights(encounters: list[EncounterData], geom: NetworkGeometry, settings: FitSettings) -> list[OwnHeights]:
    """Every encounter's height unknowns as ``fit_encounter(d, geom, settings, zeros, linearized=True)``
    fits them (``height_own``, ``height_cov``, ``height_gain``, ``own_cov`` equal to its bits), in the
    order of ``encounters``: with ``settings.compiled`` one compiled fit per encounter, otherwise the
    plain numpy fit in batches of encounters with as many border unknowns."""
    if not settings.height_terms:
        raise ValueError("own_heights needs height unknowns (heights.terms)")
    models = [EncounterModel(d, geom, settings) for d in encounters]
    if settings.compiled:
        return [_compiled_fit(m, settings) for m in models]
    out: list[OwnHeights | None] = [None] * len(models)
    groups: dict[int, list[list[int]]] = {}
    for i, m in enumerate(models):  # batches of about BATCH_PLOTS plots: their arrays stay in the cache
        batches = groups.setdefault(m.nb, [[]])
        if batches[-1] and sum(models[j].data.n_plots for j in batches[-1]) + m.data.n_plots > BATCH_PLOTS:
            batches.append([])
        batches[-1].append(i)
    for idx in (b for batches in groups.values() for b in batches):
        for i, fitted in zip(idx, _fit_batch([models[i] for i in idx], geom, settings)):
            out[i] = fitted
    return out


def _own_prior(model: EncounterModel, settings: FitSettings) -> np.ndarray:
    """The weak priors (inverse variances) of the encounter's own constants, as ``fit_encounter``'s."""
    return np.array([1.0 / settings.prior_sd[t] ** 2 for t in settings.terms] * model.radars.size)


def _compiled_fit(model: EncounterModel, settings: FitSettings) -> OwnHeights:
    """``fit_encounter(..., zeros, linearized=True, compiled=True)``'s heights: the compiled fit, then its
    height elimination and own covariance (the same calls, so the same bits)."""
    _, _, S, g, _, _, hpar = model.compiled_fit(np.zeros(model.nb), linearized=True)
    prior = _own_prior(model, settings)
    h = eliminate_heights(S, g, hpar, model.nh, prior)
    return OwnHeights(model, h, np.linalg.inv(h.S + np.diag(prior)))


class _Concatenated(Spline):
    """The splines of several encounters as one: per plot its encounter's knots, and coefficient
    indices numbered on from the previous encounter's."""

    def __init__(self, splines: list[Spline], n_plots: np.ndarray):
        self.t0 = np.repeat([s.t0 for s in splines], n_plots)
        self.h = np.repeat([s.h for s in splines], n_plots)
        self.k = np.repeat([s.k for s in splines], n_plots)
        first = np.cumsum([0] + [s.n_coef for s in splines])
        self.n_coef = int(first[-1])
        self.first = np.repeat(first[:-1], n_plots)

    def basis(self, t: np.ndarray):
        i, b, db = super().basis(t)
        return i + self.first, b, db


class _Batch(EncounterModel):
    """An EncounterModel over the plots of several encounters with the same biases (same ``nb``) put
    end to end: what it computes per plot is what each encounter's own model computes."""

    def __init__(self, models: list[EncounterModel], geom: NetworkGeometry, settings: FitSettings):
        cat = np.concatenate
        self.models, self.geom, self.settings = models, geom, settings
        data = [m.data for m in models]
        pts = [d.points for d in data]
        points = PlotPoints(cat([p.radar for p in pts]), cat([p.measured_xy for p in pts]),
                            cat([p.measured_up for p in pts]), cat([p.slopes for p in pts]))
        self.data = EncounterData("", cat([d.time_s for d in data]), cat([d.range_m for d in data]),
                                  cat([d.azimuth_deg for d in data]), points, cat([d.height_m for d in data]))
        self.n_plots = np.array([d.n_plots for d in data])
        self.plot_start = np.r_[0, np.cumsum(self.n_plots)]
        self.local_radar = cat([m.local_radar for m in models])
        self.nb, self.nh = models[0].nb, models[0].nh
        self.spline = _Concatenated([m.spline for m in models], self.n_plots)
        self.nc = 2 * self.spline.n_coef
        self.coef_start = np.r_[0, np.cumsum([m.nc for m in models])]
        self.penalty_scale = models[0].penalty_scale
        self.sigma_r, self.sigma_a = cat([m.sigma_r for m in models]), cat([m.sigma_a for m in models])
        self.height_basis = cat([m.height_basis for m in models])
        self.__dict__["penalty"] = np.concatenate([m.penalty for m in models], axis=1)

    def height_change(self, hpar: list[np.ndarray]) -> np.ndarray:
        """Per plot, its true height minus its reported one at each encounter's height unknowns."""
        return np.concatenate([m.height_change(h) for m, h in zip(self.models, hpar)])

    def plots(self, i: int) -> slice:
        return slice(self.plot_start[i], self.plot_start[i + 1])

    def coefs(self, i: int) -> slice:
        return slice(self.coef_start[i], self.coef_start[i + 1])


def _fit_batch(models: list[EncounterModel], geom: NetworkGeometry, settings: FitSettings) -> list[OwnHeights]:
    """``_plain_fit(model, zeros, linearized=True)`` and ``fit_encounter``'s height elimination for
    encounters with the same ``nb``."""
    batch = _Batch(models, geom, settings)
    b_local = np.zeros(batch.nb)
    ab, rhs = batch.initial_equations(b_local)
    coef = np.concatenate([solveh_banded(ab[:, batch.coefs(i)], rhs[batch.coefs(i)], lower=False).ravel()
                           for i in range(len(models))])
    hpar = [m.height_prior_mean.copy() for m in models]
    # EncounterModel.normal_equations(coef, hpar, b_local, robust=False): its per-plot part over the
    # batch, its sums over an encounter's plots and its priors per encounter
    e, jc, jx, base, _ = batch.evaluate(coef, hpar, b_local)
    w = np.ones_like(e)
    ab = band_accumulate(batch.nc, base, jc, w) + batch.penalty
    we = w * e
    g_c = scatter_rows(batch.nc, base, np.matmul(we[:, None, :], jc)[:, 0, :])
    wjx = jx * w[:, :, None]
    h_cx = scatter_rows(batch.nc, base, np.matmul(jc.transpose(0, 2, 1), wjx))
    out = []
    for i, m in enumerate(models):
        c, p = batch.coefs(i), batch.plots(i)
        ab_i = ab[:, c]
        ab_i[BAND] += 1e-12 * (ab_i[BAND].max() or 1.0)
        g_c_i = g_c[c] - m.spline.second_differences(coef[c].reshape(-1, 2), m.penalty_scale)
        h_xx = np.tensordot(jx[p], wjx[p], axes=([0, 1], [0, 1]))
        g_x = np.tensordot(jx[p], we[p], axes=([0, 1], [0, 1]))
        h_xx[: m.nh, : m.nh] += np.diag(m.height_prior)
        g_x[: m.nh] -= m.height_prior * (hpar[i] - m.height_prior_mean)
        _, S, g = eliminate_spline(ab_i, g_c_i, h_cx[c], h_xx, g_x)
        prior = _own_prior(m, settings)
        h = eliminate_heights(S, g, hpar[i], m.nh, prior)
        out.append(OwnHeights(m, h, np.linalg.inv(h.S + np.diag(prior))))
    return out
