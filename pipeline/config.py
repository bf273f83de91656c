"""Typed configuration: `conf/radar-bias.toml` loaded into frozen dataclasses.

The TOML file shipped with the package holds every default, with a comment on each
key; the dataclasses below hold the names and types. A user file overrides any
subset; command-line options override both (``Config.override``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, get_type_hints

from pipeline import resource_dir


class ConfigError(ValueError):
    """A configuration file or option that cannot be used; the message says what to fix."""


@dataclass(frozen=True)
class WarehouseConfig:
    """[warehouse]: where the warehouse is and how much memory one DuckDB connection may take."""
    path: str
    duckdb_memory_limit: str


@dataclass(frozen=True)
class IngestConfig:
    """[ingest]: parallelism, batch sizes, the plausibility limits of a plot, ASTERIX options."""
    threads: int
    chunk_rows: int
    batch_bytes: int
    min_time: str
    max_future_s: float
    max_range_m: float
    min_altitude_ft: float
    max_altitude_ft: float
    asterix_date: str
    copy_window_s: float
    site_tolerance_m: float
    rotation_tolerance: float
    mode3a_codes: str


@dataclass(frozen=True)
class GridConfig:
    """[grid]: the cell size."""
    cell_size_m: float
    origin_lat_deg: float
    origin_lon_deg: float


@dataclass(frozen=True)
class TracksConfig:
    """[tracks]: the gap that splits a track."""
    gap_limit_s: float


@dataclass(frozen=True)
class EncountersConfig:
    """[encounters]: when tracks of different radars are one aircraft, and the partitions."""
    min_overlap_s: float
    min_plots_per_radar: int
    max_separation_m: float
    max_identity_separation_m: float
    partitions: int


@dataclass(frozen=True)
class AssociationConfig:
    """[association]: linking a primary radar's identity-less tracks to tracks with identity."""
    gate_m: float
    ambiguity_ratio: float
    min_common_plots: int
    search_range_m: float
    search_azimuth_deg: float
    iterations: int


@dataclass(frozen=True)
class SegmentsConfig:
    """[segments]: what counts as a straight segment."""
    max_turn_rate_deg_s: float
    heading_window_plots: int
    min_duration_s: float
    min_plots: int


@dataclass(frozen=True)
class ParametricConfig:
    """[parametric]: trajectory knots and roughness, priors, robust loss, rounds, starts and
    warnings."""
    knot_spacing_s: float
    sigma_acceleration_mps2: float
    max_speed_mps: float
    huber_threshold: float
    reject_sd: float
    max_rounds: int
    tolerance_sd: float
    encounter_gate_rms: float
    trajectory_iterations: int
    prior_range_bias_m: float
    prior_azimuth_bias_deg: float
    prior_range_gain_ppm: float
    prior_time_bias_s: float
    starts: int
    start_accept_cost: float
    encounter_outlier_sd: float
    weak_direction_ratio: float
    warn_correlation: float
    misfit_inflate_above: float
    combined_plots: str
    time_block_s: float
    block_walk_range_m: float
    block_walk_gain_ppm: float
    block_walk_azimuth_deg: float
    block_walk_time_s: float
    compiled_fits: bool  # encounter fits (parametric, field heights) in compiled loops (encounter_kernels); False: plain numpy


@dataclass(frozen=True)
class NonparametricConfig:
    """[nonparametric]: epochs, track smoothing, cell groups, the smoothing weight and support."""
    smoothing: str
    polyline_knot_s: float
    sigma_acceleration_mps2: float
    epoch_spacing_s: float
    epoch_margin_s: float
    cell_groups: int
    min_tuples: int
    lambda_method: str
    lambda_fallback: float
    sd_probes: int
    gradient_radius_cells: int  # more solves: each tuple moved to its cell's centre by the field's gradient (0: not)
    constant_terms: str  # stage 2 split: each radar's constants of these terms plus a smooth residual ("": not)
    height_refits: int  # heights fitted again on the plots corrected by the field, the field again (0: not)
    height_refit_correction: str  # what the refit corrects the plots by: "field" itself, or its "smooth" low-order part

    @property
    def constant_term_tuple(self) -> tuple[str, ...]:
        """The split's constants in canonical order (range, gain, azimuth); empty: the plain stage 2."""
        items = {t.strip() for t in self.constant_terms.split(",") if t.strip()}
        return tuple(t for t in ("range", "gain", "azimuth") if t in items)


@dataclass(frozen=True)
class TimeRobustConfig:
    """[time_robust]: pairing of segments, support, the along-track pass."""
    max_heading_deg: float
    min_overlap_m: float
    max_cross_m: float
    piece_m: float
    use_along_track: bool
    min_pairs: int
    gradient_radius_cells: int  # second pass: each offset moved to its cell's centre by the first field's gradient (0: not)


