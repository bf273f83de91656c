"""Radar network simulator with known injected errors.

Flights (straight legs, coordinated turns, climbs and descents) are integrated at
1 s; each radar's beam rotates at its own period and makes a plot whenever it
sweeps over an aircraft (the plot time is that crossing). Measurements then get
the radar's systematic errors (contract sign: measured = true + bias) and noise.
The reported altitude is the true height, or, in a scenario with ``weather``, the
pressure altitude the transponder reports on that day (``atmosphere.py``).

Sensors (``RadarTruth.sensor``): an ``"ssr"`` radar sees transponders only (its plots carry
altitude and identity); a ``"psr"`` (primary-only) radar sees every aircraft and reports slant
range, azimuth, time and its own track numbers, nothing else; a ``"psr+ssr"`` radar (one turning
antenna) makes ``combined`` plots of transponder aircraft (the SSR measurement, with the SSR
biases) and, on a share ``psr_share`` of scans and for aircraft without a transponder, ``psr``
plots with its own PSR biases (``psr_*``) and the PSR tracker's track numbers. Each plot says
which sensor made it (``sensor``: ``psr``, ``ssr``, ``combined``).

Pure: returns data frames and dataclasses; `simulation_files.py` writes them.
"""

from __future__ import annotations

import dataclasses
import tempfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import polars as pl

from pipeline import geometry
from pipeline.simulation.adsb import AdsbTruth, adsb_reports
from pipeline.simulation.atmosphere import Weather
from pipeline.sites import Site


BIAS_TERMS = ("range", "gain", "azimuth", "time")  # the constants a step or a drift can move


@dataclass(frozen=True)
class BiasStep:
    """A step in one constant of one radar at an instant (a maintenance, a failed realignment):
    from ``at`` on, the constant ``term`` is ``size`` larger (range m, gain ppm, azimuth deg, time s)."""

    term: str
    at: datetime
    size: float

    def offset(self, time_s):
        """The step's contribution at absolute times ``time_s`` (s since the Unix epoch, true time)."""
        return np.where(np.asarray(time_s) >= self.at.timestamp(), self.size, 0.0)


@dataclass(frozen=True)
class BiasDrift:
    """A slow periodic drift of one constant (a daily thermal cycle): ``amplitude`` times
    sin(2 pi (t - peak + period / 4) / period), largest at ``peak_utc_hour`` every day."""

    term: str
    amplitude: float
    period_s: float = 86_400.0
    peak_utc_hour: float = 14.0

    def offset(self, time_s):
        """The drift at absolute times ``time_s`` (s since the Unix epoch, true time)."""
        phase = (np.asarray(time_s, dtype=float) - self.peak_utc_hour * 3600.0) / self.period_s
        return self.amplitude * np.cos(2 * np.pi * phase)


@dataclass(frozen=True)
class RadarTruth:
    """One simulated radar: its site, its sensor limits and its true systematic errors."""

    site: Site
    max_range_m: float = 250_000.0
    min_elevation_deg: float = -0.5
    max_elevation_deg: float = 40.0
    detection_probability: float = 0.95
    range_bias_m: float = 0.0
    range_gain_ppm: float = 0.0
    azimuth_bias_deg: float = 0.0
    time_bias_s: float = 0.0
    # position-dependent terms: azimuth error A sin(azimuth + phase) (encoder
    # eccentricity), and a range error growing with ground range: c (ground/max_range)^2
    azimuth_sine_deg: float = 0.0
    azimuth_sine_phase_deg: float = 0.0
    range_quadratic_m: float = 0.0
    # which sensors: "ssr" (transponders only), "psr" (primary only: every aircraft, no altitude
    # or identity), "psr+ssr" (both on one antenna; its PSR plots have the psr_* biases)
    sensor: str = "ssr"
    psr_range_bias_m: float = 0.0
    psr_range_gain_ppm: float = 0.0
    psr_azimuth_bias_deg: float = 0.0
    psr_share: float = 0.3  # psr+ssr: share of a transponder aircraft's detections that are PSR-only plots
    # constants that move in time: steps at given instants and slow periodic drifts (added to the above)
    steps: tuple[BiasStep, ...] = ()
    drifts: tuple[BiasDrift, ...] = ()

    def __post_init__(self):
        if self.sensor not in SENSORS:
            raise ValueError(f"radar {self.site.id}: sensor {self.sensor!r} is not one of {', '.join(SENSORS)}")

    def moving(self, term: str, time_s):
        """What the steps and drifts add to constant ``term`` at absolute true times ``time_s``
        (0.0, a scalar, when none moves it: the constant radar's arithmetic is unchanged)."""
        parts = [m.offset(time_s) for m in (*self.steps, *self.drifts) if m.term == term]
        return sum(parts[1:], parts[0]) if parts else 0.0

    def range_error_m(self, true_range_m, ground_range_m, psr=False, time_s=None):
        """The radar's true range error at a true range and ground range (``psr``: of its PSR plots;
        a primary-only radar's errors are its range_bias_m, range_gain_ppm, azimuth_bias_deg; and
        ``time_s``, true times, for the steps and drifts; None: the constants alone)."""
        gain, bias = self.range_gain_ppm, self.range_bias_m
        if self.sensor == "psr+ssr":
            psr = np.asarray(psr, bool)
            gain = np.where(psr, self.psr_range_gain_ppm, gain)
            bias = np.where(psr, self.psr_range_bias_m, bias)
        moved = (0.0, 0.0) if time_s is None else (self.moving("gain", time_s), self.moving("range", time_s))
        return (
            true_range_m * (gain + moved[0]) * 1e-6
            + (bias + moved[1])
            + self.range_quadratic_m * (ground_range_m / self.max_range_m) ** 2
        )

    def azimuth_error_deg(self, true_azimuth_deg, psr=False, time_s=None):
        """The radar's true azimuth error at a true azimuth (``psr``, ``time_s`` as ``range_error_m``)."""
        bias = self.azimuth_bias_deg
        if self.sensor == "psr+ssr":
            bias = np.where(np.asarray(psr, bool), self.psr_azimuth_bias_deg, bias)
        moved = 0.0 if time_s is None else self.moving("azimuth", time_s)
        return (bias + moved) + self.azimuth_sine_deg * np.sin(
            np.radians(true_azimuth_deg + self.azimuth_sine_phase_deg)
        )

    def time_error_s(self, true_time_s):
        """The radar's time-stamp bias at absolute true times (the constant plus steps and drifts)."""
        return self.time_bias_s + self.moving("time", true_time_s)


