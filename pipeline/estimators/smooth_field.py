"""A field's low-order part in each radar's own polar coordinates (the field height refit's correction).

The field height refit (``field_heights``) corrects each encounter's plots by a first field so that
the encounter's own constants have nothing that varies along the track left to push into its
height offset. Corrected by the field itself, the plots carry the field's cell-to-cell error
too, and the refitted heights likely follow it (on constant biases and pressure altitudes that
refit is worse than none: README, "The field height refit").
The correction needs only the part of the field that varies slowly along an encounter, and that
part is well determined by the many cells: a few numbers per radar.

The low-order model of each radar r is the usual radar error model, a range error that is a
function of range and an azimuth error that is a function of azimuth, in its own ground range q
(units of ``RANGE_SCALE_M``) and azimuth theta:

    range bias   = a0 + a1 q + a2 q^2                       (``RANGE_TERMS``: a bias, a gain, a
                                                             range error growing with range)
    azimuth bias = b0 + b1 cos(theta) + b2 sin(theta)
                      + b3 cos(2 theta) + b4 sin(2 theta)   (``AZIMUTH_TERMS``: a bias and the
                                                             encoder's eccentricity and ellipticity)

mapped to the horizontal shift of the radar's cell rows through each row's local Jacobian
(``_d_rho_*``, ``_d_az_*``: range = d_rho . shift, azimuth = d_az . shift). The field is relative
(its gauge), so the model's shifts and the rows are both made relative to their mean over the
cell's rows, cell by cell, before they are compared (whatever the solve's gauge): one weighted
least-squares fit of every radar's coefficients together, weights the rows' reported variances.
No term couples range and azimuth (a range error periodic in azimuth, an azimuth error growing
with range): they are not a radar's errors. The constant terms and the gain would change no
refitted height if the encounter's own constants took them up exactly; applied, they moved the
refitted heights on constant biases by 57 m RMS and cost the field 0.1 points, so the refit
corrects by the ``VARYING`` terms alone (``varying_only``; 9 m RMS, no cost: README, "The refit's
smooth correction"); they are fitted so that the varying terms are fitted beside them. What the model
cannot follow stays in the refitted heights, as it does in the first pass's.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.grid import cell_centres, parse_cells

RANGE_TERMS = 3  # the range bias's functions of ground range: 1, q, q^2
AZIMUTH_TERMS = 5  # the azimuth bias's functions of azimuth: 1, cos, sin, cos 2, sin 2
POLAR_TERMS = RANGE_TERMS + AZIMUTH_TERMS  # coefficients per radar
# the terms an encounter's own constants (range bias, gain, azimuth bias) cannot take up: q^2 and the
# azimuth harmonics
VARYING = np.array([False, False, True, False, True, True, True, True])
RANGE_SCALE_M = 100e3


def polar_basis(ground_range_m: np.ndarray, azimuth_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The low-order model's functions at the points: (n, RANGE_TERMS) of the range bias and
    (n, AZIMUTH_TERMS) of the azimuth bias."""
    q = np.asarray(ground_range_m, float) / RANGE_SCALE_M
    th = np.asarray(azimuth_rad, float)
    return (np.stack([np.ones_like(q), q, q * q], axis=1),
            np.stack([np.ones_like(th), np.cos(th), np.sin(th), np.cos(2 * th), np.sin(2 * th)], axis=1))


def smooth_field(field: pl.DataFrame, radar_xy: dict[str, np.ndarray], cell_size_m: float,
                 varying_only: bool = False) -> pl.DataFrame:
    """``field`` (rows: radar, cell, shift_east_m, shift_north_m, sd_east_m, sd_north_m and the
    Jacobian columns ``_d_rho_e``, ``_d_rho_n``, ``_d_az_e``, ``_d_az_n``) with its shifts replaced
    by the low-order model's relative shifts fitted to them (module docstring); ``radar_xy``: each
    radar's east and north (m, network frame). Cells with one radar carry no relative shift: they
    are not fitted and their rows' shifts are the model's relative shift, zero. ``varying_only``: the
    shifts of the model's ``VARYING`` terms alone (fitted beside the others)."""
    radars = sorted(field["radar"].unique().to_list())
    index = {r: i for i, r in enumerate(radars)}
    k = np.array([index[r] for r in field["radar"].to_list()])
    n, p = field.height, POLAR_TERMS
    east, north = cell_centres(*parse_cells(field["cell"]), cell_size_m)
    at = np.stack([radar_xy[r] for r in radars])[k]
    dx, dy = east - at[:, 0], north - at[:, 1]
    of_range, of_azimuth = polar_basis(np.hypot(dx, dy), np.arctan2(dx, dy))
    jac = np.stack([np.stack([field["_d_rho_e"].to_numpy(), field["_d_rho_n"].to_numpy()], axis=1),
                    np.stack([field["_d_az_e"].to_numpy(), field["_d_az_n"].to_numpy()], axis=1)], axis=1)
    inv = np.linalg.inv(jac)  # (n, 2, 2): local (range m, azimuth deg) -> shift (east, north)
    # (n, 2, p): each row's absolute shift per coefficient of its own radar
    own = np.concatenate([inv[:, :, :1] * of_range[:, None, :], inv[:, :, 1:] * of_azimuth[:, None, :]], axis=2)
    design = np.zeros((n, 2, len(radars) * p))
    for i in range(len(radars)):
        sel = k == i
        design[sel, :, i * p:(i + 1) * p] = own[sel]
    cells = field["cell"].to_numpy()
    _, group = np.unique(cells, return_inverse=True)
    count = np.bincount(group)
    mean = np.zeros((count.size, 2, design.shape[2]))
    np.add.at(mean, group, design)
    relative = design - mean[group] / count[group, None, None]  # the gauge: less the cell's mean over radars
    shift = np.stack([field["shift_east_m"].to_numpy(), field["shift_north_m"].to_numpy()], axis=1)
    # the rows less their cell's mean over the same rows, as the model: independent of the solve's
    # gauge (a reference radar, or a mean over radars some of which are not published)
    total = np.zeros((count.size, 2))
    np.add.at(total, group, shift)
    shift = shift - total[group] / count[group, None]
    sd = np.stack([field["sd_east_m"].to_numpy(), field["sd_north_m"].to_numpy()], axis=1)
    fitted = (count[group] >= 2) & np.all(np.isfinite(sd) & (sd > 0) & np.isfinite(shift), axis=1)
    w = 1.0 / sd[fitted]
    A = (relative[fitted] * w[:, :, None]).reshape(-1, design.shape[2])
    b = (shift[fitted] * w).reshape(-1)
    coef = np.linalg.lstsq(A, b, rcond=1e-10)[0]
    if varying_only:
        coef = coef * np.tile(VARYING, len(radars))
    model = np.einsum("nij,j->ni", relative, coef)
    return field.with_columns(pl.Series("shift_east_m", model[:, 0]), pl.Series("shift_north_m", model[:, 1]))