@dataclass(frozen=True)
class HeightsConfig:
    """[heights]: each aircraft's true height as the reported (pressure) altitude plus unknowns."""
    terms: str
    prior_offset_m: float
    prior_slope_m_per_km: float
    met_file: str  # a weather table (pipeline.met): the prior mean of the offsets; "" centres them on 0
    met_length_km: float  # its observations' reach in space ...
    met_hours: float  # ... and in time (Gaussian scales)
    pooled_prior: bool  # the field estimators' height pass: each offset held toward its neighbours' (pooled_heights)
    pooled_offset_m: float  # the prior sd of an offset about its neighbours' leave-one-out mean
    pooled_length_km: float  # the neighbours' reach in space ...
    pooled_hours: float  # ... and in time (Gaussian scales, cut at three) ...
    pooled_altitude_km: float  # ... and in altitude flown (0: not in the kernel)

    @property
    def term_tuple(self) -> tuple[str, ...]:
        """The height unknowns as a tuple (empty: the reports are taken as true heights)."""
        return tuple(t.strip() for t in self.terms.split(",") if t.strip())


@dataclass(frozen=True)
class AdsbCheckConfig:
    """[adsb_check]: the ADS-B quality filter and the time alignment of the independent check."""
    min_nacp: int
    min_nic: int
    min_sil: int
    min_nucp: int
    max_gap_s: float
    outlier_sd: float


@dataclass(frozen=True)
class GaugeConfig:
    """[gauge]: what fixes what radar data cannot see (mean over radars, or a reference radar)."""
    kind: str
    reference_radar: str


@dataclass(frozen=True)
class DaskConfig:
    """[dask]: the local cluster's workers, threads and memory; each process's cache of prepared partitions."""
    n_workers: int
    threads_per_worker: int
    memory_limit: str
    part_cache_mb: float
    stage_day_margin_s: float  # the SQL stages per day on a cluster: plots read around each day



@dataclass(frozen=True)
class ChangesConfig:
    """[changes]: the change alarm after each nightly parametric estimate (README, Biases over time)."""
    false_alarm_rate: float
    design_nights: int
    min_encounters_each_side: int
    drift_period_s: float
    min_delta_range_m: float
    min_delta_gain_ppm: float
    min_delta_azimuth_deg: float
    min_delta_time_s: float
    same_change_s: float

    def min_delta(self, term: str) -> float:
        """The smallest step in ``term`` worth an alarm (0 for a term without a setting)."""
        return {"range": self.min_delta_range_m, "gain": self.min_delta_gain_ppm,
                "azimuth": self.min_delta_azimuth_deg, "time": self.min_delta_time_s}.get(term, 0.0)


