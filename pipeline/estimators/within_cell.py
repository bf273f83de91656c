"""Where in the cell: the field's gradient inside a cell, and measurements moved to its centre.

A cell's unknowns are the radars' shifts at its centre, but a sample (a time-robust piece, a
nonparametric tuple) measures the field where it was taken, up to 14 km from the centre of a
20 km cell; with 0.2 deg of azimuth bias at 100 km the shift turns by several metres per
kilometre. After a first solve, the plane through the solved shift differences of the cells
around (``difference_gradients``) says how much each measured difference changes from the
centre to the sample (``to_cell_centre``); the measurement less that change is the one the
cell's unknowns see. Differences only: radar data see nothing else, and any per-cell gauge
(the mean over the radars of a cell) cancels. Both field estimators use it: the time-robust
offsets (``pair_changes``) and the nonparametric tuples (``tuple_changes``).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from pipeline.estimators.field_solve import supported_keys
from pipeline.grid import cell_centres


def difference_gradients(cells: list[tuple[int, int]], radars: list[int], shifts: np.ndarray, size_m: float,
                         radius_cells: int) -> dict:
    """Per (cell, radar a, radar b), the spatial gradient (2x2, per metre: rows east/north of
    ``s_b - s_a``, columns d/d east, d/d north) of a solved field's shift differences.

    ``cells``, ``radars``, ``shifts``: one entry per solved (cell, radar) (col, row; radar index;
    shift (2,)). The gradient is the least-squares plane through ``s_b - s_a`` over the cells within
    ``radius_cells`` of the cell (a square of 2 radius + 1 cells a side) where both radars are
    solved; none (left out) where those cells do not span a plane. Keys have a < b. Differences
    only, so any per-cell gauge (the mean over the radars of a cell) cancels.

    All the (cell, a, b) at once: the plane's normal equations in cell units (their sums over the
    square, offset by offset), solved per key; a plane is spanned where their integer Gram matrix
    is regular (the cells not all on one line).
    """
    cells = np.asarray(cells, np.int64).reshape(-1, 2)
    radars = np.asarray(radars, np.int64)
    shifts = np.asarray(shifts, float).reshape(-1, 2)
    if radars.size == 0:
        return {}
    # the solved (cell, radar)s on a padded grid: index of each distinct cell, its radars' shifts
    distinct, cell_of = np.unique(cells, axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
    n_radars = int(radars.max()) + 1
    present = np.zeros((distinct.shape[0], n_radars), bool)
    value = np.zeros((distinct.shape[0], n_radars, 2))
    present[cell_of, radars] = True
    value[cell_of, radars] = shifts
    low = distinct.min(axis=0) - radius_cells
    extent = distinct.max(axis=0) + radius_cells - low + 1
    grid = np.full((extent[0], extent[1]), -1, np.int64)
    grid[distinct[:, 0] - low[0], distinct[:, 1] - low[1]] = np.arange(distinct.shape[0])
    # every (cell, a < b) with both radars solved there
    a_idx, b_idx = np.triu_indices(n_radars, 1)
    key_cell, key_pair = np.nonzero(present[:, a_idx] & present[:, b_idx])
    a, b = a_idx[key_pair], b_idx[key_pair]
    n = key_cell.size
    gram = np.zeros((n, 3, 3), np.int64)  # sums of (1, dc, dr)(1, dc, dr)' over the cells used
    moment = np.zeros((n, 3, 2))  # sums of (1, dc, dr) (s_b - s_a)'
    for dc in range(-radius_cells, radius_cells + 1):
        for dr in range(-radius_cells, radius_cells + 1):
            other = grid[distinct[key_cell, 0] + dc - low[0], distinct[key_cell, 1] + dr - low[1]]
            used = other >= 0
            used[used] = present[other[used], a[used]] & present[other[used], b[used]]
            x = np.array([1, dc, dr], np.int64)
            gram[used] += np.outer(x, x)
            difference = value[other[used], b[used]] - value[other[used], a[used]]
            moment[used] += x[None, :, None] * difference[:, None, :]
    g = gram.astype(float)
    # the integer Gram determinant, exactly: zero where the cells used lie on one line (or are < 3)
    det = (gram[:, 0, 0] * (gram[:, 1, 1] * gram[:, 2, 2] - gram[:, 1, 2] * gram[:, 2, 1])
           - gram[:, 0, 1] * (gram[:, 1, 0] * gram[:, 2, 2] - gram[:, 1, 2] * gram[:, 2, 0])
           + gram[:, 0, 2] * (gram[:, 1, 0] * gram[:, 2, 1] - gram[:, 1, 1] * gram[:, 2, 0]))
    ok = det != 0
    if not ok.any():
        return {}
    coef = np.linalg.solve(g[ok], moment[ok])  # (k, 3, 2): offset, d/d col, d/d row
    out = {}
    for (col, row), ka, kb, c in zip(distinct[key_cell[ok]].tolist(), a[ok].tolist(), b[ok].tolist(), coef):
        out[((col, row), ka, kb)] = c[1:3].T / size_m
    return out


def field_gradients(solution, cell_rows: list[dict], cell_size_m: float, radius_cells: int, min_count: int) -> dict:
    """``difference_gradients`` of a stage-2 solution (``field_solve.FieldSolution``, keys (cell
    index into ``cell_rows``, radar)) over cells of ``cell_size_m``, from the (cell, radar)s with at
    least ``min_count`` samples only (``field_solve.supported_keys``: where the field is published;
    a thinner cell can have a direction held by the solve's ridge alone, rounding noise that a
    plane through it would spread to its neighbours)."""
    keep = supported_keys(solution.keys, cell_rows, min_count)
    keys = [key for key, ok in zip(solution.keys, keep) if ok]
    cells = [(cell_rows[k]["cell_col"], cell_rows[k]["cell_row"]) for k, _ in keys]
    return difference_gradients(cells, [r for _, r in keys], solution.shift[keep], cell_size_m, radius_cells)


def recentred_solves(solution, cell_rows: list[dict], cell_size_m: float, radius_cells: int, min_count: int,
                     build_sets: Callable[[dict], list[dict]], solve: Callable[[list[dict], dict], object],
                     passes: int):
    """``passes`` more stage-2 solves, each from the samples moved to their cells' centres by the
    gradient of the field solved last (``field_gradients``, from the cells with ``min_count``
    samples): ``build_sets(gradients)`` makes the cells' quadratics (rows as ``cell_rows``) from
    the moved samples, ``solve(cell_rows, gradients)`` solves them (its sandwich scores from the
    same moved samples). Returns the last solution and its cell rows."""
    for _ in range(passes):
        gradients = field_gradients(solution, cell_rows, cell_size_m, radius_cells, min_count)
        cell_rows = build_sets(gradients)
        solution = solve(cell_rows, gradients)
    return solution, cell_rows


def to_cell_centre(difference_gradient: np.ndarray, offset_m: np.ndarray) -> np.ndarray:
    """How much ``s_b - s_a`` changes from a cell's centre to points ``offset_m`` (n, 2) from it,
    with gradients (n, 2, 2) from ``difference_gradients``: subtract its projection from an offset
    measured there to move the measurement to the centre."""
    return np.einsum("nij,nj->ni", difference_gradient, offset_m)


def centre_offsets(col: np.ndarray, row: np.ndarray, east_m: np.ndarray, north_m: np.ndarray,
                   cell_size_m: float) -> np.ndarray:
    """(n, 2): points (east, north) less the centres of their cells (col, row)."""
    ce, cn = cell_centres(col, row, cell_size_m)
    return np.stack([np.asarray(east_m) - ce, np.asarray(north_m) - cn], axis=1)


# a (cell col, cell row, radar a, radar b) packed into one int64: col and row offset into 21 bits
# each, radars 10 bits each (62 bits); the gradients' keys and the rows' looked up by one sort
_CELL_BITS, _RADAR_BITS = 21, 10


def _pair_keys(col: np.ndarray, row: np.ndarray, radar_a: np.ndarray, radar_b: np.ndarray) -> np.ndarray:
    """(n,) int64: each (cell col, cell row, radar a, radar b) as one integer (``_CELL_BITS``, ``_RADAR_BITS``)."""
    half = 1 << (_CELL_BITS - 1)
    col, row = np.asarray(col, np.int64) + half, np.asarray(row, np.int64) + half
    radar_a, radar_b = np.asarray(radar_a, np.int64), np.asarray(radar_b, np.int64)
    for v, bits in ((col, _CELL_BITS), (row, _CELL_BITS), (radar_a, _RADAR_BITS), (radar_b, _RADAR_BITS)):
        if v.size and (v.min() < 0 or v.max() >= 1 << bits):
            raise ValueError(f"cell or radar index beyond the {bits} bits of a gradient key")
    return (((col << _CELL_BITS | row) << _RADAR_BITS | radar_a) << _RADAR_BITS) | radar_b


def _gradient_table(gradients: dict, col: np.ndarray, row: np.ndarray, radar_a: np.ndarray,
                    radar_b: np.ndarray) -> np.ndarray:
    """(n, 2, 2): the gradient of ``s_b - s_a`` per row (either order of the radars; zero where the
    cell has none, and for a == b), by one sorted search of the rows' keys among the gradients'."""
    n = np.asarray(col).size
    table = np.zeros((n, 2, 2))
    if n == 0 or not gradients:
        return table
    known = list(gradients)
    keys = _pair_keys([k[0][0] for k in known], [k[0][1] for k in known], [k[1] for k in known],
                      [k[2] for k in known])
    order = np.argsort(keys)
    keys = keys[order]
    values = np.array([gradients[k] for k in known], dtype=float).reshape(-1, 2, 2)[order]
    radar_a, radar_b = np.asarray(radar_a), np.asarray(radar_b)
    wanted = _pair_keys(col, row, np.minimum(radar_a, radar_b), np.maximum(radar_a, radar_b))
    at = np.minimum(np.searchsorted(keys, wanted), keys.size - 1)
    found = (keys[at] == wanted) & (radar_a != radar_b)
    ahead = found & (radar_a < radar_b)
    behind = found & (radar_a > radar_b)
    table[ahead] = values[at[ahead]]
    table[behind] = -values[at[behind]]
    return table


def pair_changes(col: np.ndarray, row: np.ndarray, east_m: np.ndarray, north_m: np.ndarray, radar_a: np.ndarray,
                 radar_b: np.ndarray, gradients: dict, cell_size_m: float) -> np.ndarray:
    """Per measurement of ``s_b - s_a`` taken at (east, north) in cell (col, row): how much that
    difference changes from the cell's centre to there (n, 2), by ``gradients``
    (``difference_gradients``); zero where the cell has no gradient for the pair."""
    col, row = np.asarray(col), np.asarray(row)
    grad = _gradient_table(gradients, col, row, np.asarray(radar_a), np.asarray(radar_b))
    return to_cell_centre(grad, centre_offsets(col, row, east_m, north_m, cell_size_m))


def tuple_changes(col: np.ndarray, row: np.ndarray, z: np.ndarray, radar: np.ndarray, tuple_id: np.ndarray,
                  gradients: dict, cell_size_m: float) -> np.ndarray:
    """Per row of a nonparametric tuple (radar's synchronised position ``z`` (n, 2), global
    ``radar``, ``tuple_id`` one per tuple, in cell (col, row)): the change, from the cell's centre
    to the tuple's position (the mean of its rows, where its cell was chosen), of the row's shift
    relative to the tuple's radars, ``s_i - mean_j s_j``, by ``gradients`` (``difference_gradients``:
    ``mean_j grad(s_i - s_j)``). Subtracted from ``z``, it moves the tuple to its cell's centre: the
    tuple's eliminated true position absorbs the common part, so for a field linear over the cell
    the tuple's quadratic is then exactly that of its shifts at the centre. A pair of radars
    without a gradient in the cell adds zero."""
    n = radar.size
    if n == 0:
        return np.zeros((0, 2))
    _, t = np.unique(tuple_id, return_inverse=True)
    t = t.ravel()
    k = np.bincount(t)
    mean = np.stack([np.bincount(t, weights=z[:, a]) for a in (0, 1)], axis=1) / k[:, None]
    offset = centre_offsets(col, row, mean[t, 0], mean[t, 1], cell_size_m)
    # every ordered pair (i, j) of rows of one tuple: rows sorted by tuple, then j over the tuple's rows
    order = np.argsort(t, kind="stable")
    start = np.concatenate([[0], np.cumsum(k)[:-1]])
    i_rows = np.repeat(np.arange(n), k[t])
    j_rows = order[start[t][i_rows] + (np.arange(i_rows.size) - np.repeat(np.cumsum(k[t]) - k[t], k[t]))]
    grad = _gradient_table(gradients, col[i_rows], row[i_rows], radar[j_rows], radar[i_rows])  # of s_i - s_j
    # summed per row in the order of its pairs (as np.add.at would, without its per-element cost)
    total = np.stack([np.bincount(i_rows, weights=grad[:, p, q], minlength=n) for p in (0, 1) for q in (0, 1)],
                     axis=1).reshape(n, 2, 2)
    return to_cell_centre(total / k[t][:, None, None], offset)
