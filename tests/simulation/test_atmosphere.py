"""The simulator's atmosphere: pressure altitude against closed-form figures.

Tolerances: the functions are a handful of float64 powers, logs and products of numbers
below 5e4 m, so rounding is of the order of 1e-11 m; 1e-6 m (a micron) is far below anything
that matters (the transponder's smallest step is 25 ft = 7.6 m) and far above rounding. Where a
figure is a linearisation (per hPa), the tolerance is its second-order term, worked out below.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline import atmosphere as atm
from pipeline.simulation.atmosphere import Weather

FT = 0.3048
FL300 = 30_000 * FT  # 9144 m
HEIGHTS = np.linspace(-300.0, 14_000.0, 14_301)  # through the tropopause, 1 m apart


def test_isa_constants():
    assert atm.EXPONENT == pytest.approx(5.25588, abs=1e-5)
    assert atm.P11_HPA == pytest.approx(226.32, abs=0.01)  # the ISA table's tropopause pressure
    assert atm.pressure_hpa(0.0) == atm.P0_HPA


def test_standard_day_reports_the_height():
    """ISA (0 K, 1013.25 hPa, N = 0): pressure altitude is the height; in the troposphere bit for bit."""
    reported = atm.pressure_altitude_m(HEIGHTS)
    assert np.abs(reported - HEIGHTS).max() < 1e-6
    low = HEIGHTS[HEIGHTS <= atm.TROPOPAUSE_M]
    assert np.array_equal(atm.pressure_altitude_m(low), low)
    assert np.array_equal(Weather().pressure_altitude_m(low, 1e5, -2e5, 7200.0), low)
    # the ISA pressure table and its inverse agree
    assert np.abs(atm.isa_pressure_altitude_m(atm.pressure_hpa(HEIGHTS)) - HEIGHTS).max() < 1e-6


def test_warm_day_puts_aircraft_dT_over_T0_above_their_pressure_altitude():
    """ISA+10, standard QNH: in the troposphere the true height is exactly (T0 + 10) / T0 times the
    pressure altitude (hydrostatics with the same lapse rate): 3.47% (the issue's 'about 3.5%')."""
    z = atm.true_height_m(FL300, 10.0)
    assert z == pytest.approx(FL300 * 298.15 / 288.15, abs=1e-6)  # 9461.335 m
    assert z / FL300 - 1 == pytest.approx(0.03470, abs=1e-5)
    assert z - FL300 == pytest.approx(317.3, abs=0.05)  # the offset at FL300
    low = HEIGHTS[(HEIGHTS > 100) & (HEIGHTS <= atm.TROPOPAUSE_M)]
    ratio = low / atm.pressure_altitude_m(low, 10.0)
    assert np.abs(ratio - 298.15 / 288.15).max() < 1e-12
    # cold day: below the pressure altitude by the same rule
    assert atm.true_height_m(FL300, -10.0) == pytest.approx(FL300 * 278.15 / 288.15, abs=1e-6)
    # above the tropopause (both profiles isothermal) a layer thickens by T11' / T11
    h1, h2 = atm.pressure_altitude_m(np.array([12_000.0, 12_500.0]), 10.0)
    assert 500.0 / (h2 - h1) == pytest.approx(226.65 / 216.65, abs=1e-9)


def test_each_hpa_of_qnh_raises_the_aircraft_8_3_m_near_sea_level():
    """QNH 1014.25 (1 hPa above standard), ISA temperatures: at sea level the altimeter reads
    -(T0/L)((1014.25/1013.25)^(1/n) - 1) = -8.321 m = -27.3 ft. The hydrostatic linearisation
    R T0 / (g P0) = 8.324 m per hPa differs by the second-order term (T0/L)(1/n)(1 - 1/n)/2 (dP/P)^2
    = 3.3 mm, hence its 5 mm tolerance. Aloft the shift shrinks by the factor (1 - L z / T0)."""
    offset = -atm.pressure_altitude_m(0.0, 0.0, 1014.25)
    q = (1014.25 / 1013.25) ** (1 / atm.EXPONENT)
    assert offset == pytest.approx(atm.T0_K / atm.LAPSE_K_PER_M * (q - 1), abs=1e-9)
    assert offset == pytest.approx(8.321, abs=1e-3)
    assert offset == pytest.approx(atm.R_AIR * atm.T0_K / (atm.G0 * atm.P0_HPA * 100) * 100, abs=5e-3)
    assert offset / FT == pytest.approx(27.3, abs=0.05)
    at_fl300 = FL300 - atm.pressure_altitude_m(FL300, 0.0, 1014.25)
    assert at_fl300 == pytest.approx(offset * (1 - atm.LAPSE_K_PER_M * FL300 / atm.T0_K), abs=1e-6)  # 6.6 m
    # 20 hPa: 20 times the linearised shift less the second-order term, 1.33 m (to its third order, 0.02 m)
    second = atm.T0_K / atm.LAPSE_K_PER_M / atm.EXPONENT * (1 - 1 / atm.EXPONENT) / 2 * (20 / atm.P0_HPA) ** 2
    assert second == pytest.approx(1.33, abs=0.01)
    linear = 20 * atm.R_AIR * atm.T0_K / (atm.G0 * atm.P0_HPA * 100) * 100
    assert -atm.pressure_altitude_m(0.0, 0.0, 1033.25) == pytest.approx(linear - second, abs=0.03)


def test_geoid_undulation_shifts_heights_one_for_one():
    """Height above the ellipsoid = above the geoid + N: the report depends on h - N only."""
    h = np.array([500.0, 5_000.0, 11_500.0])
    for n in (-30.0, 12.5):
        assert np.allclose(atm.pressure_altitude_m(h + n, 10.0, 1020.0, n), atm.pressure_altitude_m(h, 10.0, 1020.0), atol=1e-6, rtol=0)
    assert np.array_equal(atm.pressure_altitude_m(h[:2] + 25.0, 0.0, atm.P0_HPA, 25.0), h[:2])


@pytest.mark.parametrize("dt,qnh", [(0.0, 1013.25), (10.0, 1013.25), (10.0, 1034.0), (-15.0, 990.0), (25.0, 1045.0)])
def test_inverse_continuous_and_monotone(dt, qnh):
    """true_height_m inverts pressure_altitude_m, through the tropopause, and reports rise with height."""
    reported = atm.pressure_altitude_m(HEIGHTS, dt, qnh, -6.0)
    assert np.abs(atm.true_height_m(reported, dt, qnh, -6.0) - HEIGHTS).max() < 1e-6
    step = np.diff(reported)
    # 1 m of height is T_ISA / T of pressure altitude (0.90 above the tropopause at ISA+25, 1.07 low
    # at ISA-15): between 0.85 and 1.15, changing smoothly, no jump at either tropopause
    assert step.min() > 0.85 and step.max() < 1.15
    assert np.abs(np.diff(step)).max() < 1e-3


def test_weather_fields_vary_linearly_in_space_and_time():
    w = Weather(10.0, 1022.0, 6.0, 2.0, 0.5, -6.0, 1.0, -0.5)
    assert w.qnh_at(0.0, 0.0, 0.0) == 1022.0
    assert w.qnh_at(-150e3, 50e3, 4 * 3600.0) == pytest.approx(1022.0 - 9.0 + 1.0 + 2.0)
    assert w.geoid_at(200e3, 100e3) == pytest.approx(-6.0 + 2.0 - 0.5)
    h = np.array([3_000.0, 9_000.0])
    e, n, t = np.array([-150e3, 120e3]), np.array([50e3, -30e3]), np.array([0.0, 3600.0])
    assert np.array_equal(w.pressure_altitude_m(h, e, n, t),
                          atm.pressure_altitude_m(h, 10.0, w.qnh_at(e, n, t), w.geoid_at(e, n)))
    # the day: ISA+10, QNH 1010-1034 puts reports 100-450 m below true heights of 3-12 km
    assert 70 < 3_000 - atm.pressure_altitude_m(3_000.0, 10.0, 1010.0, 0.0) < 110
    assert 420 < 9_000 - atm.pressure_altitude_m(9_000.0, 10.0, 1034.0, 0.0) < 460