SENSORS = ("ssr", "psr", "psr+ssr")


@dataclass(frozen=True)
class Scenario:
    """A simulated network and its traffic: the radars with their true errors, the time span, the
    flights, their speeds, identities, headings and outliers, and the day's weather.

    ``weather=None`` (geometric reports): every aircraft reports its true ellipsoidal height (in
    25 or 100 ft steps), as a reference trajectory would. With a ``Weather`` it reports its
    pressure altitude on that day (temperature deviation, QNH field, geoid undulation), as real
    transponders do; the plots' ``true_height_offset_m`` is the true height minus the report."""
    name: str
    description: str
    radars: tuple[RadarTruth, ...]
    start: datetime = datetime(2026, 3, 1, 0, 0, tzinfo=timezone.utc)
    hours: float = 4.0
    n_flights: int = 430
    area_half_size_m: float = 180_000.0
    speed_mps: tuple[float, float] = (100.0, 300.0)
    mode_s_fraction: float = 0.85
    no_transponder_fraction: float = 0.0  # flights without a transponder: only primary radars see them
    outlier_fraction: float = 0.0
    one_way_headings_deg: tuple[float, ...] = field(default=())  # corridors; empty = any heading
    flight_s: tuple[int, int] = (1800, 5400)  # time each flight spends in the area, uniform
    weather: Weather | None = None  # None: reports are geometric (the true height)
    adsb: AdsbTruth | None = None  # the aircraft's ADS-B reports too (simulation/adsb.py); None: none


def _site(i, rid, lat, lon, alt, rot, sr, sa):
    return Site(rid, lat, lon, alt, rot, sr, sa, sac=25, sic=i + 1)


_SITES = (
    _site(0, "KOLT", 56.920868, 59.322184, 310.0, 6.0, 40.0, 0.05),
    _site(1, "BERZ", 57.750000, 60.900000, 250.0, 4.8, 55.0, 0.07),
    _site(2, "SYSE", 56.100000, 61.300000, 280.0, 10.0, 35.0, 0.04),
    _site(3, "MIAS", 55.100000, 60.100000, 330.0, 5.0, 60.0, 0.06),
)

_CONSTANT = (
    RadarTruth(_SITES[0], range_bias_m=120.0, azimuth_bias_deg=0.15),
    RadarTruth(_SITES[1], range_bias_m=-60.0, azimuth_bias_deg=-0.08),
    RadarTruth(_SITES[2], range_bias_m=40.0, azimuth_bias_deg=0.2),
)


def _network_sites() -> tuple[Site, ...]:
    """Eight radars 200 km apart on a 3 x 3 grid (the centre left out) around 57 N, 60.5 E."""
    names = ("NEVA", "URAL", "TURA", "ISET", "PYSH", "SOSV", "TAVD", "CHUS")
    out, k = [], 0
    for dn in (-200e3, 0.0, 200e3):
        for de in (-200e3, 0.0, 200e3):
            if dn == 0.0 and de == 0.0:
                continue
            lat = 57.0 + dn / 111_200.0
            lon = 60.5 + de / (111_200.0 * np.cos(np.radians(lat)))
            out.append(_site(10 + k, names[k], round(float(lat), 6), round(float(lon), 6), 200.0 + 20 * k, (4.0, 6.0, 8.0, 10.0)[k % 4],
                             (35.0, 45.0, 55.0, 60.0)[k % 4], (0.04, 0.05, 0.06, 0.07)[k % 4]))
            k += 1
    return tuple(out)


