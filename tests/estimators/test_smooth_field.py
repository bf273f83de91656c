"""The field height refit's smooth correction (``smooth_field``): a field's low-order polar part.

Three radars over a grid of 20 km cells, each row's Jacobian that of a flat view (range along
the radial, azimuth in degrees over ground range across it). A relative field made exactly of
the model's functions comes back to rounding, and with ``varying_only`` the field of its varying
terms alone; noise on it is mostly removed (what is left is its projection on the model's 24
coefficients, about sqrt(24 / 2 rows) of the noise); a field the model cannot follow is not invented.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.estimators.smooth_field import POLAR_TERMS, RANGE_TERMS, VARYING, polar_basis, smooth_field

SIZE = 20e3
RADARS = {"A": np.array([0.0, 0.0]), "B": np.array([150e3, 40e3]), "C": np.array([60e3, -130e3])}


def network(coef: dict[str, np.ndarray], sd_m: float = 10.0):
    """Rows of every radar within 250 km of it over the grid, their true absolute shifts from the
    model coefficients ``coef`` (per radar: POLAR_TERMS, range then azimuth), relative."""
    rows = []
    for radar, at in RADARS.items():
        for col in range(-12, 20):
            for row in range(-19, 14):
                e, n = (col + 0.5) * SIZE, (row + 0.5) * SIZE
                dx, dy = e - at[0], n - at[1]
                r = np.hypot(dx, dy)
                if not 5e3 < r < 250e3:
                    continue
                d_rho = np.array([dx, dy]) / r
                d_az = np.degrees(np.array([dy, -dx]) / r ** 2)
                of_range, of_azimuth = polar_basis(np.array([r]), np.array([np.arctan2(dx, dy)]))
                local = np.array([of_range[0] @ coef[radar][:RANGE_TERMS], of_azimuth[0] @ coef[radar][RANGE_TERMS:]])
                shift = np.linalg.solve(np.stack([d_rho, d_az]), local)
                rows.append({"radar": radar, "cell": f"{int(SIZE)}_E{col}_N{row}", "e": shift[0], "n": shift[1],
                             "_d_rho_e": d_rho[0], "_d_rho_n": d_rho[1], "_d_az_e": d_az[0], "_d_az_n": d_az[1]})
    f = pl.DataFrame(rows).filter(pl.len().over("cell") >= 2)
    f = f.with_columns((pl.col("e") - pl.col("e").mean().over("cell")).alias("shift_east_m"),
                       (pl.col("n") - pl.col("n").mean().over("cell")).alias("shift_north_m"),
                       pl.lit(sd_m).alias("sd_east_m"), pl.lit(sd_m).alias("sd_north_m"))
    return f.drop("e", "n")


def coefficients(seed: int) -> dict[str, np.ndarray]:
    """Range biases of tens of metres, gains, range errors growing with range, azimuth biases and
    errors of 0.05-0.3 deg in one and two periods."""
    rng = np.random.default_rng(seed)
    scale = np.array([100.0, 40.0, 20.0, 0.1, 0.2, 0.2, 0.05, 0.05])
    return {r: rng.normal(0.0, 1.0, POLAR_TERMS) * scale for r in RADARS}


def test_a_field_of_the_model_comes_back():
    field = network(coefficients(1))
    out = smooth_field(field, RADARS, SIZE)
    assert out.select("radar", "cell").equals(field.select("radar", "cell"))
    true = np.stack([field["shift_east_m"], field["shift_north_m"]])
    assert np.sqrt(np.mean(true ** 2)) > 50.0  # metres: a field worth following
    np.testing.assert_allclose(np.stack([out["shift_east_m"], out["shift_north_m"]]), true, rtol=0, atol=1e-6)
    # the varying terms alone: the field of the same coefficients with the others zero
    varying = network({r: c * VARYING for r, c in coefficients(1).items()})
    part = smooth_field(field, RADARS, SIZE, varying_only=True)
    want = np.stack([varying["shift_east_m"], varying["shift_north_m"]])
    assert np.sqrt(np.mean((true - want) ** 2)) > 50.0  # the constants and gains are left out
    np.testing.assert_allclose(np.stack([part["shift_east_m"], part["shift_north_m"]]), want, rtol=0, atol=1e-6)


def test_noise_on_the_field_is_mostly_removed():
    field = network(coefficients(2))
    rng = np.random.default_rng(3)
    noise = rng.normal(0.0, 10.0, (field.height, 2))
    noisy = field.with_columns(pl.col("shift_east_m") + noise[:, 0], pl.col("shift_north_m") + noise[:, 1])
    out = smooth_field(noisy, RADARS, SIZE)
    left = np.stack([out["shift_east_m"] - field["shift_east_m"], out["shift_north_m"] - field["shift_north_m"]])
    # 24 coefficients over 2 x rows coordinates: the projected noise's RMS is 10 m x sqrt(24 / (2 rows))
    expected = 10.0 * np.sqrt(3 * POLAR_TERMS / (2 * field.height))
    assert field.height > 1000 and expected < 1.2
    assert np.sqrt(np.mean(left ** 2)) < 1.5 * expected


def test_a_field_the_model_cannot_follow_is_not_invented():
    """A checkerboard of +-20 m east on one radar (no low-order part): the model's field is small."""
    field = network({r: np.zeros(POLAR_TERMS) for r in RADARS})
    col = field["cell"].str.extract(r"_E(-?\d+)_").cast(pl.Int64).to_numpy()
    row = field["cell"].str.extract(r"_N(-?\d+)$").cast(pl.Int64).to_numpy()
    board = np.where((col + row) % 2 == 0, 20.0, -20.0) * (field["radar"] == "A").to_numpy()
    out = smooth_field(field.with_columns(pl.Series("shift_east_m", board)), RADARS, SIZE)
    assert np.sqrt(np.mean(out["shift_east_m"].to_numpy() ** 2)) < 2.0  # metres, of 20 m
