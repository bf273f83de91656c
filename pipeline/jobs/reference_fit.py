"""The yardstick of the parametric estimate: a plain single-process joint Gauss-Newton.

Every encounter's trajectory (spline and height unknowns) is eliminated by its Schur
complement, in the plain numpy path of ``encounter_fit`` (``fit_encounter(...,
compiled=False)``: about forty small numpy calls per model evaluation), one encounter
after another in this process; the reduced normal equations are summed and solved for the
global biases, ``passes`` times (the first pass linearised at the measured positions and
without outlier rejection, as the estimator's round 0; the others robust). No cluster, no
robust fusion, no gate, no starts: what a plain implementation of the same model costs.
`radar-bias benchmark` runs it on the same warehouse as the estimate and prints the ratio.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyarrow.parquet as pq

from pipeline.config import Config
from pipeline.estimators.encounter_fit import FitSettings, fit_encounter
from pipeline.estimators.partitions import encounters_from_table
from pipeline.warehouse import Warehouse
from pipeline.warehouse.cluster import WarehouseParts


@dataclass
class ReferenceFit:
    """The reference's biases (n_radars, n_terms), its passes, the plots fitted per pass and its time."""

    radars: tuple[str, ...]
    terms: tuple[str, ...]
    bias: np.ndarray
    sd: np.ndarray
    passes: int
    n_plots: int
    seconds: float


def reference_fit(warehouse: Warehouse, config: Config, passes: int, terms: tuple[str, ...] = ("range", "azimuth"),
                  compiled: bool = False) -> ReferenceFit:
    """Joint Gauss-Newton over every encounter of ``encounter_plots``, ``passes`` passes, in this process.

    ``terms`` without ``time`` (no gauge: range, gain and azimuth constants are observable);
    ``compiled``: the encounters fitted by the compiled loops instead (to show that the same
    joint solution comes out of both). Raises ValueError for a time term or no encounters.
    """
    if "time" in terms:
        raise ValueError("the reference fit has no gauge: leave the time term out")
    t0 = time.perf_counter()
    parts = WarehouseParts(warehouse, config, None)
    geom = parts.geometry
    encounters = [d for f in parts.part_files("encounter_plots")
                  for d in encounters_from_table(pq.read_table(f), geom, parts.frame)]
    if not encounters:
        raise ValueError("no encounters: run the stages on plots of two or more radars first")
    b = np.zeros(len(geom.radars) * len(terms))
    cov = np.full((b.size, b.size), np.nan)
    for k in range(passes):
        settings = FitSettings.from_config(config.parametric, config.heights, terms, reject=k > 0)
        S, g = np.zeros((b.size, b.size)), np.zeros(b.size)
        for d in encounters:
            r = fit_encounter(d, geom, settings, b, linearized=k == 0, compiled=compiled)
            S[np.ix_(r.params, r.params)] += r.S
            g[r.params] += r.g
        active = np.diag(S) > 0
        step = np.zeros(b.size)
        step[active] = np.linalg.solve(S[np.ix_(active, active)], g[active])
        b = b + step
        cov = np.full((b.size, b.size), np.nan)
        cov[np.ix_(active, active)] = np.linalg.inv(S[np.ix_(active, active)])
    nt = len(terms)
    return ReferenceFit(geom.radars, terms, b.reshape(-1, nt), np.sqrt(np.diag(cov)).reshape(-1, nt), passes,
                        sum(d.n_plots for d in encounters), time.perf_counter() - t0)