_NETWORK = tuple(
    RadarTruth(site, range_bias_m=rb, azimuth_bias_deg=ab)
    for site, rb, ab in zip(_network_sites(), (120.0, -60.0, 40.0, -90.0, 75.0, 0.0, -30.0, 55.0),
                            (0.15, -0.08, 0.2, 0.1, -0.12, 0.05, 0.0, -0.18))
)


# the days the realistic scenarios fly in: temperature deviation, QNH field, geoid (the geoid figures
# are illustrative, of the size found over the Urals, not a geoid model's values)
_DEMO_WEATHER = Weather(temperature_deviation_k=6.0, qnh_hpa=1018.0, qnh_slope_east_hpa_per_100km=1.5,
                        qnh_slope_north_hpa_per_100km=-1.0, qnh_trend_hpa_per_hour=-0.4, geoid_undulation_m=-6.0)
_NETWORK_WEATHER = Weather(temperature_deviation_k=4.0, qnh_hpa=1009.0, qnh_slope_east_hpa_per_100km=1.2,
                           qnh_slope_north_hpa_per_100km=0.8, qnh_trend_hpa_per_hour=0.35, geoid_undulation_m=-6.0,
                           geoid_slope_east_m_per_100km=1.0, geoid_slope_north_m_per_100km=-0.5)
# issue 15's warm day: ISA+10, QNH from about 1010 to 1034 hPa across the network (24 hPa over the
# 360 km area, rising 0.5 hPa an hour): reports 100-450 m below the true heights
_PRESSURE_WEATHER = Weather(temperature_deviation_k=10.0, qnh_hpa=1022.0, qnh_slope_east_hpa_per_100km=6.0,
                            qnh_slope_north_hpa_per_100km=2.0, qnh_trend_hpa_per_hour=0.5, geoid_undulation_m=-6.0)


def _with(radars, **per_radar_lists):
    out = []
    for i, radar in enumerate(radars):
        out.append(dataclasses.replace(radar, **{k: v[i] for k, v in per_radar_lists.items()}))
    return tuple(out)


# the position-dependent errors of `position` (and its variants of traffic)
_POSITION = _with(_CONSTANT, azimuth_sine_deg=[0.2, 0.15, 0.25], azimuth_sine_phase_deg=[30.0, 200.0, 110.0],
                  range_quadratic_m=[250.0, -200.0, 300.0])


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("constant", "3 radars, 4 hours, constant range and azimuth biases (~250k plots)", _CONSTANT),
        Scenario(
            "gain",
            "as 'constant', plus range gains of -250..+400 ppm",
            _with(_CONSTANT, range_gain_ppm=[400.0, -250.0, 150.0]),
        ),
        Scenario(
            "time",
            "as 'constant', plus time-stamp biases of +1.5 s and -2 s, aircraft at 170-250 m/s",
            _with(_CONSTANT, time_bias_s=[1.5, -2.0, 0.0]),
            speed_mps=(170.0, 250.0),
        ),
        Scenario(
            "outliers",
            "as 'constant', with 1% gross outlier plots",
            _CONSTANT,
            outlier_fraction=0.01,
        ),
        Scenario(
            "time-oneway",
            "as 'time', with one-way traffic: eastbound and northbound corridors, no turns",
            _with(_CONSTANT, time_bias_s=[1.5, -2.0, 0.0]),
            speed_mps=(170.0, 250.0),
            one_way_headings_deg=(90.0, 0.0),
        ),
        Scenario(
            "position",
            "3 radars, 4 hours: azimuth sinusoids of 0.15-0.25 deg and range errors growing with range",
            _POSITION,
        ),
        # other field shapes and traffic for the position-dependent fields (held out: issue 16)
        Scenario(
            "position-b",
            "as 'position', other shapes: azimuth sinusoids of other amplitudes and phases (0.1-0.3 deg), "
            "range gains of -400..+500 ppm in place of the quadratic range errors",
            _with(
                _CONSTANT,
                azimuth_sine_deg=[0.3, 0.1, 0.2],
                azimuth_sine_phase_deg=[250.0, 20.0, 300.0],
                range_gain_ppm=[500.0, -400.0, 250.0],
            ),
        ),
        Scenario(
            "position-corridors",
            "as 'position', one-way traffic: eastbound and northbound corridors, no turns",
            _POSITION,
            one_way_headings_deg=(90.0, 0.0),
        ),
        Scenario(
            "position-sparse",
            "as 'position', a third of the traffic (145 flights): thin support",
            _POSITION,
            n_flights=145,
        ),
        Scenario(
            "demo",
            "4 radars, 2 hours, constant biases: the demo's network",
            (*_CONSTANT, RadarTruth(_SITES[3], range_bias_m=-90.0, azimuth_bias_deg=0.1)),
            hours=2.0,
            n_flights=130,
            weather=_DEMO_WEATHER,
        ),
        Scenario("tiny", "3 radars, 1 hour, constant biases: for tests (~35k plots)", _CONSTANT, hours=1.0, n_flights=90),
        Scenario(
            "network",
            "a network-day: 8 radars over 600 km x 600 km, 24 hours, 2,500 flights of 1-3 h, constant biases (~4.5M plots)",
            _NETWORK, hours=24.0, n_flights=2500, area_half_size_m=300_000.0, flight_s=(3600, 10800),
            weather=_NETWORK_WEATHER,
        ),
        Scenario(
            "pressure",
            "as 'constant', aircraft reporting pressure altitude on a warm day (ISA+10, QNH 1010-1034 hPa "
            "across the network): reports 100-450 m below the true heights",
            _CONSTANT, weather=_PRESSURE_WEATHER,
        ),
        Scenario(
            "primary",
            "as 'constant', KOLT a primary-only radar (no altitude, no identity; 120 m, 0.15 deg), "
            "3% of the flights without a transponder",
            _with(_CONSTANT, sensor=["psr", "ssr", "ssr"]), no_transponder_fraction=0.03,
        ),
        Scenario(
            "primary-large",
            "as 'primary', the primary radar's biases 1 km and 1 deg",
            _with(_CONSTANT, sensor=["psr", "ssr", "ssr"], range_bias_m=[1000.0, -60.0, 40.0],
                  azimuth_bias_deg=[1.0, -0.08, 0.2]), no_transponder_fraction=0.03,
        ),
        Scenario(
            "primary-tiny",
            "as 'primary', 1 hour: for tests",
            _with(_CONSTANT, sensor=["psr", "ssr", "ssr"]), hours=1.0, n_flights=90, no_transponder_fraction=0.03,
        ),
        Scenario(
            "psr-ssr",
            "as 'constant', BERZ a PSR+SSR radar whose PSR biases differ from its SSR ones "
            "(-25 m and -0.05 deg against -60 m and -0.08 deg), 3% of the flights without a transponder",
            _with(_CONSTANT, sensor=["ssr", "psr+ssr", "ssr"], psr_range_bias_m=[0.0, -25.0, 0.0],
                  psr_azimuth_bias_deg=[0.0, -0.05, 0.0]), no_transponder_fraction=0.03,
        ),
        Scenario(
            "pressure-tiny",
            "as 'pressure', 1 hour: for tests",
            _CONSTANT, hours=1.0, n_flights=90, weather=_PRESSURE_WEATHER,
        ),
    )
}


