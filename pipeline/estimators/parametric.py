"""Estimator 1, parametric: per-radar constants from per-encounter fits, fused.

Rounds (design.md): the driver holds the global biases ``b``; every encounter, a
task on the cluster, fits its trajectory at ``b`` and returns its reduced normal
equations; the driver fuses them into a step of ``b``. Round 0 is linearised at the
measured positions (the ``linearized`` variant stops there, after re-weighting the
encounters); the ``nonlinear`` variant goes on with robust Gauss-Newton rounds until
the step is below ``tolerance_sd`` standard deviations. The exact joint solution
comes out of it, not a mean of per-encounter estimates.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline.config import ChangesConfig, GaugeConfig, HeightsConfig, ParametricConfig
from pipeline.estimators.base import TERM_COLUMNS, EstimationError, Estimator, PartSource, Prepare, gauge_reference, register
from pipeline.estimators.encounter_fit import TERMS, EncounterData, EncounterResult, FitSettings, fit_encounter
from pipeline.estimators.encounter_heights import ENCOUNTER_SPANS_SQL, FittedHeights, height_offset_rows
from pipeline.estimators.fusion import Fusion, fuse, gauge_matrix
from pipeline.estimators.time_blocks import own_spread2, search_steps, solve_blocks
from pipeline.estimators.measurement import PSR_SUFFIX, NetworkGeometry, local_view, term_jacobian
from pipeline.estimators.partitions import encounters_from_table
from pipeline.estimators.trajectory import HeightProfile
from pipeline.grid import cell_centres

log = logging.getLogger(__name__)

VARIANTS = ("nonlinear", "linearized")


def parse_terms(text: str | tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The terms named in ``text`` ("range,azimuth,gain" or a sequence) in canonical order; range and
    azimuth are required."""
    items = [t.strip() for t in text.split(",")] if isinstance(text, str) else list(text)
    unknown = [t for t in items if t not in TERMS]
    if unknown:
        raise EstimationError(f"unknown term(s) {', '.join(unknown)}: choose from {', '.join(TERMS)}")
    if not {"range", "azimuth"} <= set(items):
        raise EstimationError("--terms must include range and azimuth (gain and time are optional)")
    return tuple(t for t in TERMS if t in items)


def fit_part(
    encounters: list[EncounterData], geom: NetworkGeometry, settings: FitSettings, b: np.ndarray, linearized: bool
) -> list[EncounterResult]:
    """The per-partition task: every encounter of the partition (``encounters_from_table``), fitted at biases ``b``."""
    return [fit_encounter(d, geom, settings, b, linearized) for d in encounters]


@dataclass(frozen=True)
class OwnEstimate:
    """One encounter's own bias estimate (prior centred on the fused biases), for outlier tests and the field."""

    encounter_id: str
    params: np.ndarray
    value: np.ndarray
    cov: np.ndarray
    weight: float


# per encounter, radar and cell: the plots there and their mean height (the parametric field's weights)
# radars with PSR plots and SSR plots in the encounters: their PSR sensor gets constants of its own
PSR_RADARS_SQL = """
    SELECT radar FROM encounter_plots GROUP BY radar
    HAVING bool_or(coalesce(sensor IN ({psr}), false)) AND bool_or(NOT coalesce(sensor IN ({psr}), false))
    ORDER BY radar
"""

# per encounter, radar and time block: its plots there (--time-blocks)
BLOCK_COUNTS_SQL = """
    SELECT encounter_id, radar, floor(time_s / {block_s})::BIGINT AS block, count(*) AS n
    FROM encounter_plots GROUP BY ALL ORDER BY ALL
"""

# per encounter and radar: the span of the radar's plots in it (when its own estimate applies)
RADAR_SPANS_SQL = """
    SELECT encounter_id, radar, min(time_s) AS start_s, max(time_s) AS end_s FROM encounter_plots GROUP BY ALL
"""

CELL_COUNTS_SQL = """
    SELECT ep.encounter_id, ep.radar, ep.cell, any_value(g.cell_col) AS cell_col,
           any_value(g.cell_row) AS cell_row, count(*) AS n_plots, avg(ep.height_m) AS mean_height_m
    FROM encounter_plots ep JOIN grid g USING (plot_id)
    GROUP BY ep.encounter_id, ep.radar, ep.cell
    ORDER BY ep.encounter_id, ep.radar, ep.cell
"""


