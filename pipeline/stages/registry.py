"""The SQL stages: which ``sql/`` file makes which table, from which configuration values.

A stage is one SQL file (its header documents it and names its inputs, from which the
order is derived: ``graph``) plus one line here mapping its parameters to configuration
keys, and its table's schema in ``pipeline/schemas.py`` (with ``stage=True``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipeline import resource_dir, schemas
from pipeline.config import Config
from pipeline.stages.graph import StageOrderError, stage_order

Parameters = Callable[[Config], dict[str, float | int]]
# a stage's Python step: (its SELECT's rows, the warehouse, the configuration) -> the table it makes
Transform = Callable[..., object]


@dataclass(frozen=True)
class Stage:
    """One SQL stage: its table's name, its parameters from the configuration, its inputs.

    Attributes
    ----------
    name
        The table it makes, and its file ``sql/<name>.sql``.
    parameters
        ``config -> {variable: value}``: the values its SQL reads with ``getvariable``.
    partition_by
        A column to write one folder per value of (``part``: one Dask task each), or None.
    inputs
        The tables it reads, from its header.
    sql_path
        Its SQL file.
    transform
        For a stage made in two steps, the Python step its SELECT's rows go through (``TRANSFORMS``).
    """

    name: str
    parameters: Parameters
    partition_by: str | None = None
    inputs: tuple[str, ...] = ()
    sql_path: Path | None = None
    transform: Transform | None = None

    def sql(self) -> str:
        """The stage's SELECT, as its file holds it."""
        return self.sql_path.read_text()

    def order_by(self) -> str | None:
        """The columns of the SELECT's final ``ORDER BY`` without table aliases (``e.encounter_id``
        -> ``encounter_id``): the order its rows are written in; None without one."""
        match = _ORDER_BY.search(self.sql())
        if match is None:
            return None
        return ", ".join(re.sub(r"^\w+\.", "", c.strip()) for c in match.group(1).split(","))

    def unordered_sql(self) -> str:
        """The stage's SELECT without its final ``ORDER BY``: for the days' pieces of a partitioned
        stage, which are sorted when they are put together (``by_day``)."""
        return _ORDER_BY.sub("", self.sql().strip().rstrip(";")).rstrip()


_ASSOCIATION_KEYS = ("gate_m", "ambiguity_ratio", "min_common_plots", "search_range_m", "search_azimuth_deg", "iterations")

# per stage: its parameters from the configuration, and the column it is partitioned by
SETTINGS: dict[str, tuple[Parameters, str | None]] = {
    "tracks": (lambda c: {"gap_limit_s": c.tracks.gap_limit_s}, None),
    "track_plots": (lambda c: {}, None),
    "grid": (lambda c: {"cell_size_m": c.grid.cell_size_m}, None),
    "encounters": (
        lambda c: {
            "min_overlap_s": c.encounters.min_overlap_s,
            "min_plots_per_radar": c.encounters.min_plots_per_radar,
            "max_separation_m": c.encounters.max_separation_m,
            "max_identity_separation_m": c.encounters.max_identity_separation_m,
            "gap_limit_s": c.tracks.gap_limit_s,
        },
        None,
    ),
    "encounter_plots": (lambda c: {"partitions": c.encounters.partitions, "cell_size_m": c.grid.cell_size_m}, "part"),
    "epochs": (
        lambda c: {
            "epoch_spacing_s": c.nonparametric.epoch_spacing_s,
            "epoch_margin_s": c.nonparametric.epoch_margin_s,
            "partitions": c.encounters.partitions,
        },
        "part",
    ),
    "segments": (
        lambda c: {
            "heading_window_plots": c.segments.heading_window_plots,
            "max_turn_rate_deg_s": c.segments.max_turn_rate_deg_s,
            "min_duration_s": c.segments.min_duration_s,
            "min_plots": c.segments.min_plots,
        },
        None,
    ),
    "segment_plots": (lambda c: {"partitions": c.encounters.partitions}, "part"),
    "primary_plots": (
        lambda c: {"gap_limit_s": c.tracks.gap_limit_s, **{k: getattr(c.association, k) for k in _ASSOCIATION_KEYS}},
        None,
    ),
}


def _associate(rows, warehouse, config: Config):
    """primary_plots' Python step: link the identity-less tracks (pipeline/association.py)."""
    from pipeline.association import AssociationSettings, associate

    a = config.association
    settings = AssociationSettings(**{k: getattr(a, k) for k in _ASSOCIATION_KEYS}, gap_limit_s=config.tracks.gap_limit_s)
    if not rows.height:  # no identity-less plots: nothing to link (and no sites needed)
        return associate(rows, [], None, settings)
    return associate(rows, warehouse.read_sites(), warehouse.network_frame(), settings)


# stages made in two steps: their SELECT, then a Python step; its parameters (read by the Python
# step, not by the SQL) are declared in the header like the others
TRANSFORMS: dict[str, tuple[Transform, tuple[str, ...]]] = {
    "primary_plots": (_associate, (*_ASSOCIATION_KEYS, "gap_limit_s")),
}

_VARIABLE = re.compile(r"getvariable\('([a-z_][a-z0-9_]*)'\)")
# a SELECT's final ORDER BY: plain columns after the last parenthesis
_ORDER_BY = re.compile(r"\bORDER\s+BY\s+([^;()]+?)\s*;?\s*$", re.IGNORECASE | re.DOTALL)


def load_stages(sql_dir: Path | None = None, settings: dict[str, tuple[Parameters, str | None]] = SETTINGS,
                config: Config | None = None) -> tuple[Stage, ...]:
    """The stages of ``sql_dir`` (default: the project's ``sql/``) in build order.

    Each file must have an entry in ``settings`` and a stage schema in ``pipeline.schemas``; with
    ``config``, its header's parameters, the variables its SQL reads and the entry's keys must
    be the same names. Raises StageOrderError saying which file breaks which rule."""
    sql_dir = Path(sql_dir) if sql_dir is not None else resource_dir("sql")
    stages = []
    for header in stage_order(sql_dir):
        if header.name not in settings:
            raise StageOrderError(f"{header.path}: no entry for stage {header.name} in pipeline/stages/registry.py")
        spec = schemas.TABLES.get(header.name)
        if spec is None or not spec.stage:
            raise StageOrderError(f"{header.path}: no stage schema {header.name} in pipeline/schemas.py")
        parameters, partition_by = settings[header.name]
        transform = TRANSFORMS.get(header.name, (None, ()))[0]
        stage = Stage(header.name, parameters, partition_by, header.inputs, header.path, transform)
        if config is not None:
            _check_parameters(stage, header.parameters, config)
        stages.append(stage)
    missing = sorted(set(settings) - {s.name for s in stages})
    if missing:
        raise StageOrderError(f"stage(s) {', '.join(missing)} listed in pipeline/stages/registry.py have no file in {sql_dir}")
    return tuple(stages)


def _check_parameters(stage: Stage, declared: tuple[str, ...], config: Config) -> None:
    """The header's parameters, the SQL's variables and the registry's keys name the same values."""
    used = set(_VARIABLE.findall(stage.sql())) | set(TRANSFORMS.get(stage.name, (None, ()))[1])
    given = set(stage.parameters(config))
    if not set(declared) == used == given:
        raise StageOrderError(
            f"{stage.sql_path}: parameters disagree: header {sorted(declared)}, SQL getvariable {sorted(used)}, "
            f"registry {sorted(given)}"
        )


STAGES: tuple[Stage, ...] = load_stages()