@dataclass(frozen=True)
class Simulation:
    """A simulation's result: plots (contract columns plus the truth, true_*), the flights' 1 s
    trajectories (``traffic``, regenerated on demand), the network frame."""
    scenario: Scenario
    seed: int
    plots: pl.DataFrame  # contract raw-log columns + truth columns (true_*)
    traffic: "Traffic"
    frame: geometry.Frame
    adsb: pl.DataFrame | None = None  # ADS-B reports with their truth (simulation/adsb.py), when the scenario has them


def reported_altitude_m(scenario: Scenario, height_m, east_m, north_m, t_s) -> np.ndarray:
    """The altitude (m, before the 25 or 100 ft steps) that aircraft at ellipsoidal heights
    ``height_m``, network-frame positions (m) and times (s since the scenario start) report:
    the height itself (the same array) without weather, else the pressure altitude."""
    if scenario.weather is None:
        return height_m
    return scenario.weather.pressure_altitude_m(height_m, east_m, north_m, t_s)


def _fly(rng: np.random.Generator, scenario: Scenario, duration_s: int) -> dict[str, np.ndarray]:
    """One flight at 1 s steps in the network frame: legs, coordinated turns, climbs."""
    half = scenario.area_half_size_m
    e0, n0 = rng.uniform(-half, half, 2)
    if scenario.one_way_headings_deg:
        heading0 = np.radians(rng.choice(scenario.one_way_headings_deg) + rng.normal(0, 5))
    else:
        heading0 = rng.uniform(0, 2 * np.pi)
    speed = rng.uniform(*scenario.speed_mps)
    turn_rate = np.zeros(duration_s)
    climb = np.zeros(duration_s)
    t, turning = 0, False
    while t < duration_s:  # manoeuvres: straight legs and coordinated turns, climbs on some
        if not turning and rng.random() < 0.5 and not scenario.one_way_headings_deg:
            # coordinated turn: 1-3 deg/s, at most a 30 degree bank (acceleration g tan 30)
            rate = rng.choice([-1, 1]) * min(np.radians(rng.uniform(1.0, 3.0)), 9.80665 * np.tan(np.radians(30)) / speed)
            length = int(rng.uniform(np.radians(30), np.radians(120)) / abs(rate))
            turn_rate[t : t + length] = rate
            turning = True
        else:
            length = int(rng.uniform(240, 900))
            turning = False
        climb[t : t + length] = rng.choice([0.0, 0.0, rng.uniform(5, 15), -rng.uniform(5, 15)])
        t += max(length, 1)
    heading = heading0 + np.cumsum(turn_rate)
    mid = heading - 0.5 * turn_rate
    east = e0 + np.cumsum(speed * np.sin(mid))
    north = n0 + np.cumsum(speed * np.cos(mid))
    height = np.clip(rng.uniform(3_000.0, 12_000.0) + np.cumsum(climb), 1_000.0, 13_000.0)
    return {
        "east_m": east,
        "north_m": north,
        "height_m": height,
        "v_east_mps": speed * np.sin(heading),
        "v_north_mps": speed * np.cos(heading),
        "v_up_mps": np.gradient(height),
    }


