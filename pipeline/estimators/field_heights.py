"""The heights fitted again on plots corrected by a first field (the field height refit).

Each encounter's height unknowns (``encounter_heights``) are fitted with the encounter's own
constants free: one range bias, gain, azimuth bias and time bias per radar for the whole
encounter. A bias that varies along the track (an azimuth error that changes with azimuth, a
range error that changes with range) is not in that model, and part of it goes into the weakly
held height offset: a metre of offset moves each radar's slant range by the sine of its
elevation, so one radar's tangential misfit is another's radial. The plots then sit at wrong
heights, their horizontal positions move by the offset times the tangent of the elevation, and the
field takes that as bias (README, "The field estimators' height pass under misfit").

After a first field, the part of the bias that varies across cells is known: the plots corrected by
that field (``corrected_encounter``: each plot moved by the shift interpolated bilinearly
between its radar's supported cell centres, as ``correct`` does, its range and azimuth those of the
moved position on the same height surface) leave the per-encounter constants only the field's
error to absorb, and the heights fitted from them (``fit_corrected_heights``) no longer carry the
misfit. The field is then estimated again from the original plots placed at those heights.
With ``nonparametric.height_refit_correction = "smooth"`` the field passed here is not the first
field but the part of it that varies along an encounter in the usual radar error model
(``smooth_field``), so that the refitted heights do not follow the first field's own errors.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.estimators.encounter_fit import EncounterData, FitSettings
from pipeline.estimators.encounter_heights import fit_heights
from pipeline.estimators.measurement import NetworkGeometry, PlotPoints, predict
from pipeline.products.correction import interpolate_shift


def corrected_encounter(data: EncounterData, geom: NetworkGeometry, field: dict[str, pl.DataFrame],
                        cell_size_m: float) -> EncounterData:
    """``data`` with each plot corrected by its radar's field (``field``: bias_field rows by radar id;
    a radar without rows, or a plot whose own cell its radar has no support in, is left as it was):
    measured position minus the interpolated shift, the height surface followed to the new position,
    range and azimuth moved by what the model predicts between the two positions (so a zero shift
    leaves the encounter unchanged)."""
    pts = data.points
    xy = np.array(pts.measured_xy, float)
    moved = xy.copy()
    for radar in np.unique(pts.radar):
        rows = field.get(geom.radars[int(radar)])
        if rows is None:
            continue
        sel = pts.radar == radar
        shift, _ = interpolate_shift(rows, geom.radars[int(radar)], xy[sel, 0], xy[sel, 1], cell_size_m)
        moved[sel] -= shift
    if np.array_equal(moved, xy):
        return data
    rho0, az0, _, _ = predict(geom, pts, xy)
    rho1, az1, _, _ = predict(geom, pts, moved)
    up = pts.measured_up + np.einsum("ij,ij->i", pts.slopes, moved - xy)
    return EncounterData(data.encounter_id, data.time_s, data.range_m + (rho1 - rho0),
                         data.azimuth_deg + (az1 - az0), PlotPoints(pts.radar, moved, up, pts.slopes),
                         data.height_m, data.lat_lon_deg)


def fit_corrected_heights(encounters: list[EncounterData], geom: NetworkGeometry, settings: FitSettings,
                          field: pl.DataFrame, cell_size_m: float) -> list[dict]:
    """One encounter_plots partition (split into encounters): each encounter's height unknowns fitted
    on its plots corrected by ``field`` (bias_field rows: radar, cell, shift_east_m, shift_north_m),
    as ``encounter_heights`` rows (``fit_heights``)."""
    by_radar = {r: g for (r,), g in field.group_by(["radar"])}
    return fit_heights([corrected_encounter(d, geom, by_radar, cell_size_m) for d in encounters], geom, settings)
