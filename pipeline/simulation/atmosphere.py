"""The simulator's day: temperature deviation, a QNH field and a geoid over the network.

The physics (ISA, pressure altitude and its inverse) is in ``pipeline.atmosphere``; this module
only says how the day varies over the network and in time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.atmosphere import P0_HPA, pressure_altitude_m


@dataclass(frozen=True)
class Weather:
    """A simulated day's atmosphere over the network, as seen by the aircraft's altimeters.

    ``temperature_deviation_k``: ISA+dT, the same everywhere. QNH (hPa) varies smoothly, linearly in
    the network frame and in time: ``qnh_hpa`` at the network centre at the scenario start, plus
    ``qnh_slope_east_hpa_per_100km`` and ``qnh_slope_north_hpa_per_100km`` per 100 km east and north,
    plus ``qnh_trend_hpa_per_hour`` per hour. ``geoid_undulation_m`` (N, height of the geoid above the
    ellipsoid) at the centre, with optional slopes in metres per 100 km.
    """

    temperature_deviation_k: float = 0.0
    qnh_hpa: float = P0_HPA
    qnh_slope_east_hpa_per_100km: float = 0.0
    qnh_slope_north_hpa_per_100km: float = 0.0
    qnh_trend_hpa_per_hour: float = 0.0
    geoid_undulation_m: float = 0.0
    geoid_slope_east_m_per_100km: float = 0.0
    geoid_slope_north_m_per_100km: float = 0.0

    def qnh_at(self, east_m, north_m, t_s) -> np.ndarray:
        """QNH (hPa) at network-frame points (m) and times (s since the scenario start)."""
        return (
            self.qnh_hpa
            + self.qnh_slope_east_hpa_per_100km * np.asarray(east_m, float) / 100e3
            + self.qnh_slope_north_hpa_per_100km * np.asarray(north_m, float) / 100e3
            + self.qnh_trend_hpa_per_hour * np.asarray(t_s, float) / 3600.0
        )

    def geoid_at(self, east_m, north_m) -> np.ndarray:
        """Geoid undulation N (m) at network-frame points (m)."""
        return (
            self.geoid_undulation_m
            + self.geoid_slope_east_m_per_100km * np.asarray(east_m, float) / 100e3
            + self.geoid_slope_north_m_per_100km * np.asarray(north_m, float) / 100e3
        )

    def pressure_altitude_m(self, height_m, east_m, north_m, t_s) -> np.ndarray:
        """The pressure altitude (m, before the transponder's 25 or 100 ft steps) reported by
        aircraft at ellipsoidal heights ``height_m``, network-frame positions and times (s since
        the scenario start)."""
        return pressure_altitude_m(
            height_m, self.temperature_deviation_k, self.qnh_at(east_m, north_m, t_s), self.geoid_at(east_m, north_m)
        )
