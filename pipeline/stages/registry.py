"""The SQL stages: which `sql/` file makes which table, from which parameters.

A stage is one SQL file (its header documents it) plus one line here. The
warehouse runs them in this order, each replacing its table whole.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from pipeline import resource_dir
from pipeline.config import Config


@dataclass(frozen=True)
class Stage:
    name: str
    parameters: Callable[[Config], dict[str, float | int]]
    partition_by: str | None = None

    @property
    def sql_path(self) -> Path:
        return resource_dir("sql") / f"{self.name}.sql"

    def sql(self) -> str:
        return self.sql_path.read_text()


STAGES: tuple[Stage, ...] = (
    Stage("tracks", lambda c: {"gap_limit_s": c.tracks.gap_limit_s}),
    Stage("grid", lambda c: {"cell_size_m": c.grid.cell_size_m}),
    Stage(
        "encounters",
        lambda c: {
            "min_overlap_s": c.encounters.min_overlap_s,
            "min_plots_per_radar": c.encounters.min_plots_per_radar,
            "max_separation_m": c.encounters.max_separation_m,
            "gap_limit_s": c.tracks.gap_limit_s,
        },
    ),
    Stage("encounter_plots", lambda c: {"partitions": c.encounters.partitions}, partition_by="part"),
    Stage(
        "epochs",
        lambda c: {
            "epoch_spacing_s": c.nonparametric.epoch_spacing_s,
            "epoch_margin_s": c.nonparametric.epoch_margin_s,
            "partitions": c.encounters.partitions,
        },
        partition_by="part",
    ),
    Stage(
        "segments",
        lambda c: {
            "heading_window_plots": c.segments.heading_window_plots,
            "max_turn_rate_deg_s": c.segments.max_turn_rate_deg_s,
            "min_duration_s": c.segments.min_duration_s,
            "min_plots": c.segments.min_plots,
        },
    ),
    Stage("segment_plots", lambda c: {"partitions": c.encounters.partitions}, partition_by="part"),
)
