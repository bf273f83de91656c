"""What every estimator shares: its shape, its registry, the data source it reads, its result tables.

The shape is scikit-learn's. An estimator is configured by keyword arguments stored as
given (``from_config`` builds it from the run's configuration and the command-line
options it declares); ``fit(source)`` learns and returns the estimator; learned results
end with an underscore; ``tables()`` returns what a version publishes. It never opens a
file, a database or a cluster itself: the ``source`` maps its pure per-partition functions
over the warehouse partitions (serially, or as Dask tasks) and answers small queries.

A new estimator is one module with a subclass of ``Estimator`` decorated with
``@register``, and one import line in ``pipeline/estimators/__init__.py``: the command
line, ``estimate``, ``correct``, ``report`` and the nightly job take it from the registry.
"""

from __future__ import annotations

import hashlib
import pickle
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any, Callable, ClassVar, Protocol

import polars as pl

from pipeline import schemas
from pipeline.estimators import plot_account
from pipeline.estimators.measurement import NetworkGeometry
from pipeline.geometry import Frame


class EstimationError(ValueError):
    """Too little or unusable data for an estimate; the message says what is missing."""


@dataclass(frozen=True)
class Prepare:
    """How a task turns its first table's partition into what ``fn`` takes, ``fn(table, *args)``
    (an ``encounter_plots`` partition split into encounters): done once per process and kept
    (``dask.part_cache_mb``) for the passes after, keyed by the file and by ``key``, a hash
    of ``fn`` and ``args``. ``keep=False``: the last pass of an estimate that reads them takes a
    partition kept before (and frees it) and keeps none it prepares itself, so that no partition
    stays in a process after the estimate's last use of it (a field estimator's tuples or pairs)."""

    fn: Callable[..., Any]
    args: tuple = ()
    key: str = ""
    keep: bool = True

    @classmethod
    def of(cls, fn: Callable[..., Any], *args: Any, keep: bool = True) -> "Prepare":
        digest = hashlib.sha256(pickle.dumps((fn.__module__, fn.__qualname__, args))).hexdigest()
        return cls(fn, args, digest, keep)


class PartSource(Protocol):
    """Partitions of the stage tables, a way to run a function over each, and small queries.

    Attributes: ``geometry`` (the sites in the network frame), ``frame`` (the network
    frame), ``cell_size_m`` (the grid).
    """

    geometry: NetworkGeometry
    frame: Frame
    cell_size_m: float

    def map_parts(self, table: str | tuple[str, ...], fn: Callable[..., list], *args: Any,
                  prepare: Prepare | None = None) -> list:
        """Concatenated ``fn(part_table, *args)`` over the partitions of ``table``, in partition order
        (``prepare``: the part as ``prepare.fn(part_table, *prepare.args)``, kept for the next call)."""
        ...

    def start_parts(self, table: str | tuple[str, ...], fn: Callable[..., list], *args: Any,
                    prepare: Prepare | None = None) -> Callable[[], list]:
        """``map_parts`` begun now where tasks run elsewhere (a cluster): the returned function gives
        its result, so the estimator can work meanwhile; serial, the map runs when it is called."""
        ...

    def query(self, sql: str, **frames: pl.DataFrame) -> pl.DataFrame:
        """A small aggregate over the stage tables (``frames`` registered as tables), as a polars frame."""
        ...

    def write_stage(self, name: str, table, partition_by: str | None = None) -> None:
        """Replace a stage table the estimator computed (tuples, cell_sets, ...)."""
        ...

    def progress(self, step: int, total: int) -> None:
        """Tell whoever runs the estimate that step ``step`` of ``total`` begins."""
        ...


# contract column names of each parametric term: (value, standard deviation)
TERM_COLUMNS = {
    "range": ("range_bias_m", "range_bias_sd_m"),
    "gain": ("range_gain_ppm", "range_gain_sd_ppm"),
    "azimuth": ("azimuth_bias_deg", "azimuth_bias_sd_deg"),
    "time": ("time_bias_s", "time_bias_sd_s"),
}

# per radar, the tracks and plots of the encounters an estimate used
USED_COUNTS_SQL = """
    SELECT e.radar, count(DISTINCT e.track_id) AS n_tracks, any_value(p.n_plots) AS n_plots
    FROM encounters e JOIN used_encounters u USING (encounter_id)
    JOIN (SELECT radar, count(*) AS n_plots FROM encounter_plots
          WHERE encounter_id IN (SELECT encounter_id FROM used_encounters) GROUP BY radar) p USING (radar)
    GROUP BY e.radar
"""
USED_SPAN_SQL = """
    SELECT min(time_s) AS time_from_s, max(time_s) AS time_to_s, count(*) AS n_plots FROM encounter_plots
    WHERE encounter_id IN (SELECT encounter_id FROM used_encounters)
"""


@dataclass(frozen=True)
class DataUsed:
    """What an estimate rests on: ``counts`` (radar, n_tracks, n_plots), the time span of its plots,
    and ``account``: per radar its plots, those used and those that took no part, by reason
    (``plot_account``)."""

    counts: pl.DataFrame
    time_from: datetime | None
    time_to: datetime | None
    n_plots: int
    account: pl.DataFrame | None = None

    @classmethod
    def of(cls, source: PartSource, encounter_ids: list[str]) -> "DataUsed":
        """What the encounters ``encounter_ids`` hold, from the stage tables."""
        used = pl.DataFrame({"encounter_id": encounter_ids}, schema={"encounter_id": pl.Utf8})
        counts = source.query(USED_COUNTS_SQL, used_encounters=used)
        span = source.query(USED_SPAN_SQL, used_encounters=used).row(0)
        account = source.query(plot_account.ACCOUNT_SQL, used_encounters=used)
        return cls(counts, _utc(span[0]), _utc(span[1]), int(span[2]), account)


