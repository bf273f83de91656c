"""Where in the cell: the nonparametric tuples moved to their cell's centre by the field's gradient."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipeline.estimators.field_solve import CellSet, solve_field
from pipeline.estimators.nonparametric import GRADIENT_PASSES, _tuple_scores, cells_part
from pipeline.estimators.within_cell import difference_gradients, recentred_solves, tuple_changes
from pipeline.grid import cell_centres, cell_index

SIZE = 20_000.0
RADARS = ("A", "B", "C")
# a field linear over the network per radar: s_i(x) = a_i + J_i x (m; J per metre): the shift
# differences turn by 1-4 m per km, as 0.2 deg of azimuth bias does at 100 km
OFFSET = np.array([[40.0, -20.0], [-30.0, 10.0], [0.0, 25.0]])
J = np.array([[[2e-3, -1e-3], [1e-3, 3e-3]], [[-1e-3, 0.5e-3], [-0.5e-3, -1.5e-3]], [[0.0, 0.0], [0.0, 0.0]]])


def _shift(radar: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return OFFSET[radar] + np.einsum("nij,nj->ni", J[radar], xy)


# a curved field: the linear one plus a sinusoid in east of 150 m and a 400 km period per radar
# (the shape of an azimuth sinusoid 60 km from its radar), up to 2.4 m/km more, bending across a cell
WAVE = np.array([[150.0, 75.0], [-100.0, 120.0], [0.0, 0.0]])


def _curved(radar: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return _shift(radar, xy) + WAVE[radar] * np.sin(2 * np.pi * xy[:, :1] / 400e3 + radar[:, None])


# where in its cell a tuple is taken (fractions of the cell, east and north): the north-east
# quarter (5 km east and north of the centre on average), or an east-west corridor 7.5 km north
QUARTER = ((0.55, 0.95), (0.55, 0.95))
CORRIDOR = ((0.02, 0.98), (0.8, 0.95))


def _tuples(rng, n_cells=6, per_cell=40, noise=3.0, field=_shift, where=QUARTER) -> pl.DataFrame:
    """Tuples of 2 or 3 radars over n_cells x n_cells cells, each taken ``where`` in its cell:
    z_i = x + s_i(z's mean) + noise, ``field`` s."""
    rows = []
    k = 0
    for col in range(n_cells):
        for row in range(n_cells):
            for _ in range(per_cell):
                radar = np.arange(3) if rng.random() < 0.7 else np.sort(rng.choice(3, 2, replace=False))
                x = (np.array([col, row]) + [rng.uniform(*where[0]), rng.uniform(*where[1])]) * SIZE
                # where the field is sampled: the tuple's mean, p = x + mean_i s_i(p), by iteration
                # (the field moves by a few m per km: each step shrinks the miss ~300-fold)
                p = x
                for _ in range(4):
                    p = x + field(radar, np.tile(p, (radar.size, 1))).mean(axis=0)
                z = x + field(radar, np.tile(p, (radar.size, 1))) + rng.normal(0.0, noise, (radar.size, 2))
                c, r = cell_index(z[:, 0].mean(), z[:, 1].mean(), SIZE)
                for i, zi in zip(radar, z):
                    rows.append({"encounter_id": f"e{k // 5}", "epoch_s": float(k), "radar": RADARS[i], "radar_idx": int(i),
                                 "east_m": zi[0], "north_m": zi[1], "w_ee": max(noise, 1.0) ** -2, "w_en": 0.0, "w_nn": max(noise, 1.0) ** -2,
                                 "cell_col": int(c), "cell_row": int(r), "cell": f"c{c}_{r}", "height_m": 9000.0})
                k += 1
    return pl.DataFrame(rows)


def _exact_gradients(n_cells: int, rng) -> dict:
    """difference_gradients of the true field at the cell centres, each cell in its own gauge."""
    cells, radars, shifts = [], [], []
    for col in range(n_cells):
        for row in range(n_cells):
            centre = np.array(cell_centres(col, row, SIZE), float)
            gauge = rng.normal(0.0, 50.0, 2)
            for i in range(3):
                cells.append((col, row))
                radars.append(i)
                shifts.append(_shift(np.array([i]), centre[None])[0] + gauge)
    return difference_gradients(cells, radars, np.array(shifts), SIZE, radius_cells=1)


def test_tuples_move_to_their_cell_centre_exactly_on_a_linear_field():
    rng = np.random.default_rng(2)
    t = _tuples(rng, n_cells=4, per_cell=10, noise=0.0)
    col, row, radar = t["cell_col"].to_numpy(), t["cell_row"].to_numpy(), t["radar_idx"].to_numpy()
    z = np.stack([t["east_m"].to_numpy(), t["north_m"].to_numpy()], axis=1)
    tid = t["epoch_s"].to_numpy().astype(np.int64)
    moved = z - tuple_changes(col, row, z, radar, tid, _exact_gradients(4, rng), SIZE)
    centre = np.stack(cell_centres(col, row, SIZE), axis=1)
    # moved, every row of a tuple is one common position plus its radar's shift at the cell's centre
    common = moved - _shift(radar, centre)
    spread = pl.DataFrame({"t": tid, "e": common[:, 0], "n": common[:, 1]}).group_by("t").agg(
        (pl.col("e").max() - pl.col("e").min()).alias("de"), (pl.col("n").max() - pl.col("n").min()).alias("dn"))
    assert float(spread.select(pl.max_horizontal("de", "dn")).max().item()) < 1e-6  # m, rounding of ~1e5 m positions
    # where they were taken, the differences were metres to tens of metres away from the centre's
    raw = z - _shift(radar, centre)
    spread_raw = pl.DataFrame({"t": tid, "e": raw[:, 0]}).group_by("t").agg((pl.col("e").max() - pl.col("e").min()).alias("d"))
    assert float(spread_raw["d"].max()) > 10.0


def _sets(rows: list[dict]) -> list[CellSet]:
    return [CellSet(r["cell"], r["cell_col"], r["cell_row"], tuple(r["radar_idx"]),
                    np.array(r["a"]).reshape(2 * len(r["radar_idx"]), -1), np.array(r["b"]), r["c"],
                    tuple(r["n_by_radar"]), r["dof"]) for r in rows]


@pytest.mark.parametrize("field, where, left, z_max", [(_shift, QUARTER, 0.1, 1.4), (_curved, CORRIDOR, 0.15, 1.6)],
                         ids=["linear-quarter", "curved-corridor"])
def test_the_gradient_passes_remove_the_offset_of_tuples_taken_off_centre(field, where, left, z_max):
    rng = np.random.default_rng(7)
    t = _tuples(rng, field=field, where=where)
    table = t.to_arrow()

    def solve(rows, gradients):
        return solve_field(_sets(rows), gauge="mean", reference=None, method="fixed", fallback=1e-3, n_probes=8,
                           scores=_tuple_scores(t, RADARS, gradients, SIZE))

    first_rows = sorted(cells_part(table, 3), key=lambda r: r["cell"])
    first = solve(first_rows, None)
    # a field solved only for its gradient: the same field, no sds (the estimator's first solve)
    bare = solve_field(_sets(first_rows), gauge="mean", reference=None, method="fixed", fallback=1e-3, n_probes=8, sds=False)
    np.testing.assert_array_equal(bare.shift, first.shift)
    assert np.isnan(bare.sd).all()
    moved, moved_rows = recentred_solves(first, first_rows, SIZE, 3, 0,
                                         lambda g: sorted(cells_part(table, 3, g, SIZE), key=lambda r: r["cell"]), solve,
                                         GRADIENT_PASSES)

    def errors(solution, rows):
        """Relative-shift errors at the cell centres (the mean gauge) over their sds."""
        truth = {}
        for k, r in solution.keys:
            centre = np.array(cell_centres(rows[k]["cell_col"], rows[k]["cell_row"], SIZE), float)
            present = np.array(rows[k]["radar_idx"])
            truth[(k, r)] = field(np.array([r]), centre[None])[0] - field(present, np.tile(centre, (present.size, 1))).mean(0)
        err = solution.shift - np.array([truth[key] for key in solution.keys])
        return float(np.sqrt(np.mean(err**2))), float(np.sqrt(np.mean((err / solution.sd) ** 2)))

    rms_first, z_first = errors(first, first_rows)
    rms_moved, z_moved = errors(moved, moved_rows)
    # taken 5 km east and north of the centre on average (7.5 km north in the corridor), the
    # tuples see the differences of 1-4 m/km gradients 5-20 m away: that offset is the first
    # field's error (measured 9.2 m and 11.7 sds; curved, in the corridor, 10.9 m and 11.2), far
    # beyond its sds (~0.35 m from ~40 tuples of 3 m noise per cell)
    assert rms_first > 5.0 and z_first > 10.0
    # moved by the field's own gradient (a plane over 7 x 7 cells of noisy shifts), what is left on
    # the linear field is the noise: errors / sd of chi-square scale over 216 terms (RMS within
    # ~10% of 1; the sds err on the safe side, floored at the model's variance, and the plane's own
    # noise adds a little: measured 0.39 m and 0.90 here, 0.36-0.44 m and 0.82-0.99 over eleven
    # other seeds). On the curved field the plane over 140 km of a 400 km sinusoid misses part of
    # the gradient and all of the bend inside a cell, more so at the edge cells where the plane is
    # one-sided: a systematic rest of a few tenths of a metre, so the sds hold a little less
    # (measured 0.65 m and 1.26 here, 0.56-0.66 m and 1.09-1.26 over five other seeds)
    assert rms_moved < left * rms_first
    assert 0.7 < z_moved < z_max


def _lstsq_gradients(cells, radars, shifts, size_m, radius):
    """The plane through each (cell, a < b)'s differences over the square around it, one lstsq each (in metres)."""
    by_cell: dict = {}
    for cell, r, s in zip(cells, radars, shifts):
        by_cell.setdefault(tuple(cell), {})[r] = s
    out = {}
    for (col, row), present in by_cell.items():
        for a in sorted(present):
            for b in sorted(present):
                if b <= a:
                    continue
                design, values = [], []
                for dc in range(-radius, radius + 1):
                    for dr in range(-radius, radius + 1):
                        other = by_cell.get((col + dc, row + dr), {})
                        if a in other and b in other:
                            design.append((1.0, dc * size_m, dr * size_m))
                            values.append(other[b] - other[a])
                if len(design) >= 3 and np.linalg.matrix_rank(np.array(design)) == 3:
                    out[((col, row), a, b)] = np.linalg.lstsq(np.array(design), np.array(values), rcond=None)[0][1:3].T
    return out


def test_difference_gradients_are_each_keys_least_squares_plane():
    """On a random field over a sparse grid (radars missing at random, a row of cells alone, so that
    some squares hold their cells on one line and span no plane): the same keys as one lstsq per
    (cell, a, b), and the same planes to rounding (the normal equations in cell units: ~1e-14)."""
    rng = np.random.default_rng(3)
    cells, radars, shifts = [], [], []
    for col in range(-4, 5):
        for row in range(-3, 4):
            for r in range(4):
                if rng.random() < 0.6:
                    cells.append((col, row)), radars.append(r), shifts.append(rng.normal(0.0, 30.0, 2))
    for col in range(20, 26):  # a line of cells: their squares span no plane
        for r in (0, 1):
            cells.append((col, 10)), radars.append(r), shifts.append(rng.normal(0.0, 30.0, 2))
    got = difference_gradients(cells, radars, np.array(shifts), SIZE, radius_cells=1)
    want = _lstsq_gradients(cells, radars, shifts, SIZE, 1)
    assert set(got) == set(want)
    assert not any(k[0][1] == 10 for k in got)
    assert len(got) > 50
    for k, w in want.items():
        np.testing.assert_allclose(got[k], w, rtol=1e-11, atol=1e-12 * np.abs(w).max())
