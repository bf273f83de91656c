"""Reading stage partitions into the estimators' arrays, and writing their own stage tables back.

Shared by the estimators: ``encounters_from_table`` (an ``encounter_plots`` partition as
one ``EncounterData`` per encounter, for the parametric fits and the nonparametric tuples)
and ``cell_sets_table`` (the per-cell quadratics as the ``cell_sets`` and
``cross_track_sets`` stage tables).
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pyarrow as pa

from pipeline import geometry
from pipeline.estimators.encounter_fit import EncounterData
from pipeline.estimators.measurement import PSR_SUFFIX, NetworkGeometry, plot_points


def encounters_from_table(table: pa.Table, geom: NetworkGeometry, frame: geometry.Frame) -> list[EncounterData]:
    """Split one encounter_plots partition into encounters (sorted by encounter, then time)."""
    df = pl.from_arrow(table).sort(["encounter_id", "time_s", "plot_id"])
    if df.height == 0:
        return []
    if "sensor" in df.columns and any(r.endswith(PSR_SUFFIX) for r in geom.radars):  # PSR sensors apart
        radar = geom.plot_radars(df["radar"].to_list(), df["sensor"].to_list())
    else:
        radar = df["radar"].replace_strict(list(geom.radars), list(range(len(geom.radars))), return_dtype=pl.Int64).to_numpy()
    pts = plot_points(
        frame, radar, df["east_m"].to_numpy(), df["north_m"].to_numpy(), df["up_m"].to_numpy(),
        df["lat_deg"].to_numpy(), df["lon_deg"].to_numpy(),
    )
    run = df["encounter_id"].rle_id().to_numpy()  # the encounters' runs, without the ids as Python strings
    starts = np.concatenate([[0], np.nonzero(run[1:] != run[:-1])[0] + 1, [run.size]])
    ids = df["encounter_id"].gather(starts[:-1]).to_list()
    t, r, a = df["time_s"].to_numpy(), df["range_m"].to_numpy(), df["azimuth_deg"].to_numpy()
    h, plot_id = df["height_m"].to_numpy(), df["plot_id"].to_numpy()
    lat, lon = df["lat_deg"].to_numpy(), df["lon_deg"].to_numpy()
    # without a NaN, np.mean is np.nanmean to the bit (the same sum over the same count), at less cost per call
    mean = np.nanmean if np.isnan(lat).any() or np.isnan(lon).any() else np.mean
    out = []
    for e, lo, hi in zip(ids, starts[:-1], starts[1:]):
        sl = slice(lo, hi)
        out.append(
            EncounterData(
                e, t[sl], r[sl], a[sl],
                type(pts)(pts.radar[sl], pts.measured_xy[sl], pts.measured_up[sl], pts.slopes[sl]),
                h[sl], (float(mean(lat[sl])), float(mean(lon[sl]))), plot_id[sl],
            )
        )
    return out


def cell_sets_table(rows: list[dict], geom: NetworkGeometry) -> pa.Table:
    """Per-cell quadratics (dicts with ``radar_idx``) as a stage table with radar ids in ``radars``."""
    return pa.Table.from_pylist(
        [
            {**{k: v for k, v in r.items() if k != "radar_idx"}, "radars": [geom.radars[i] for i in r["radar_idx"]]}
            for r in rows
        ]
    )
