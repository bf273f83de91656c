"""Pressure altitude: what a transponder reports for an aircraft at a true height.

Mode C / Mode S altitude (and the ASTERIX flight level) is **pressure altitude**: the
height at which the International Standard Atmosphere (ISA) has the static pressure the
aircraft's altimeter measures, with the altimeter set to 1013.25 hPa. On a real day it
differs from the true height by tens to hundreds of metres (contract, section 1). This
module is the simulator's model of that day; it reads no file and draws no random number.

The model, in the usual textbook form (constant gravity ``G0``, so heights above the geoid
are geopotential heights):

* ISA: sea-level pressure ``P0`` = 1013.25 hPa and temperature ``T0`` = 288.15 K, lapse
  rate ``L`` = 6.5 K/km up to the tropopause at 11 km, isothermal (216.65 K) above.
* The day's atmosphere is ISA shifted by a temperature deviation ``dT`` at every height
  (T(z) = T_ISA(z) + dT, "ISA+dT"), hydrostatic, with pressure ``QNH`` at sea level (QNH is
  taken as the sea-level pressure, which is what it is at a sea-level aerodrome).
* Height above the geoid z = ellipsoidal height h - N, N the geoid undulation.

Pressure altitude is then ``isa_pressure_altitude_m(pressure_hpa(h - N, dT, QNH))``. In the
troposphere it has a closed form, ``H = (T0/L)(1 - q) + q (T0/(T0 + dT)) z`` with
``q = (QNH/P0)^(1/n)``, ``n = G0/(R L)``, from which the rules of thumb follow: a warm day
puts the aircraft ``dT/T0`` above its pressure altitude (3.47% at ISA+10), and each hPa of
QNH above 1013.25 puts it ``R T0 / (G0 P0)`` = 8.32 m (27.3 ft) higher near sea level, a
little less aloft (the factor ``1 - L z / T0``: 6.6 m per hPa at FL300).
"""

from __future__ import annotations

import numpy as np

P0_HPA = 1013.25  # ISA sea-level pressure
T0_K = 288.15  # ISA sea-level temperature
LAPSE_K_PER_M = 0.0065  # ISA tropospheric lapse rate
TROPOPAUSE_M = 11_000.0  # ISA tropopause (geopotential height)
G0 = 9.80665  # standard gravity, m/s^2
R_AIR = 287.05287  # specific gas constant of dry air, J/(kg K) (ICAO)
EXPONENT = G0 / (R_AIR * LAPSE_K_PER_M)  # n = 5.25588
T11_K = T0_K - LAPSE_K_PER_M * TROPOPAUSE_M  # 216.65 K
P11_HPA = P0_HPA * (T11_K / T0_K) ** EXPONENT  # 226.32 hPa, the ISA pressure at the tropopause


def pressure_hpa(height_above_geoid_m, temperature_deviation_k=0.0, qnh_hpa=P0_HPA) -> np.ndarray:
    """Static pressure (hPa) at a height above the geoid (m) in an ISA+dT atmosphere with
    sea-level pressure ``qnh_hpa``: hydrostatic, temperature ``T_ISA(z) + dT``, the tropopause
    at 11 km. Arrays broadcast."""
    z = np.asarray(height_above_geoid_m, float)
    dt = np.asarray(temperature_deviation_k, float)
    qnh = np.asarray(qnh_hpa, float)
    t0 = T0_K + dt
    t11 = T11_K + dt
    below = qnh * (np.maximum(1.0 - LAPSE_K_PER_M * np.minimum(z, TROPOPAUSE_M) / t0, 0.0)) ** EXPONENT
    above = qnh * (t11 / t0) ** EXPONENT * np.exp(-G0 * (z - TROPOPAUSE_M) / (R_AIR * t11))
    return np.where(z <= TROPOPAUSE_M, below, above)


def isa_pressure_altitude_m(pressure) -> np.ndarray:
    """The ISA height (m) at which the standard atmosphere has this pressure (hPa): the
    pressure altitude an altimeter set to 1013.25 hPa shows."""
    p = np.asarray(pressure, float)
    below = (T0_K / LAPSE_K_PER_M) * (1.0 - (p / P0_HPA) ** (1.0 / EXPONENT))
    above = TROPOPAUSE_M + (R_AIR * T11_K / G0) * np.log(P11_HPA / p)
    return np.where(p >= P11_HPA, below, above)


def pressure_altitude_m(height_m, temperature_deviation_k=0.0, qnh_hpa=P0_HPA, geoid_undulation_m=0.0) -> np.ndarray:
    """Pressure altitude (m) of aircraft at ellipsoidal heights ``height_m``, on a day with
    temperature deviation ``dT`` (K), sea-level pressure ``qnh_hpa`` and geoid undulation ``N``
    (m; height above the ellipsoid = above the geoid + N). All arrays broadcast.

    On the standard day (0 K, 1013.25 hPa, N = 0) it returns the height itself (to rounding,
    about 1e-11 m). In the troposphere (both the height and the pressure altitude below 11 km)
    it uses the closed form of the module docstring, exact in floating point on that day."""
    z = np.asarray(height_m, float) - np.asarray(geoid_undulation_m, float)
    dt = np.asarray(temperature_deviation_k, float)
    qnh = np.asarray(qnh_hpa, float)
    q = (qnh / P0_HPA) ** (1.0 / EXPONENT)
    closed = (T0_K / LAPSE_K_PER_M) * (1.0 - q) + q * (T0_K / (T0_K + dt)) * z
    general = isa_pressure_altitude_m(pressure_hpa(z, dt, qnh))
    troposphere = (z <= TROPOPAUSE_M) & (closed <= TROPOPAUSE_M)
    return np.where(troposphere, closed, general)


def true_height_m(pressure_altitude, temperature_deviation_k=0.0, qnh_hpa=P0_HPA, geoid_undulation_m=0.0) -> np.ndarray:
    """The inverse of ``pressure_altitude_m``: the ellipsoidal height (m) at which an aircraft
    reports this pressure altitude (m) on the given day."""
    p = pressure_hpa(pressure_altitude)  # the ISA pressure at the pressure altitude
    dt = np.asarray(temperature_deviation_k, float)
    qnh = np.asarray(qnh_hpa, float)
    t0, t11 = T0_K + dt, T11_K + dt
    p11 = qnh * (t11 / t0) ** EXPONENT  # the day's pressure at the tropopause
    below = (t0 / LAPSE_K_PER_M) * (1.0 - (p / qnh) ** (1.0 / EXPONENT))
    above = TROPOPAUSE_M + (R_AIR * t11 / G0) * np.log(p11 / p)
    return np.where(p >= p11, below, above) + np.asarray(geoid_undulation_m, float)
