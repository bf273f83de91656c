"""The pooled height prior: each encounter's height offset held toward its neighbours' (``[heights]`` ``pooled_*``).

The field estimators' height pass (``encounter_heights``) fits each encounter's height
unknowns with the encounter's own range, gain, azimuth and time constants free, so an offset
is weakly held (sd about 450 m against its 750 m prior) and a misfit that varies along the
track (an azimuth error changing with azimuth) goes into it. The true offset is a field of the
day's weather, smooth over the area and over hours, so the encounters flown nearby say what it
is. The pooled prior is a second pass over the first pass's results:

1. the first pass: every encounter's heights under the ``[heights]`` priors (kept as today);
2. per encounter, the **leave-one-out pooled offset**: the mean of the *other* encounters'
   first-pass offsets, each weighted by a Gaussian kernel in distance, time and, with
   ``pooled_altitude_km`` > 0, the altitude flown (``pooled_length_km``, ``pooled_hours``; cut at
   three scales) over its variance, so that an offset the data hardly hold counts little (a warm
   day's offset grows with altitude, ~35 m per km at ISA+10: the altitude scale keeps a high
   flight's prior from the low ones'); the encounter's own offset is left out, so it is not its
   own prior;
3. the second pass: the same linearised fit with the offset's prior replaced by a normal one
   centred on the pooled offset, of variance ``pooled_offset_m**2`` (how far the true offset may
   stand from its neighbours' mean) plus the pooled mean's own variance. The fit is a linear
   least-squares solve at a fixed linearisation point (``encounter_fit``: the initial trajectory at
   zero biases, the heights at their prior mean), and the prior enters it only on the height
   unknowns, so the second pass follows from the first's posterior in closed form
   (``replace_prior``): information ``C2^-1 = C^-1 - P0 + P2`` and mean
   ``C2 (C^-1 m - P0 mu0 + P2 mu2)``, without reading a plot again. (It keeps the first pass's
   linearisation point: a refit at the new prior mean would linearise a few hundred metres away,
   a second-order difference of the size the first pass already has.)

An encounter with no other encounter within three scales keeps its first-pass heights. The
maths are here, over arrays; ``encounter_heights.pooled`` applies them to the fitted heights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

REACH = 3.0  # kernel scales beyond which an encounter is no neighbour


@dataclass(frozen=True)
class PoolSettings:
    """The pooled height prior: the offset's prior sd about its neighbours' mean (m) and the
    kernel's length (m), time (s) and altitude (m; 0: not in the kernel) scales."""
    offset_sd_m: float
    length_m: float
    time_scale_s: float
    altitude_m: float = 0.0

    @classmethod
    def from_config(cls, heights) -> "PoolSettings | None":
        """From ``[heights]``; None when ``pooled_prior`` is off or the offset is not an unknown."""
        if not heights.pooled_prior or "offset" not in heights.term_tuple:
            return None
        return cls(heights.pooled_offset_m, heights.pooled_length_km * 1000.0, heights.pooled_hours * 3600.0,
                   heights.pooled_altitude_km * 1000.0)


def neighbour_pairs(time_s: np.ndarray, east_m: np.ndarray, north_m: np.ndarray, length_m: float,
                    time_scale_s: float, altitude_m: np.ndarray | None = None,
                    altitude_scale_m: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every ordered pair (i, j), i != j, of encounters within ``REACH`` kernel scales of each other
    (distance over ``length_m``, time over ``time_scale_s`` and, with ``altitude_scale_m`` > 0,
    altitude over it, combined), sorted by (i, j), with its kernel weight exp(-z^2 / 2)."""
    columns = [np.asarray(east_m, float) / length_m, np.asarray(north_m, float) / length_m,
               np.asarray(time_s, float) / time_scale_s]
    if altitude_scale_m > 0:
        columns.append(np.asarray(altitude_m, float) / altitude_scale_m)
    points = np.column_stack(columns)
    if points.shape[0] < 2:
        empty = np.zeros(0, np.int64)
        return empty, empty, np.zeros(0)
    tree = cKDTree(points)
    pairs = tree.query_pairs(REACH, output_type="ndarray").astype(np.int64)  # i < j
    # both orders, sorted by (i, j) as one int64 key i * n + j (a sort of one key, not a lexsort of two)
    n = points.shape[0]
    key = np.sort(np.r_[pairs[:, 0] * n + pairs[:, 1], pairs[:, 1] * n + pairs[:, 0]])
    i, j = key // n, key % n
    z2 = np.zeros(i.size)
    for column in points.T:  # the squares summed column after column, as np.sum over a row sums them
        d = column[i] - column[j]
        z2 += d * d
    return i, j, np.exp(-0.5 * z2)


def pooled_offsets(offset_m: np.ndarray, var_m2: np.ndarray, time_s: np.ndarray, east_m: np.ndarray,
                   north_m: np.ndarray, length_m: float, time_scale_s: float, altitude_m: np.ndarray | None = None,
                   altitude_scale_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Per encounter, the leave-one-out pooled offset and its variance: the mean of the other
    encounters' offsets with weights kernel / variance (``neighbour_pairs``), and the variance of
    that mean taking the offsets as independent, sum(w^2 var) / sum(w)^2. NaN for an encounter
    with no neighbour."""
    offset_m, var_m2 = np.asarray(offset_m, float), np.asarray(var_m2, float)
    n = offset_m.size
    i, j, k = neighbour_pairs(time_s, east_m, north_m, length_m, time_scale_s, altitude_m, altitude_scale_m)
    w = k / var_m2[j]
    total = np.bincount(i, weights=w, minlength=n)
    mean = np.full(n, np.nan)
    var = np.full(n, np.nan)
    some = total > 0
    mean[some] = np.bincount(i, weights=w * offset_m[j], minlength=n)[some] / total[some]
    var[some] = np.bincount(i, weights=w * w * var_m2[j], minlength=n)[some] / total[some] ** 2
    return mean, var


def replace_prior(values: np.ndarray, cov: np.ndarray, old_mean: np.ndarray, old_info: np.ndarray,
                  new_mean: np.ndarray, new_info: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The posterior of a linear-Gaussian fit (``values``, ``cov``) fitted under the prior
    (``old_mean``, diagonal information ``old_info``) as it is under the prior (``new_mean``,
    ``new_info``) instead: the data's information C^-1 - P0 and vector C^-1 m - P0 mu0 are kept.
    Returns the new values and covariance. Many fits at once: every argument with the same leading
    axes ((n, k) and (n, k, k)), each fit's numbers as alone (numpy's stacked inverses)."""
    info = np.linalg.inv(cov)
    vector = (info @ values[..., None])[..., 0] - old_info * old_mean + new_info * new_mean
    eye = np.eye(values.shape[-1])
    new_cov = np.linalg.inv(info - old_info[..., None] * eye + new_info[..., None] * eye)
    new_cov = 0.5 * (new_cov + np.swapaxes(new_cov, -1, -2))
    return (new_cov @ vector[..., None])[..., 0], new_cov