def _utc(seconds: float | None) -> datetime | None:
    return None if seconds is None else datetime.fromtimestamp(seconds, tz=timezone.utc)


@dataclass
class EstimateTables:
    """What a version publishes: ``radar_bias`` and ``bias_field`` rows (version 0, set at publishing),
    and the version's own catalog fields (``versions`` columns: variant, terms, gauge, warnings, ...)."""

    radar_bias: pl.DataFrame
    bias_field: pl.DataFrame
    version: dict[str, Any] = field(default_factory=dict)
    height_offsets: pl.DataFrame | None = None  # per encounter, for estimators that fit heights
    radar_bias_blocks: pl.DataFrame | None = None  # per radar, term and time block (parametric --time-blocks)


class Estimator:
    """The base of every estimator.

    Class attributes a subclass sets:

    - ``name``: the ``--algorithm`` value and the ``algorithm`` column of its tables;
    - ``options``: the command-line options it takes (of ``terms``, ``variant``);
    - ``corrects_by``: ``"constants"`` (``correct`` inverts the radar_bias constants) or
      ``"field"`` (it removes the interpolated bias_field shift);
    - ``absolute_constants``: True when its radar_bias constants are absolute (compared
      with a simulation's truth as they are), False when they summarise a field in its gauge.

    A subclass implements ``from_config``, ``_fit(source)`` (which must set
    ``used_encounters_``, ``n_encounters_``, ``warnings_``, ``gauge_``, ``residual_sd_``,
    ``timings_``), ``_radar_bias(counts)`` and ``_bias_field()``, and may add catalog fields
    in ``_version_fields()``.
    """

    name: ClassVar[str]
    options: ClassVar[tuple[str, ...]] = ()
    corrects_by: ClassVar[str] = "field"
    absolute_constants: ClassVar[bool] = False

    @classmethod
    def from_config(cls, config, **options) -> "Estimator":
        """The estimator configured by the run's ``Config`` and the command-line ``options`` it declares."""
        raise NotImplementedError

    def fit(self, source: PartSource) -> "Estimator":
        """Learn from ``source``; then record what the estimate rests on (``data_used_``)."""
        self._fit(source)
        self.data_used_ = DataUsed.of(source, list(self.used_encounters_))
        self.warnings_ = [*self.warnings_, *plot_account.left_out_warnings(self.data_used_.account)]
        return self

    def tables(self) -> EstimateTables:
        """The radar_bias and bias_field rows and the catalog fields of the fitted estimate."""
        used = self.data_used_
        version = {
            "algorithm": self.name, "variant": None, "terms": None,
            "time_from": used.time_from, "time_to": used.time_to, "n_plots": used.n_plots,
            "n_encounters": self.n_encounters_, "gauge": self.gauge_, "warnings": "\n".join(self.warnings_),
            "residual_sd": self.residual_sd_, "smoothing_lambda": None, "lambda_method": None,
            "residual_rms_by_radar": None, "encounter_spread": None, "sd_inflation": 1.0,
            "plot_account": plot_account.account_json(used.account),
            **self._version_fields(),
        }
        radar_bias = self._radar_bias(used.counts)
        radar_bias = radar_bias.with_columns(  # the PSR constants: NULL unless the estimator gives them
            pl.lit(None, pl.Float64).alias(c) for c in schemas.PSR_COLUMNS if c not in radar_bias.columns)
        return EstimateTables(radar_bias, self._bias_field(), version, self._height_offsets(), self._radar_bias_blocks())

    def _fit(self, source: PartSource) -> None:
        raise NotImplementedError

    def _radar_bias(self, counts: pl.DataFrame) -> pl.DataFrame:
        raise NotImplementedError

    def _bias_field(self) -> pl.DataFrame:
        raise NotImplementedError

    def _version_fields(self) -> dict[str, Any]:
        return {}

    def _height_offsets(self) -> pl.DataFrame | None:
        return None

    def _radar_bias_blocks(self) -> pl.DataFrame | None:
        return None


def gauge_reference(gauge, radars: tuple[str, ...]) -> int | None:
    """The index of the gauge's reference radar (``gauge.kind == "reference"``), else None."""
    if gauge.kind != "reference":
        return None
    if gauge.reference_radar not in radars:
        raise EstimationError(f"gauge reference radar {gauge.reference_radar!r} is not a known site")
    return radars.index(gauge.reference_radar)


ESTIMATORS: dict[str, type[Estimator]] = {}


def register(cls: type[Estimator]) -> type[Estimator]:
    """Class decorator: make an estimator available by its ``name`` (``--algorithm``)."""
    if cls.name in ESTIMATORS and ESTIMATORS[cls.name] is not cls:
        raise ValueError(f"two estimators are named {cls.name!r}: {ESTIMATORS[cls.name].__module__} and {cls.__module__}")
    ESTIMATORS[cls.name] = cls
    return cls


def estimator_class(name: str) -> type[Estimator]:
    """The registered estimator ``name``, or an EstimationError listing the choices."""
    if name not in ESTIMATORS:
        raise EstimationError(f"algorithm {name!r} is not available; choose from {', '.join(ESTIMATORS)}")
    return ESTIMATORS[name]


def make_estimator(name: str, config, **options) -> Estimator:
    """The estimator ``name`` configured from the run's configuration; ``options`` it does not take
    (``terms``, ``variant`` for a field estimator) are ignored."""
    cls = estimator_class(name)
    return cls.from_config(config, **{k: v for k, v in options.items() if k in cls.options})