def _hermite(p0, v0, p1, v1, tau):
    """Cubic Hermite interpolation between 1 s samples (tau in [0, 1])."""
    h00 = 2 * tau**3 - 3 * tau**2 + 1
    h10 = tau**3 - 2 * tau**2 + tau
    h01 = -2 * tau**3 + 3 * tau**2
    h11 = tau**3 - tau**2
    return h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1


def simulate(scenario: Scenario, seed: int = 1) -> Simulation:
    """Fly the scenario's traffic and let every radar measure it: plots with their truth, trajectories."""
    rng = np.random.default_rng(seed)
    frame = geometry.network_frame([r.site.lat_deg for r in scenario.radars], [r.site.lon_deg for r in scenario.radars])
    traffic = Traffic.fly(rng, scenario)
    mode_s = rng.random(scenario.n_flights) < scenario.mode_s_fraction
    addresses = np.array([f"{a:06X}" for a in rng.choice(2**24, scenario.n_flights, replace=False)])
    mode3a = np.array([f"{c:04o}" for c in rng.integers(0, 4096, scenario.n_flights)])
    # drawn only when asked for, so that the scenarios without it keep their random stream
    transponder = (rng.random(scenario.n_flights) >= scenario.no_transponder_fraction
                   if scenario.no_transponder_fraction > 0 else np.ones(scenario.n_flights, bool))
    identity = (mode_s, addresses, mode3a, transponder)
    with tempfile.TemporaryDirectory(prefix="radar-bias-sim-") as folder:
        ecef = _ChunkEcef(frame, None if traffic.held else Path(folder))
        tables = [_radar_plots(rng, scenario, radar, traffic, ecef, identity) for radar in scenario.radars]
    plots = _in_time_order(tables)
    adsb = None
    if scenario.adsb is not None:  # its own generator: the radar plots are those of the scenario without ADS-B
        def pressure(height_m, east_m, north_m, t_s):
            return reported_altitude_m(scenario, height_m, east_m, north_m, t_s)

        adsb = adsb_reports(np.random.default_rng([seed, 21]), scenario.adsb, frame, traffic.samples(), addresses,
                            mode_s, scenario.start.timestamp(), pressure, _hermite)
    return Simulation(scenario, seed, plots, traffic, frame, adsb)


def _in_time_order(tables: list[pl.DataFrame]) -> pl.DataFrame:
    """The radars' plot tables as one, in time order: the rows of ``pl.concat(tables).sort("time_s")``
    (the same order, ties included: a sort by one column is its arg_sort then a gather), gathered a
    column at a time and each source column freed once gathered, so that a network-day's plots
    (some 500 MB) are held about once rather than twice. Empties ``tables``."""
    whole = pl.concat(tables)  # not rechunked: the tables' own buffers
    tables.clear()
    order = whole["time_s"].arg_sort()
    columns = whole.get_columns()
    del whole
    gathered = []
    while columns:
        gathered.append(columns.pop(0).gather(order))
    return pl.DataFrame(gathered)


