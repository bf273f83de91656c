"""Simulated ADS-B: the same traffic's CAT021 reports, as a ground station forwards them.

Each equipped aircraft (a Mode S one, with probability ``equipped_fraction``) reports every
``interval_s`` (at its own phase) while it is in the area:

- **position**: WGS-84, the true position ``latency`` seconds before the time stamped (the time
  of applicability, I021/071): an uncompensated latency, drawn once per aircraft from
  N(``latency_s``, ``latency_sd_s``), clipped at 0. Plus GNSS noise at the aircraft's NACp:
  NACp is a bound on the 95 % horizontal error (EPU: 10 m for NACp 10, 30 m for 9, 0.05 NM for 8,
  0.1 NM for 7, 0.3 NM for 6, 0.5 NM for 5, ...); the noise is a circular Gaussian with that 95 %
  radius (sd per axis = EPU / 2.448, the bound met exactly), correlated in time as GNSS errors
  are (first-order Gauss-Markov, ``correlation_s``);
- **geometric height** (I021/140): the true ellipsoidal height at the same instant, plus
  Gauss-Markov noise of sd ``sigma_geometric_height_m``, in the item's 6.25 ft steps;
- **flight level** (I021/145): the pressure altitude the transponder reports (the radar plots'
  own, ``Weather.pressure_altitude_m``; the true height without weather), in 1/4 FL steps;
- **quality**: NACp ``nacp``, NIC ``nic``, SIL ``sil``; a fraction ``degraded_fraction`` of
  aircraft reports ``degraded_nacp`` / ``degraded_nic`` with the larger noise that goes with it
  (an old GNSS receiver), which the ADS-B check's quality filter must leave out.

Pure: arrays in, a frame out (``files.py`` writes it as CAT021 blocks). Its random numbers come
from their own generator, so a scenario with ADS-B has the same radar plots as without.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline import geometry

NM_M = 1852.0
# NACp -> estimated position uncertainty (95 % horizontal bound), metres (DO-260B / ED-102A)
EPU_M = {11: 3.0, 10: 10.0, 9: 30.0, 8: 0.05 * NM_M, 7: 0.1 * NM_M, 6: 0.3 * NM_M, 5: 0.5 * NM_M, 4: 1.0 * NM_M,
         3: 2.0 * NM_M, 2: 4.0 * NM_M, 1: 10.0 * NM_M}
R95_PER_SIGMA = 2.4477  # radius holding 95 % of a circular 2-D Gaussian, in sds per axis


@dataclass(frozen=True)
class AdsbTruth:
    """How the simulated aircraft broadcast ADS-B, and the ground station that forwards it."""

    sac: int = 25
    sic: int = 100
    interval_s: float = 1.0
    equipped_fraction: float = 0.9
    nacp: int = 9
    nic: int = 8
    sil: int = 3
    degraded_fraction: float = 0.05
    degraded_nacp: int = 6
    degraded_nic: int = 5
    latency_s: float = 0.1
    latency_sd_s: float = 0.05
    sigma_geometric_height_m: float = 10.0
    correlation_s: float = 60.0


def horizontal_sd_m(nacp) -> np.ndarray:
    """The noise sd per horizontal axis (m) of a position whose 95 % error bound is its NACp's EPU."""
    return np.array([EPU_M[int(k)] for k in np.atleast_1d(nacp)]) / R95_PER_SIGMA


def gauss_markov(rng: np.random.Generator, group: np.ndarray, sd, step_s: float, correlation_s: float) -> np.ndarray:
    """First-order Gauss-Markov noise at samples ``step_s`` apart within each run of equal ``group``
    values: stationary sd ``sd`` (scalar or per sample), autocorrelation exp(-dt / correlation_s),
    independent from group to group (each starts from the stationary distribution)."""
    from scipy.signal import lfilter

    n = group.size
    white = rng.standard_normal(n)
    rho = float(np.exp(-step_s / correlation_s))
    gain = np.sqrt(1.0 - rho**2)
    out = np.empty(n)
    bounds = np.flatnonzero(np.r_[True, group[1:] != group[:-1], True])
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        w = white[lo:hi]
        out[lo:hi], _ = lfilter([gain], [1.0, -rho], w, zi=[(1.0 - gain) * w[0]])
    return out * np.broadcast_to(np.asarray(sd, float), (n,))