@dataclass(frozen=True)
class Config:
    """The whole configuration (conf/radar-bias.toml, a user's file over it, command-line
    overrides), one frozen section per table."""
    warehouse: WarehouseConfig
    ingest: IngestConfig
    grid: GridConfig
    tracks: TracksConfig
    encounters: EncountersConfig
    association: AssociationConfig
    segments: SegmentsConfig
    parametric: ParametricConfig
    nonparametric: NonparametricConfig
    time_robust: TimeRobustConfig
    heights: HeightsConfig
    gauge: GaugeConfig
    dask: DaskConfig
    adsb_check: AdsbCheckConfig
    changes: ChangesConfig

    def override(self, **dotted: Any) -> "Config":
        """A copy with ``section__key=value`` replaced (None values are ignored)."""
        result = self
        for name, value in dotted.items():
            if value is None:
                continue
            section, key = name.split("__", 1)
            sub = getattr(result, section)
            if key not in {f.name for f in fields(sub)}:
                raise ConfigError(f"unknown configuration key {section}.{key}")
            result = dataclasses.replace(result, **{section: dataclasses.replace(sub, **{key: value})})
        _check(result)
        return result

    def to_dict(self) -> dict:
        """The configuration as nested dicts."""
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """The configuration as canonical JSON (sorted keys): what a version records."""
        return json.dumps(self.to_dict(), sort_keys=True, default=_json_default)

    def sha256(self) -> str:
        """The hash of ``to_json()``."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()


def _json_default(value):
    raise TypeError(f"cannot record {value!r} in the configuration")


DEFAULT_FILE = resource_dir("conf") / "radar-bias.toml"


def _build(cls, data: dict, where: str):
    hints = get_type_hints(cls)
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"unknown configuration key(s) in [{where}]: {', '.join(unknown)}")
    missing = sorted(known - set(data))
    if missing:
        raise ConfigError(f"missing configuration key(s) in [{where}]: {', '.join(missing)}")
    values = {}
    for name in known:
        value, kind = data[name], hints[name]
        if dataclasses.is_dataclass(kind):
            if not isinstance(value, dict):
                raise ConfigError(f"[{name}] must be a table")
            values[name] = _build(kind, value, name)
            continue
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if not isinstance(value, kind) or isinstance(value, bool) != (kind is bool):
            raise ConfigError(f"{where}.{name} must be {kind.__name__}, not {value!r}")
        values[name] = value
    return cls(**values)


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"configuration file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"configuration file {path} is not valid TOML: {exc}") from None


def _check(config: Config) -> None:
    if config.grid.cell_size_m <= 0:
        raise ConfigError("grid.cell_size_m must be positive")
    if config.tracks.gap_limit_s <= 0:
        raise ConfigError("tracks.gap_limit_s must be positive")
    if config.gauge.kind not in ("mean", "reference"):
        raise ConfigError('gauge.kind must be "mean" or "reference"')
    if config.gauge.kind == "reference" and not config.gauge.reference_radar:
        raise ConfigError('gauge.kind = "reference" needs gauge.reference_radar')
    if config.encounters.partitions < 1 or config.dask.n_workers < 1:
        raise ConfigError("encounters.partitions and dask.n_workers must be at least 1")
    if config.dask.stage_day_margin_s < config.tracks.gap_limit_s:
        raise ConfigError(f"dask.stage_day_margin_s ({config.dask.stage_day_margin_s:g}) must be at least "
                          f"tracks.gap_limit_s ({config.tracks.gap_limit_s:g})")
    if config.dask.part_cache_mb < 0:
        raise ConfigError(f"dask.part_cache_mb must be 0 (no cache) or more, not {config.dask.part_cache_mb}")
    unknown_heights = set(config.heights.term_tuple) - {"offset", "slope"}
    if unknown_heights:
        raise ConfigError(f'heights.terms: unknown {", ".join(sorted(unknown_heights))}; use "offset,slope", '
                          '"offset" or "" (the reports are true heights)')
    if config.heights.met_length_km <= 0 or config.heights.met_hours <= 0:
        raise ConfigError("heights.met_length_km and heights.met_hours must be positive")
    if config.heights.pooled_altitude_km < 0:
        raise ConfigError("heights.pooled_altitude_km must be 0 (altitude not in the kernel) or positive")
    if min(config.heights.pooled_offset_m, config.heights.pooled_length_km, config.heights.pooled_hours) <= 0:
        raise ConfigError("heights.pooled_offset_m, heights.pooled_length_km and heights.pooled_hours must be positive "
                          "(heights.pooled_prior = false turns the pooled prior off)")
    if config.parametric.reject_sd <= 0:
        raise ConfigError("parametric.reject_sd must be positive (a plot beyond that many sds is left out)")
    for section in ("nonparametric", "time_robust"):
        if getattr(config, section).gradient_radius_cells < 0:
            raise ConfigError(f"{section}.gradient_radius_cells must be 0 (samples taken at the cell's centre) or a "
                              "positive number of cells")
    if config.nonparametric.height_refits < 0:
        raise ConfigError("nonparametric.height_refits must be 0 (the field from the first height pass) or a positive "
                          "number of refits")
    if config.nonparametric.height_refit_correction not in ("field", "smooth"):
        raise ConfigError('nonparametric.height_refit_correction must be "field" or "smooth"')
    if config.parametric.time_block_s < 0:
        raise ConfigError("parametric.time_block_s must be 0 (no time blocks) or a positive number of seconds")
    walks = {k: getattr(config.parametric, k) for k in ("block_walk_range_m", "block_walk_gain_ppm",
                                                         "block_walk_azimuth_deg", "block_walk_time_s")}
    if any(not v > 0 for v in walks.values()):
        raise ConfigError(f"parametric.{', parametric.'.join(k for k, v in walks.items() if not v > 0)} must be positive "
                          "(how far a bias may move from one time block to the next)")
    if config.parametric.combined_plots not in ("ssr", "psr"):
        raise ConfigError('parametric.combined_plots must be "ssr" or "psr"')
    if config.nonparametric.smoothing not in ("cubic", "polyline"):
        raise ConfigError('nonparametric.smoothing must be "cubic" or "polyline"')
    unknown_constants = {t.strip() for t in config.nonparametric.constant_terms.split(",") if t.strip()} - {
        "range", "gain", "azimuth"}
    if unknown_constants:
        raise ConfigError(f'nonparametric.constant_terms: unknown {", ".join(sorted(unknown_constants))}; use '
                          '"range,azimuth", "range,gain,azimuth" or "" (no split; a time bias has no fixed local shift)')
    if config.nonparametric.lambda_method not in ("gcv", "discrepancy", "fixed"):
        raise ConfigError('nonparametric.lambda_method must be "gcv", "discrepancy" or "fixed"')
    if config.ingest.mode3a_codes not in ("validated", "extracted", "any"):
        raise ConfigError('ingest.mode3a_codes must be "validated", "extracted" or "any"')
    if math.isnan(config.grid.origin_lat_deg) != math.isnan(config.grid.origin_lon_deg):
        raise ConfigError("set both grid.origin_lat_deg and grid.origin_lon_deg, or neither")


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, overlaid by the user's file if given."""
    data = _read_toml(DEFAULT_FILE)
    if path is not None:
        data = _merge(data, _read_toml(Path(path)))
    config = _build(Config, data, "config")
    _check(config)
    return config


def config_from_json(text: str) -> Config:
    """The configuration a run recorded (versions.config_json)."""
    config = _build(Config, json.loads(text), "config")
    _check(config)
    return config