@dataclass(frozen=True)
class Traffic:
    """All flights at 1 s steps (``_fly``'s columns plus t_s and flight), generated in chunks of
    whole flights. A network-day is some 18M samples (1.3 GB), so each flight keeps only the
    state of the random generator it was flown from and is flown again when a chunk is asked
    for; scenarios of at most ``HELD_SAMPLES`` samples keep their one chunk."""

    scenario: Scenario
    flights: tuple  # per flight kept: (flight number, start s, duration s, random state)
    n_samples: int
    bounds: tuple[float, float, float, float]  # min/max east, min/max north (m) of every sample
    held: tuple = ()  # the chunks, when the traffic is small enough to hold

    HELD_SAMPLES = 4_000_000
    CHUNK_SAMPLES = 500_000

    @classmethod
    def fly(cls, rng: np.random.Generator, scenario: Scenario) -> "Traffic":
        """Start times over the horizon, each flight inside it for at least a minute; ``rng``
        advances exactly as flying them all at once would."""
        horizon_s = scenario.hours * 3600.0
        flights, n, lo, hi = [], 0, np.full(2, np.inf), np.full(2, -np.inf)
        for k in range(scenario.n_flights):
            start = rng.uniform(-1800.0, horizon_s - 600.0)
            duration = int(rng.uniform(*scenario.flight_s))
            keep = cls._inside(start, duration, horizon_s)
            if keep.sum() < 60:
                continue
            state = rng.bit_generator.state
            path = _fly(rng, scenario, duration)
            east, north = path["east_m"][keep], path["north_m"][keep]
            lo = np.minimum(lo, [east.min(), north.min()])
            hi = np.maximum(hi, [east.max(), north.max()])
            flights.append((k, start, duration, state))
            n += int(keep.sum())
        traffic = cls(scenario, tuple(flights), n, (lo[0], hi[0], lo[1], hi[1]))
        if n <= cls.HELD_SAMPLES:
            traffic = dataclasses.replace(traffic, held=tuple(traffic._flown(n)))
        return traffic

    @staticmethod
    def _inside(start: float, duration: int, horizon_s: float) -> np.ndarray:
        t = start + np.arange(duration, dtype=float)
        return (t >= 0) & (t <= horizon_s)

    def _flown(self, chunk_samples: int | None = None):
        chunk_samples = chunk_samples or self.CHUNK_SAMPLES
        horizon_s = self.scenario.hours * 3600.0
        rng = np.random.default_rng()
        chunk, size = [], 0
        for k, start, duration, state in self.flights:
            rng.bit_generator.state = state
            t = start + np.arange(duration, dtype=float)
            keep = self._inside(start, duration, horizon_s)
            path = {key: v[keep] for key, v in _fly(rng, self.scenario, duration).items()}
            path["t_s"] = t[keep]
            path["flight"] = np.full(keep.sum(), k)
            chunk.append(path)
            size += keep.sum()
            if size >= chunk_samples:
                yield {key: np.concatenate([f[key] for f in chunk]) for key in chunk[0]}
                chunk, size = [], 0
        if chunk:
            yield {key: np.concatenate([f[key] for f in chunk]) for key in chunk[0]}

    def chunks(self):
        """The samples in chunks of whole flights, in flight order (dicts of equal-length arrays)."""
        return iter(self.held) if self.held else self._flown()

    def samples(self) -> dict[str, np.ndarray]:
        """Every sample at once (for the small scenarios that need them whole, e.g. ADS-B)."""
        parts = list(self.chunks())
        return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}

    def table(self, chunk: dict[str, np.ndarray]) -> pl.DataFrame:
        """A chunk as the trajectories table: flight, time_s (UTC epoch s), position and velocity."""
        return pl.DataFrame({
            "flight": chunk["flight"].astype(np.int64),
            "time_s": self.scenario.start.timestamp() + chunk["t_s"],
            **{key: chunk[key] for key in ("east_m", "north_m", "height_m", "v_east_mps", "v_north_mps")},
        })


class _ChunkEcef:
    """Each traffic chunk's samples in ECEF, solved once for every radar (the iterative solve is
    most of a simulation's time): held in memory with the traffic, else in files under ``folder``
    (read back a chunk at a time, so that a network-day's 430 MB of them are never held)."""

    def __init__(self, frame: geometry.Frame, folder: Path | None):
        self.frame, self.folder, self.held = frame, folder, {}

    def __call__(self, i: int, traj: dict[str, np.ndarray]) -> np.ndarray:
        if i in self.held:
            return self.held[i]
        path = self.folder / f"chunk{i}.npy" if self.folder else None
        if path is not None and path.exists():
            return np.load(path)
        ecef = geometry.horizontal_to_ecef(self.frame, traj["east_m"], traj["north_m"], traj["height_m"])
        if path is None:
            self.held[i] = ecef
        else:
            np.save(path, ecef)
        return ecef


def _beam_crossings(rng: np.random.Generator, site, traffic: Traffic, ecef_of: _ChunkEcef):
    """Where the radar's beam sweeps over each flight: the flight, the true time (s since the
    start) and the true position then (east_m, north_m, height_m), from the 1 s samples around
    each crossing."""
    phase0 = rng.uniform(0, 360)
    radar_frame = geometry.Frame(site.lat_deg, site.lon_deg, site.alt_m)
    parts = []
    for i, traj in enumerate(traffic.chunks()):
        enu = radar_frame.to_enu(ecef_of(i, traj))
        az = np.degrees(np.arctan2(enu[:, 0], enu[:, 1]))
        del enu
        # unwrapped over the whole chunk: within a flight the same as per flight, up to a
        # multiple of 360 deg that shifts no beam crossing (crossings never span two flights)
        az_unwrapped = np.degrees(np.unwrap(np.radians(az)))
        beam = phase0 + 360.0 * traj["t_s"] / site.rotation_s
        k = (beam - az_unwrapped) / 360.0
        same_flight = traj["flight"][1:] == traj["flight"][:-1]
        crossing = same_flight & (np.floor(k[1:]) != np.floor(k[:-1]))
        i0 = np.nonzero(crossing)[0]
        frac = (np.ceil(k[i0]) - k[i0]) / (k[i0 + 1] - k[i0])
        part = {"flight": traj["flight"][i0], "t_s": traj["t_s"][i0] + frac}
        for key, vkey in (("east_m", "v_east_mps"), ("north_m", "v_north_mps"), ("height_m", "v_up_mps")):
            part[key] = _hermite(traj[key][i0], traj[vkey][i0], traj[key][i0 + 1], traj[vkey][i0 + 1], frac)
        parts.append(part)
    return {key: np.concatenate([p.pop(key) for p in parts]) for key in list(parts[0])}  # each key's parts freed once joined