@register
class ParametricEstimator(Estimator):
    """Per-radar bias constants from per-encounter trajectory fits, fused over all encounters.

    Parameters
    ----------
    terms : the constants per radar, of ``range``, ``gain``, ``azimuth``, ``time`` (range and
        azimuth always); ``--terms``.
    variant : ``nonlinear`` (robust Gauss-Newton rounds to the joint solution) or
        ``linearized`` (one closed-form round at the measured positions); ``--variant``.
    config : the ``[parametric]`` configuration section (knots, priors, robust loss, rounds, time blocks).
    heights : the ``[heights]`` section: each encounter's height unknowns and their priors.
    gauge : the ``[gauge]`` section (what fixes a time offset shared by all radars).
    changes : the ``[changes]`` section: the step search's drift period and candidates (time blocks on).

    Attributes
    ----------
    bias_, sd_ : (n_radars, n_terms) estimates and standard deviations (NaN: radar not seen).
    fit_geometry_ : the sites the fits used: each radar, and the PSR sensor of a radar with PSR and
        SSR plots as a radar of its own (``<radar>:psr``; published as its ``psr_*`` columns).
    cov_ : their covariance, scaled by the residual variance.
    residual_sd_ : RMS of the normalised residuals (1 when the sigmas are right).
    own_estimates_ : each encounter's own estimate (for outlier tests and the field).
    encounter_weights_, used_encounters_, n_encounters_ : the robust weights and what was used.
    rounds_, evaluations_, start_ : Gauss-Newton rounds, passes over all encounters, chosen start.
    blocks_ : with ``time_block_s`` above 0, the constants per time block (``time_blocks.Blocks``), else None.
    joint_steps_ : then, per (radar, term), the best single step (``time_blocks.StepFit``), else None.
    warnings_, gauge_, timings_ : as every estimator.
    """

    name = "parametric"
    options = ("terms", "variant")
    corrects_by = "constants"
    absolute_constants = True

    def __init__(self, *, terms: tuple[str, ...] = ("range", "azimuth"), variant: str = "nonlinear",
                 config: ParametricConfig, heights: HeightsConfig, gauge: GaugeConfig,
                 changes: ChangesConfig | None = None):
        self.terms = terms
        self.changes_config = changes
        self.variant = variant
        self.config = config
        self.heights = heights
        self.gauge = gauge

    @classmethod
    def from_config(cls, config, terms=("range", "azimuth"), variant="nonlinear") -> "ParametricEstimator":
        """From the ``[parametric]`` and ``[gauge]`` sections and the ``--terms``/``--variant`` options."""
        if variant not in VARIANTS:
            raise EstimationError(f"unknown variant {variant!r}: choose {' or '.join(VARIANTS)}")
        return cls(terms=parse_terms(terms), variant=variant, config=config.parametric, heights=config.heights,
                   gauge=config.gauge, changes=config.changes)

    def _settings(self, reject: bool) -> FitSettings:
        return FitSettings.from_config(self.config, self.heights, self.terms, reject)

    def _fit(self, source: PartSource) -> None:
        """Round 0 linearised at the measured positions, then (nonlinear) robust rounds to convergence."""
        terms = parse_terms(self.terms)
        self.terms = terms
        if self.variant not in VARIANTS:
            raise EstimationError(f"unknown variant {self.variant!r}: choose {' or '.join(VARIANTS)}")
        psr_kinds = ("psr", "combined") if self.config.combined_plots == "psr" else ("psr",)
        kinds = ", ".join(f"'{k}'" for k in psr_kinds)
        psr_radars = source.query(PSR_RADARS_SQL.replace("{psr}", kinds))["radar"].to_list()
        geom = self.fit_geometry_ = source.geometry.with_psr(psr_radars, self.config.combined_plots == "psr")
        reference = gauge_reference(self.gauge, geom.radars)
        self.warnings_: list[str] = []
        self.rounds_ = 0
        self.evaluations_ = 0  # passes of fits over all encounters (rounds, plus extra starts)
        self.start_ = 0
        self.timings_ = {"fits_s": 0.0, "fusion_s": 0.0}
        # nonlinear: rounds to a first estimate with every encounter, then (if the residual gate
        # leaves any out) rounds with the gate until the biases and the gated set stop changing
        max_rounds = 1 if self.variant == "linearized" else 1 + 2 * self.config.max_rounds
        gating = False

        def fits(b: np.ndarray, first: bool, gate: bool = True) -> list[EncounterResult]:
            return self._fits(source, b, first, gate)

        b = np.zeros(len(geom.radars) * len(terms))
        self.gated_out_: list[str] = []
        results = fits(b, first=True)  # round 0: linearised at the measured positions
        fusion: Fusion | None = None
        b_eval = b
        for round_no in range(max_rounds):
            source.progress(round_no, max_rounds)
            gated_before = list(self.gated_out_)
            if round_no == 1 and self.config.starts > 1:
                b, results = self._best_start(b, fits)
            elif round_no > 0:
                results = fits(b, first=False, gate=gating)
            fusion = self._fuse(results, b, len(geom.radars), reference)
            b_eval = b
            step = np.nan_to_num(fusion.step)
            b = b + step
            self.rounds_ = round_no + 1
            sd = np.sqrt(np.maximum(np.diag(np.nan_to_num(fusion.cov)), 1e-300))
            change = float(np.max(np.abs(step[fusion.active]) / sd[fusion.active]))
            log.info("round %d: %d encounters, largest step %.3g sd", round_no, len(results), change)
            converged = round_no > 0 and change < self.config.tolerance_sd
            if not gating and (converged or round_no == self.config.max_rounds):
                self._gate(results)  # the first estimate: which encounters do not fit it
                if not self.gated_out_:
                    break  # every encounter fits: done, as without a gate
                gating = True  # on, with the gated set
            elif gating and converged and self.gated_out_ == gated_before:
                break  # the biases and the set of encounters both stopped changing
        if self.too_fast_:  # at the final biases (at the measured positions, large biases make more)
            self.warnings_.append(
                f"{self.too_fast_} encounter(s) dropped: fitted speed above "
                f"{self.config.max_speed_mps:g} m/s (split or mislabelled tracks)"
            )
        if self.gated_out_:
            self.warnings_.append(
                f"{len(self.gated_out_)} encounter(s) left out: normalised residual RMS above "
                f"{self.config.encounter_gate_rms:g} at the fitted biases (a wrong pairing, or a model that does not fit)")
        assert fusion is not None
        self._finish(geom, terms, b, b_eval, fusion, results)
        self.blocks_ = self.joint_steps_ = None
        if self.config.time_block_s > 0:
            self._time_blocks(source, b, b_eval, fusion, results, reference)
        self.frame_, self.cell_size_m_ = source.frame, source.cell_size_m
        self.cell_counts_ = source.query(CELL_COUNTS_SQL)
        self.encounter_spans_ = source.query(ENCOUNTER_SPANS_SQL) if self.heights.term_tuple else None

    def _time_blocks(self, source: PartSource, b, b_eval, fusion: Fusion, results: list[EncounterResult],
                     reference: int | None) -> None:
        """``--time-blocks``: the constants per time block with a random walk between neighbours
        (``blocks_``), and per radar and term the likelihood-ratio search for one step in the joint
        normal equations (``joint_steps_``: (radar, term) to ``StepFit``, the change alarm's input);
        module ``time_blocks``. Every encounter the constants used counts at full weight (a step
        makes encounters disagree with the whole-window constant: the robust weights would hide it)."""
        t0 = time.perf_counter()
        geom, terms, nt = self.fit_geometry_, self.terms, len(self.terms)
        block_s = self.config.time_block_s
        counts = source.query(BLOCK_COUNTS_SQL.replace("{block_s}", repr(float(block_s))))
        order = {r.encounter_id: k for k, r in enumerate(results)}
        counts = counts.filter(pl.col("encounter_id").is_in(list(order)))
        first, last = int(counts["block"].min()), int(counts["block"].max())
        per_enc = counts.group_by(["encounter_id", "block"]).agg(pl.col("n").sum())
        totals = dict(per_enc.group_by("encounter_id").agg(pl.col("n").sum()).iter_rows())
        shares: list[dict[int, float]] = [{} for _ in results]
        for enc, block, n in per_enc.iter_rows():
            shares[order[enc]][int(block)] = n / totals[enc]
        plots = np.zeros((last - first + 1, b.size), np.int64)
        for row in counts.group_by(["radar", "block"]).agg(pl.col("n").sum()).iter_rows(named=True):
            if row["radar"] in geom.radars:
                i = geom.radars.index(row["radar"])
                plots[row["block"] - first, i * nt:(i + 1) * nt] += row["n"]
        walk = {"range": self.config.block_walk_range_m, "gain": self.config.block_walk_gain_ppm,
                "azimuth": self.config.block_walk_azimuth_deg, "time": self.config.block_walk_time_s}
        walk_sd = np.array([walk[terms[p % nt]] for p in range(b.size)])
        G = gauge_matrix(len(geom.radars), terms, fusion.active, self.gauge.kind, reference)
        try:
            self.blocks_ = solve_blocks(results, shares, b, b_eval, G, first, last - first + 1, block_s, walk_sd,
                                        fusion.sigma2, plots, self.config.misfit_inflate_above)
        except ValueError as exc:
            raise EstimationError(str(exc)) from None
        # the step search: per radar and term, from that radar's span in each encounter, greedily
        changes = self.changes_config
        self.joint_steps_ = {}
        if changes is not None:
            from pipeline.products.changes import threshold_z

            spans = source.query(RADAR_SPANS_SQL)
            span_of = {(e, r): (a, z) for e, r, a, z in spans.iter_rows()}
            own = {o.encounter_id: o for o in self.own_estimates_}
            params = [int(p) for p in np.nonzero(fusion.active)[0] if not geom.radars[p // nt].endswith(PSR_SUFFIX)]
            sp = {p: np.array([span_of.get((r.encounter_id, geom.radars[p // nt]), (np.nan, np.nan)) for r in results],
                              float) for p in params}
            scales2 = {p: own_spread2(results, own, p, sp[p], changes.drift_period_s, self.sd_inflation_)
                       for p in params}
            n_series = len(geom.radars) * nt

            def significant(p: int, fit) -> bool:
                return (fit.z > threshold_z(changes, n_series, fit.n_candidates)
                        and abs(fit.delta) > changes.min_delta(terms[p % nt]))

            steps = search_steps(results, b, b_eval, G, params, sp, fusion.sigma2, scales2, changes.drift_period_s,
                                 changes.min_encounters_each_side, significant)
            self.joint_steps_ = {(geom.radars[p // nt], terms[p % nt]): fit for p, fit in steps.items()}
        self.timings_["time_blocks_s"] = time.perf_counter() - t0

    def _fits(self, source: PartSource, b: np.ndarray, first: bool, gate: bool = True) -> list[EncounterResult]:
        """One pass over all encounters at biases ``b`` (``first``: linearised, no rejection), on the
        cluster; encounters faster than the speed limit are dropped (counted in ``too_fast_``, warned at the last pass),
        and after the first pass (``gate``) those that do not fit (``_gate``)."""
        t0 = time.perf_counter()
        settings = self._settings(reject=not first)
        results = source.map_parts("encounter_plots", fit_part, self.fit_geometry_, settings, b, first,
                                   prepare=Prepare.of(encounters_from_table, self.fit_geometry_, source.frame))
        self.timings_["fits_s"] += time.perf_counter() - t0
        self.evaluations_ += 1
        if not results:
            raise EstimationError(
                "no encounters: the parametric estimator needs aircraft seen by at least two radars over a "
                "common span (run the stages after ingesting plots of two or more radars)"
            )
        kept = [r for r in results if r.max_speed_mps <= self.config.max_speed_mps]
        self.too_fast_ = len(results) - len(kept)  # the warning says the last pass's (_fit)
        if gate and not first:
            kept = self._gate(kept)
        elif not first:
            self.gated_out_ = []
        if not kept:
            raise EstimationError("every encounter was dropped as physically impossible (speed limit)")
        return kept

    def _gate(self, results: list[EncounterResult]) -> list[EncounterResult]:
        """Pairing by identity, gated on the residuals at the current biases: the encounters whose
        normalised residual RMS is at most ``encounter_gate_rms`` and that lost at most a quarter of
        their plots as gross outliers (a wrong aircraft's plots all are: ``reject_sd``); ``gated_out_``:
        the others."""
        limit = self.config.encounter_gate_rms

        def fits(r: EncounterResult) -> bool:
            n_plots = sum(r.n_plots_by_radar.values())
            # rss is the quadratic model's minimum: it can fall below 0 far from the solution
            rms = np.sqrt(max(r.rss, 0.0) / r.n_residuals) if r.n_residuals else 0.0
            return rms <= limit and r.n_rejected <= 0.25 * n_plots

        kept = [r for r in results if fits(r)]
        self.gated_out_ = sorted({r.encounter_id for r in results} - {r.encounter_id for r in kept})
        if not kept:
            raise EstimationError(f"every encounter fits worse than parametric.encounter_gate_rms = {limit:g}")
        return kept

    def _fuse(self, results: list[EncounterResult], b: np.ndarray, n_radars: int, reference: int | None) -> Fusion:
        """The fused step of the global biases from the encounters' reduced normal equations, under the gauge."""
        active = np.zeros(b.size, bool)
        for r in results:
            active[r.params] = True
        G = gauge_matrix(n_radars, self.terms, active, self.gauge.kind, reference)
        t0 = time.perf_counter()
        fusion = fuse(results, b, G, self.config.encounter_outlier_sd, self.config.weak_direction_ratio)
        self.timings_["fusion_s"] += time.perf_counter() - t0
        return fusion

    def _best_start(self, seed: np.ndarray, fits) -> tuple[np.ndarray, list[EncounterResult]]:
        """Several starts for the bias block: the linearised seed, no bias, the seed mirrored.

        Each start gets one robust round (trajectories fitted at it); the one with the
        lowest robust cost goes on. Its round is the first nonlinear round. When the seed
        already fits to the noise (robust cost per residual at most ``start_accept_cost``)
        the other starts are not tried.
        """
        candidates = [seed, np.zeros_like(seed), -seed][: self.config.starts]
        best = None
        for k, start in enumerate(candidates):
            results = fits(start, first=False, gate=False)  # the starts compared on the same encounters
            cost = sum(r.cost for r in results)
            per_residual = cost / max(1, sum(r.n_residuals for r in results))
            log.info("start %d: robust cost %.6g (%.3g per residual)", k, cost, per_residual)
            if best is None or cost < best[0]:
                best = (cost, k, start, results)
            if k == 0 and per_residual <= self.config.start_accept_cost:
                break  # the seed fits to the noise: no other start can do much better
        self.start_ = best[1]
        return best[2], best[3]

    def _finish(self, geom, terms, b, b_eval, fusion: Fusion, results: list[EncounterResult]) -> None:
        nt = len(terms)
        self._goodness_of_fit(geom, fusion, results)
        inflate2 = self.sd_inflation_**2
        value = np.where(fusion.active, b, np.nan)
        sd = np.sqrt(np.diag(fusion.cov) * inflate2)
        self.bias_ = value.reshape(-1, nt)
        self.sd_ = sd.reshape(-1, nt)
        self.cov_ = fusion.cov * inflate2
        self.residual_sd_ = float(np.sqrt(fusion.sigma2))
        self.encounter_results_ = results
        self.n_encounters_ = int(np.sum(fusion.weights > 0))
        self.geometry_ = geom
        names = [f"{geom.radars[i // nt]} {TERM_COLUMNS[terms[i % nt]][0]}" for i in range(b.size)]
        for rel, loading in fusion.weak_directions:
            parts = ", ".join(f"{x:+.2f} {names[i]}" for i, x in sorted(loading.items(), key=lambda kv: -abs(kv[1])))
            self.warnings_.append(f"barely observable direction (relative information {rel:.1e}): {parts}")
        idx = np.nonzero(fusion.active & (sd > 0))[0]  # a parameter fixed by the gauge has sd 0
        corr = fusion.cov[np.ix_(idx, idx)] / np.outer(sd[idx], sd[idx])
        for a in range(idx.size):
            for c in range(a + 1, idx.size):
                if abs(corr[a, c]) > self.config.warn_correlation:
                    self.warnings_.append(
                        f"{names[idx[a]]} and {names[idx[c]]} are correlated at {corr[a, c]:+.3f}: "
                        "the data barely tells them apart"
                    )
        n_down = int(np.sum(fusion.weights < 1))
        if n_down:
            self.warnings_.append(f"{n_down} of {len(results)} encounters down-weighted as disagreeing with the rest")
        for w in self.warnings_:
            log.warning(w)
        self.own_estimates_ = [
            OwnEstimate(r.encounter_id, r.params, b[r.params] + r.own_cov @ (r.g - r.S @ (b - b_eval)[r.params]),
                        r.own_cov * fusion.sigma2 * inflate2, float(w))
            for r, w in zip(results, fusion.weights)
        ]
        self.encounter_weights_ = fusion.weights
        # each encounter's height unknowns at the final biases (they were fitted at the last round's)
        self.encounter_heights_ = [r.height - r.height_gain @ (b - b_eval)[r.params] for r in results]
        self._check_offsets_physical(results, fusion.weights)
        self.used_encounters_ = [r.encounter_id for r, w in zip(results, fusion.weights) if w > 0]
        self.gauge_ = self._gauge_text(terms)

    def _goodness_of_fit(self, geom: NetworkGeometry, fusion: Fusion, results: list[EncounterResult]) -> None:
        """Whether the model fits: the normalised residual RMS per radar, and the spread of the
        encounters' own estimates about the fused one in their own sds (``encounter_spread_``; 1 when
        the model fits). Above ``misfit_inflate_above`` the sds are multiplied by that spread
        (``sd_inflation_``) and a warning says why: an sd must not claim what the fit does not show."""
        rss, n = np.zeros(len(geom.radars)), np.zeros(len(geom.radars))
        for r in results:
            for radar, value in r.rss_by_radar.items():
                rss[radar] += value
                n[radar] += 2 * r.n_plots_by_radar.get(radar, 0)
        self.residual_rms_ = {geom.radars[i]: float(np.sqrt(rss[i] / n[i])) for i in np.nonzero(n)[0]}
        self.encounter_spread_ = fusion.spread
        limit = self.config.misfit_inflate_above
        self.sd_inflation_ = float(fusion.spread) if fusion.spread > limit else 1.0
        if self.sd_inflation_ > 1.0:
            self.warnings_.append(
                f"the model does not fit: the encounters' own estimates spread {fusion.spread:.2f} times their "
                f"standard deviations about the fused estimate (1 when it fits; above {limit:g} the published sds "
                f"are multiplied by it). Look for heights the model does not have (heights.terms), "
                "biases that vary with position (the field estimators), or a time bias not estimated (--terms ...,time)"
            )

    def _check_offsets_physical(self, results: list[EncounterResult], weights: np.ndarray) -> None:
        """Warn of used encounters whose fitted height offset lies beyond twice its prior sd (1.5 km
        with the default 750 m): no day's weather does that, so their plots are not what the model
        assumes (a wrong altitude, a geometric site declared pressure, a mixed-up track)."""
        terms = self.heights.term_tuple
        if "offset" not in terms:
            return
        limit = 2.0 * self.heights.prior_offset_m
        k = terms.index("offset")
        far = [r.encounter_id for r, w, h in zip(results, weights, self.encounter_heights_)
               if w > 0 and h.size and abs(h[k]) > limit]
        if far:
            self.warnings_.append(
                f"{len(far)} encounter(s) fitted a height offset beyond {limit:,.0f} m, which no weather gives "
                f"(e.g. {', '.join(far[:3])}): check their altitudes and the sites' altitude_reference")

    def _gauge_text(self, terms) -> str:
        if "time" not in terms:
            return "none needed: constant range, gain and azimuth biases are observable from distinct sites"
        if self.gauge.kind == "reference":
            return f"time: radar {self.gauge.reference_radar} taken as unbiased in time (time_bias_s = 0)"
        return "time: time biases sum to zero over the radars (only relative time biases are observable)"

    # ---- result tables ---------------------------------------------------
    def _height_offsets(self) -> pl.DataFrame | None:
        """Per used encounter: its fitted height unknowns (at the last round's biases) with their sds."""
        if self.encounter_spans_ is None:
            return None
        fitted = [FittedHeights(r.encounter_id, HeightProfile.of(self.heights.term_tuple, np.array([r.height_reference_m])),
                                height, r.height_cov * self.residual_sd_**2 * self.sd_inflation_**2)
                  for r, w, height in zip(self.encounter_results_, self.encounter_weights_, self.encounter_heights_)
                  if w > 0 and r.height.size]
        return height_offset_rows(self.name, fitted, self.encounter_spans_, self.cell_size_m_)

    def _radar_bias_blocks(self) -> pl.DataFrame | None:
        """radar_bias_blocks rows (version 0) with time blocks on: per radar (not a PSR sensor), term
        and block where the radar has plots; None without blocks."""
        blocks = getattr(self, "blocks_", None)
        if blocks is None:
            return None
        from pipeline.warehouse.views import TERM_UNITS

        geom, nt = self.fit_geometry_, len(self.terms)
        rows = []
        for j, start in enumerate(blocks.start_s):
            for p in range(blocks.value.shape[1]):
                radar = geom.radars[p // nt]
                if radar.endswith(PSR_SUFFIX) or blocks.n_plots[j, p] == 0 or not np.isfinite(blocks.value[j, p]):
                    continue
                term = self.terms[p % nt]
                rows.append({"radar": radar, "term": term, "unit": TERM_UNITS[term], "from_us": int(round(start * 1e6)),
                             "to_us": int(round((start + blocks.block_s) * 1e6)), "estimate": float(blocks.value[j, p]),
                             "sd": float(blocks.sd[j, p]), "n_plots": int(blocks.n_plots[j, p])})
        if not rows:
            return None
        ts = lambda c: pl.from_epoch(pl.col(c), time_unit="us").dt.replace_time_zone("UTC")  # noqa: E731
        return pl.DataFrame(rows).select(
            pl.lit(0, pl.Int64).alias("version"), pl.lit(self.name).alias("algorithm"), "radar", "term", "unit",
            ts("from_us").alias("time_from"), ts("to_us").alias("time_to"), "estimate", "sd",
            pl.col("n_plots").cast(pl.Int64)).sort(["radar", "term", "time_from"])

    def _version_fields(self) -> dict:
        return {"variant": self.variant, "terms": ",".join(self.terms),
                "residual_rms_by_radar": json.dumps(self.residual_rms_, sort_keys=True),
                "encounter_spread": self.encounter_spread_, "sd_inflation": self.sd_inflation_}

    def _radar_bias(self, counts: pl.DataFrame) -> pl.DataFrame:
        """radar_bias rows (version 0); ``counts``: radar, n_tracks, n_plots of the data used."""
        rows = []
        count_of = {r["radar"]: r for r in counts.to_dicts()}
        radars = self.geometry_.radars
        for i, radar in enumerate(radars):
            if np.all(np.isnan(self.bias_[i])) or radar.endswith(PSR_SUFFIX):
                continue
            row = {"version": 0, "algorithm": self.name, "radar": radar}
            psr = radars.index(radar + PSR_SUFFIX) if radar + PSR_SUFFIX in radars else None
            for term, (col, sd_col) in TERM_COLUMNS.items():
                if term in self.terms:
                    j = self.terms.index(term)
                    row[col], row[sd_col] = float(self.bias_[i, j]), float(self.sd_[i, j])
                else:
                    row[col], row[sd_col] = None, None
                if term != "time":  # the PSR sensor's own constants (one antenna: one clock)
                    estimated = psr is not None and term in self.terms and not np.isnan(self.bias_[psr, self.terms.index(term)])
                    j = self.terms.index(term) if estimated else None
                    row[f"psr_{col}"] = float(self.bias_[psr, j]) if estimated else None
                    row[f"psr_{sd_col}"] = float(self.sd_[psr, j]) if estimated else None
            c = count_of.get(radar, {})
            row["n_tracks"] = int(c.get("n_tracks", 0))
            row["n_plots"] = int(c.get("n_plots", 0))
            rows.append(row)
        return pl.DataFrame(rows)

    def _bias_field(self) -> pl.DataFrame:
        """Piecewise-constant field: per radar and cell, the encounters' own estimates weighted by their
        plots there, as a shift at the cell centre with its sd."""
        cells = self._cell_means()
        if cells is None:
            return pl.DataFrame()
        geom, nt = self.geometry_, len(self.terms)
        n_tot = cells["n"].to_numpy()
        mean = np.stack([cells[f"v{j}"].to_numpy() for j in range(nt)], axis=1) / n_tot[:, None]
        cov = np.stack([cells[f"c{j}"].to_numpy() for j in range(nt * nt)], axis=1).reshape(-1, nt, nt) / (n_tot**2)[:, None, None]
        east, north = cell_centres(cells["cell_col"].to_numpy(), cells["cell_row"].to_numpy(), self.cell_size_m_)
        view = local_view(geom, self.frame_, geom.index(cells["radar"].to_list()), east, north,
                          cells["h"].to_numpy() / n_tot)
        t = {term: i for i, term in enumerate(self.terms)}
        gain = mean[:, t["gain"]] if "gain" in t else 0.0
        d_range = mean[:, t["range"]] + view.range_m * gain * 1e-6
        d_azimuth = mean[:, t["azimuth"]]
        # covariance of (d_range, d_azimuth): J cov J^T, with J from the terms
        J = term_jacobian(view.range_m, self.terms)
        cov_ra = np.einsum("kat,kts,kbs->kab", J, cov, J)
        H_inv = np.linalg.inv(view.jacobian)  # d(east, north)/d(range, azimuth)
        shift = np.einsum("kij,kj->ki", H_inv, np.stack([d_range, d_azimuth], axis=1))
        cov_shift = np.einsum("kij,kjl,kml->kim", H_inv, cov_ra, H_inv)
        return pl.DataFrame(
            {
                "version": 0, "algorithm": self.name, "radar": cells["radar"].to_list(), "cell": cells["cell"].to_list(),
                "center_lat_deg": view.lat_deg, "center_lon_deg": view.lon_deg,
                "shift_east_m": shift[:, 0], "shift_north_m": shift[:, 1],
                "sd_east_m": np.sqrt(cov_shift[:, 0, 0]), "sd_north_m": np.sqrt(cov_shift[:, 1, 1]),
                "range_bias_m": d_range, "azimuth_bias_deg": d_azimuth, "n_samples": n_tot.astype(np.int64),
            }
        )

    def _cell_means(self) -> pl.DataFrame | None:
        """Per radar and cell, sums over the used encounters weighted by their plots there: n (plots),
        h (n * height), v<j> (n * own estimate of term j), c<jk> (n^2 * its covariance); None if empty.
        ``cell_counts_``: encounter_id, radar, cell, cell_col, cell_row, n_plots, mean_height_m."""
        geom, nt = self.geometry_, len(self.terms)
        rows = {"encounter_id": [], "radar": []}
        values, covs = [], []
        for o in self.own_estimates_:
            if o.weight <= 0:
                continue
            for radar_idx in np.unique(o.params // nt):
                sel = np.nonzero(o.params // nt == radar_idx)[0]
                rows["encounter_id"].append(o.encounter_id)
                rows["radar"].append(geom.radars[radar_idx])
                values.append(o.value[sel])
                covs.append(o.cov[np.ix_(sel, sel)].ravel())
        if not values:
            return None
        own = pl.DataFrame(rows).with_columns(
            [pl.Series(f"v{j}", np.array(values)[:, j]) for j in range(nt)]
            + [pl.Series(f"c{j}", np.array(covs)[:, j]) for j in range(nt * nt)]
        )
        n = pl.col("n_plots").cast(pl.Float64)
        cells = (
            self.cell_counts_.join(own, on=["encounter_id", "radar"], how="inner")
            .group_by(["radar", "cell"])
            .agg(
                pl.col("cell_col").first(), pl.col("cell_row").first(), n.sum().alias("n"),
                (n * pl.col("mean_height_m")).sum().alias("h"),
                *[(n * pl.col(f"v{j}")).sum().alias(f"v{j}") for j in range(nt)],
                *[(n * n * pl.col(f"c{j}")).sum().alias(f"c{j}") for j in range(nt * nt)],
            )
            .sort(["radar", "cell"])
        )
        return cells if cells.height else None
