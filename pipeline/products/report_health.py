"""The first screen's judgement: each radar's biases against tolerances, as traffic lights.

A light is green when the bias is within its limit even ``k_sd`` standard deviations out
(``|b| + k sd <= limit``), red when it is beyond the limit even ``k_sd`` sds in
(``|b| - k sd > limit``), amber when the data cannot tell. The limits and their source are
in ``conf/report.toml`` (section ``[tolerances]``), overridable by a user's file.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

from pipeline import resource_dir
from pipeline.config import ConfigError
from pipeline.products.report_format import CONSTANTS, missing

DEFAULT_FILE = resource_dir("conf") / "report.toml"
GREEN, AMBER, RED, NONE = "green", "amber", "red", "none"


class ReportSettingsError(ConfigError):
    """A report settings file that cannot be used: the message says what to fix."""


@dataclass(frozen=True)
class Tolerances:
    """|bias| limits per radar_bias column, the k of the lights, their source, display units."""

    limits: dict[str, float]
    k_sd: float
    source: str
    acp_per_turn: int

    def to_dict(self) -> dict:
        """JSON-ready."""
        return {"limits": dict(self.limits), "k_sd": self.k_sd, "source": self.source, "acp_per_turn": self.acp_per_turn}


def load_tolerances(path: str | Path | None = None) -> Tolerances:
    """conf/report.toml with ``path`` (a TOML with any of its keys) over it."""
    data = tomllib.loads(DEFAULT_FILE.read_text())
    if path is not None:
        try:
            extra = tomllib.loads(Path(path).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ReportSettingsError(f"cannot read the report settings {path}: {exc}") from exc
        for section, values in extra.items():
            if section not in data or not isinstance(values, dict):
                raise ReportSettingsError(f"{path}: unknown section '{section}' (known: {', '.join(data)})")
            unknown = set(values) - set(data[section])
            if unknown:
                raise ReportSettingsError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} in section '{section}' "
                                          f"(known: {', '.join(data[section])})")
            data[section].update(values)
    t = data["tolerances"]
    limits = {col: float(t[col]) for col, _, _, _ in CONSTANTS}
    if any(v <= 0 for v in limits.values()) or float(t["k_sd"]) < 0:
        raise ReportSettingsError("report tolerances must be positive and k_sd not negative")
    return Tolerances(limits, float(t["k_sd"]), " ".join(str(t["source"]).split()), int(data["display"]["acp_per_turn"]))


def light(value, sd, limit: float, k_sd: float) -> str:
    """The traffic light of one bias against its limit (``NONE`` when not estimated)."""
    if missing(value):
        return NONE
    sd = 0.0 if missing(sd) else float(sd)
    if abs(value) + k_sd * sd <= limit:
        return GREEN
    if abs(value) - k_sd * sd > limit:
        return RED
    return AMBER


def radar_lights(row: dict, tolerances: Tolerances) -> dict[str, str]:
    """One radar_bias row's lights, by value column."""
    return {col: light(row.get(col), row.get(sd), tolerances.limits[col], tolerances.k_sd) for col, sd, _, _ in CONSTANTS}


def worst(lights) -> str:
    """The worst of some lights (red over amber over green); ``NONE`` when none is lit."""
    lit = [x for x in lights if x != NONE]
    for colour in (RED, AMBER, GREEN):
        if colour in lit:
            return colour
    return NONE