def _radar_plots(rng: np.random.Generator, scenario: Scenario, radar: RadarTruth, traffic: Traffic,
                 ecef_of: _ChunkEcef, identity: tuple) -> pl.DataFrame:
    """One radar's plots of the traffic: detections within its coverage, measured with its biases
    and noise (and the scenario's outliers), with the contract's columns and the truth."""
    site = radar.site
    pos = _beam_crossings(rng, site, traffic, ecef_of)
    # every crossing solved to ECEF at once (the solve stops when all have converged, so which
    # points are solved together sets the last bits), then seen from the radar
    ecef = geometry.horizontal_to_ecef(ecef_of.frame, pos["east_m"], pos["north_m"], pos["height_m"])
    local = site.frame.to_enu(ecef)
    del ecef  # a network-day radar crosses some 4M samples: its arrays are freed as soon as used
    true_range, true_az = geometry.enu_to_range_azimuth(local)
    ground = np.hypot(local[:, 0], local[:, 1])
    elevation = np.degrees(np.arcsin(local[:, 2] / true_range))
    del local
    mode_s, addresses, mode3a, transponder = identity
    seen = (
        (true_range <= radar.max_range_m)
        & (elevation >= radar.min_elevation_deg)
        & (elevation <= radar.max_elevation_deg)
        & (rng.random(true_range.size) < radar.detection_probability)
    )
    if radar.sensor == "ssr":  # a secondary radar sees transponders only
        seen &= transponder[pos["flight"]]
    n = int(seen.sum())
    true_range, true_az, ground = true_range[seen], true_az[seen], ground[seen]
    del elevation
    pos = {key: v[seen] for key, v in pos.items()}  # the plots' crossings alone
    t_true, flight, height = pos["t_s"], pos["flight"], pos["height_m"]
    sensor = _plot_sensors(rng, radar, transponder[flight])
    psr = sensor == "psr"
    report = reported_altitude_m(scenario, height, pos["east_m"], pos["north_m"], t_true)
    epoch = scenario.start.timestamp()
    moves = bool(radar.steps or radar.drifts)
    t_abs = epoch + t_true if moves else None
    meas_range = true_range + radar.range_error_m(true_range, ground, psr, t_abs) + rng.normal(0, site.sigma_range_m, n)
    meas_az = true_az + radar.azimuth_error_deg(true_az, psr, t_abs) + rng.normal(0, site.sigma_azimuth_deg, n)
    outlier = rng.random(n) < scenario.outlier_fraction
    n_out = int(outlier.sum())
    meas_range[outlier] += rng.choice([-1, 1], n_out) * rng.uniform(500, 3000, n_out)
    meas_az[outlier] += rng.choice([-1, 1], n_out) * rng.uniform(0.5, 2.0, n_out)
    meas_range = np.maximum(meas_range, 1.0)
    fmode_s = mode_s[flight] & ~psr
    step_ft = np.where(fmode_s, 25.0, 100.0)
    altitude_ft = np.where(psr, np.nan, np.round(report / geometry.FT_TO_M / step_ft) * step_ft)
    # a PSR plot's track is the PSR tracker's own: another number than the aircraft's SSR track
    track_number = (flight * 7 + sum(map(ord, site.id)) + np.where(psr, 2048, 0)) % 4096 + 1
    return pl.DataFrame(
        {
            "radar": np.full(n, site.id),
            "time_s": epoch + t_true + (radar.time_error_s(epoch + t_true) if moves else radar.time_bias_s),
            "range_m": meas_range,
            "azimuth_deg": geometry.wrap_azimuth_deg(meas_az),
            "altitude_ft": pl.Series(altitude_ft, nan_to_null=True),
            "address": pl.Series(addresses[flight], dtype=pl.Utf8).set(pl.Series(~fmode_s), None),
            "mode3a": pl.Series(mode3a[flight], dtype=pl.Utf8).set(pl.Series(psr), None),
            "track_number": track_number.astype(np.int64),
            "sensor": sensor,
            "flight": flight.astype(np.int64),
            "true_time_s": epoch + t_true,
            "true_range_m": true_range,
            "true_azimuth_deg": geometry.wrap_azimuth_deg(true_az),
            "true_height_m": height,
            "true_height_offset_m": height - report,  # true height minus the pressure altitude
            "outlier": outlier,
        }
    )


def _plot_sensors(rng: np.random.Generator, radar: RadarTruth, transponder: np.ndarray) -> np.ndarray:
    """Which sensor made each of a radar's plots (``psr``, ``ssr``, ``combined``), given whether each
    plot's aircraft carries a transponder."""
    n = transponder.size
    if radar.sensor == "ssr":
        return np.full(n, "ssr")
    if radar.sensor == "psr":
        return np.full(n, "psr")
    psr_only = ~transponder | (rng.random(n) < radar.psr_share)
    return np.where(psr_only, "psr", "combined")