def adsb_reports(rng: np.random.Generator, settings: AdsbTruth, frame: geometry.Frame, traj: dict, addresses: np.ndarray,
                 mode_s: np.ndarray, epoch_s: float, pressure_altitude, hermite) -> pl.DataFrame:
    """The ADS-B reports of the traffic ``traj`` (1 s samples, ``simulate._traffic``'s columns).

    ``addresses`` and ``mode_s`` per flight; ``pressure_altitude(height_m, east_m, north_m, t_s)``
    the altitude aircraft report; ``hermite`` the simulator's interpolation between 1 s samples.
    Returns one row per report, sorted by time: time_s (time of applicability, Unix s), address,
    lat_deg, lon_deg, geometric_height_ft, flight_level, nacp, nic, sil, ground, and the truth
    (flight; true_time_s, the instant of the position; true_east_m, true_north_m in the network frame;
    true_height_m; true_height_offset_m: true height minus pressure altitude, before the steps)."""
    flights = np.unique(traj["flight"])
    equipped = mode_s[flights] & (rng.random(flights.size) < settings.equipped_fraction)
    degraded = rng.random(flights.size) < settings.degraded_fraction
    latency = np.maximum(rng.normal(settings.latency_s, settings.latency_sd_s, flights.size), 0.0)
    phase = rng.uniform(0.0, settings.interval_s, flights.size)
    pieces = []
    starts = np.searchsorted(traj["flight"], flights, side="left")
    ends = np.searchsorted(traj["flight"], flights, side="right")
    for k, flight in enumerate(flights):
        if not equipped[k]:
            continue
        lo, hi = starts[k], ends[k]
        t0, t1 = traj["t_s"][lo], traj["t_s"][hi - 1]
        t_app = np.arange(t0 + phase[k] + latency[k], t1, settings.interval_s)  # the position's instant within the samples
        t_pos = t_app - latency[k]
        i = np.clip(np.floor(t_pos - t0).astype(np.int64), 0, hi - lo - 2) + lo
        frac = t_pos - traj["t_s"][i]
        pos = {key: hermite(traj[key][i], traj[vkey][i], traj[key][i + 1], traj[vkey][i + 1], frac)
               for key, vkey in (("east_m", "v_east_mps"), ("north_m", "v_north_mps"), ("height_m", "v_up_mps"))}
        pieces.append({"flight": np.full(t_app.size, flight), "t_app": t_app, "t_pos": t_pos, "degraded": np.full(t_app.size, degraded[k]),
                       **pos})
    if not pieces:
        return pl.DataFrame(schema={"time_s": pl.Float64, "address": pl.Utf8})
    cols = {key: np.concatenate([p[key] for p in pieces]) for key in pieces[0]}
    nacp = np.where(cols["degraded"], settings.degraded_nacp, settings.nacp)
    nic = np.where(cols["degraded"], settings.degraded_nic, settings.nic)
    sd_h = horizontal_sd_m(nacp)
    noise = [gauss_markov(rng, cols["flight"], sd, settings.interval_s, settings.correlation_s)
             for sd in (sd_h, sd_h, settings.sigma_geometric_height_m)]
    noise_e, noise_n, noise_v = noise
    ecef = geometry.horizontal_to_ecef(frame, cols["east_m"] + noise_e, cols["north_m"] + noise_n, cols["height_m"])
    lat, lon, _ = geometry.ecef_to_geodetic(ecef)
    report = pressure_altitude(cols["height_m"], cols["east_m"], cols["north_m"], cols["t_pos"])
    frame_out = pl.DataFrame({
        "time_s": epoch_s + cols["t_app"],
        "address": addresses[cols["flight"]],
        "lat_deg": lat,
        "lon_deg": lon,
        "geometric_height_ft": np.round((cols["height_m"] + noise_v) / geometry.FT_TO_M / 6.25) * 6.25,
        "flight_level": np.round(report / geometry.FT_TO_M / 25.0) / 4.0,
        "nacp": nacp.astype(np.int64),
        "nic": nic.astype(np.int64),
        "sil": np.full(nacp.size, settings.sil, np.int64),
        "ground": np.zeros(nacp.size, bool),
        "flight": cols["flight"].astype(np.int64),
        "true_time_s": epoch_s + cols["t_pos"],
        "true_east_m": cols["east_m"],
        "true_north_m": cols["north_m"],
        "true_height_m": cols["height_m"],
        "true_height_offset_m": cols["height_m"] - report,
    })
    return frame_out.sort("time_s", maintain_order=True)


def cat021_blocks(reports: pl.DataFrame, settings: AdsbTruth, per_block: int = 100) -> list[tuple[float, bytes]]:
    """The reports as CAT021 edition 2.x data blocks of the ground station, one per second (at most
    ``per_block`` records each): (time of the block's first record, bytes)."""
    from pipeline.formats import asterix

    t = reports["time_s"].to_numpy()
    second = np.floor(t).astype(np.int64)
    cuts = np.flatnonzero(np.diff(second)) + 1
    address = np.array([int(a, 16) for a in reports["address"].to_list()], np.int64)
    cols = {k: reports[k].to_numpy() for k in ("lat_deg", "lon_deg", "flight_level", "geometric_height_ft", "nacp", "nic", "sil")}
    ground = reports["ground"].to_numpy().astype(int)
    blocks = []
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, t.size]):
        for a in range(lo, hi, per_block):
            b = min(a + per_block, hi)
            data = asterix.encode_cat021(settings.sac, settings.sic, t[a:b] % 86400, cols["lat_deg"][a:b], cols["lon_deg"][a:b],
                                         address[a:b], cols["flight_level"][a:b], cols["geometric_height_ft"][a:b],
                                         nacp=cols["nacp"][a:b], nic=cols["nic"][a:b], sil=cols["sil"][a:b], ground=ground[a:b])
            blocks.append((float(t[a]), data))
    return blocks