def with_movements(scenario: Scenario, steps: dict[str, list[BiasStep]] | None = None,
                   drifts: dict[str, list[BiasDrift]] | None = None) -> Scenario:
    """The scenario with steps and drifts added to its radars' constants, by radar id
    (``"*"``: every radar). An unknown radar or term is an error that names the choices."""
    ids = [r.site.id for r in scenario.radars]
    added: dict[str, dict[str, list]] = {rid: {"steps": [], "drifts": []} for rid in ids}
    for kind, given in (("steps", steps or {}), ("drifts", drifts or {})):
        for rid, items in given.items():
            if rid != "*" and rid not in added:
                raise KeyError(f"no radar {rid!r} in scenario {scenario.name}: choose one of {', '.join(ids)}")
            for item in items:
                if item.term not in BIAS_TERMS:
                    raise KeyError(f"unknown term {item.term!r}: choose one of {', '.join(BIAS_TERMS)}")
            for target in (ids if rid == "*" else [rid]):
                added[target][kind] += list(items)
    radars = tuple(
        dataclasses.replace(r, steps=r.steps + tuple(added[r.site.id]["steps"]),
                            drifts=r.drifts + tuple(added[r.site.id]["drifts"]))
        for r in scenario.radars
    )
    return dataclasses.replace(scenario, radars=radars)


def parse_step(text: str) -> tuple[str, BiasStep]:
    """``RADAR,TERM,WHEN,SIZE`` (WHEN in ISO 8601, UTC unless it says otherwise) as (radar, step)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 4:
        raise KeyError(f"--step {text!r}: give RADAR,TERM,WHEN,SIZE (e.g. KOLT,azimuth,2026-03-06T10:30:00,0.08)")
    try:
        at = datetime.fromisoformat(parts[2].replace("Z", "+00:00"))
        size = float(parts[3])
    except ValueError as exc:
        raise KeyError(f"--step {text!r}: {exc}") from None
    at = at if at.tzinfo else at.replace(tzinfo=timezone.utc)
    return parts[0], BiasStep(parts[1], at, size)


def parse_drift(text: str) -> tuple[str, BiasDrift]:
    """``RADAR,TERM,AMPLITUDE[,PEAK_HOUR]`` (RADAR ``*``: every radar) as (radar, drift)."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) not in (3, 4):
        raise KeyError(f"--drift {text!r}: give RADAR,TERM,AMPLITUDE[,PEAK_HOUR] (e.g. *,azimuth,0.02)")
    try:
        numbers = [float(x) for x in parts[2:]]
    except ValueError as exc:
        raise KeyError(f"--drift {text!r}: {exc}") from None
    drift = BiasDrift(parts[1], numbers[0]) if len(numbers) == 1 else BiasDrift(parts[1], numbers[0], peak_utc_hour=numbers[1])
    return parts[0], drift


def scenario_by_name(name: str, hours: float | None = None, flights: int | None = None, adsb: bool = False) -> Scenario:
    """A named scenario, with its duration or number of flights overridden, and (``adsb``) the
    aircraft's ADS-B reports (``AdsbTruth()``'s defaults) if it has none."""
    if name not in SCENARIOS:
        raise KeyError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    scenario = SCENARIOS[name]
    if hours is not None:
        scenario = dataclasses.replace(scenario, hours=hours)
    if flights is not None:
        scenario = dataclasses.replace(scenario, n_flights=flights)
    if adsb and scenario.adsb is None:
        scenario = dataclasses.replace(scenario, adsb=AdsbTruth())
    return scenario


def true_shifts(radars: dict[str, RadarTruth], frame: geometry.Frame, radar_ids, east_m, north_m, height_m) -> np.ndarray:
    """The true horizontal shift (measured minus true position, east and north) of each radar at
    the given network-frame points and heights: the contract's bias field of the simulation."""
    from pipeline.estimators.measurement import NetworkGeometry, local_view

    sites = [r.site for r in radars.values()]
    geom = NetworkGeometry.from_sites(sites, frame)
    idx = geom.index(list(radar_ids))
    ecef = geometry.horizontal_to_ecef(frame, east_m, north_m, height_m)
    view = local_view(geom, frame, idx, east_m, north_m, height_m)
    rho, az, d_rho, d_az = view.range_m, view.azimuth_deg, view.d_range, view.d_azimuth
    out = np.empty((idx.size, 2))
    for k, radar_id in enumerate(radar_ids):
        truth = radars[radar_id]
        site = truth.site.frame
        local = site.to_enu(ecef[k])
        ground = float(np.hypot(local[0], local[1]))
        d = np.array([truth.range_error_m(rho[k], ground), truth.azimuth_error_deg(az[k] % 360.0)])
        out[k] = np.linalg.solve(np.stack([d_rho[k], d_az[k]]), d)
    return out
