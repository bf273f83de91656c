"""Number and time formats of the report: one format per quantity, one place.

Metres to 0.1, degrees to 0.0001, millidegrees to 0.1, ACPs to 0.01, ppm to 0.1, seconds
to 0.001; an estimate and its sd as ``150.2 +- 0.3 m``; UTC times to the second. A missing
value is a dash; a column that would be all dashes is left out (``drop_empty_columns``).
"""

from __future__ import annotations

import html
import math
from datetime import datetime, timezone

#: quantity -> (unit, decimals). The report formats every number through this table.
UNITS: dict[str, tuple[str, int]] = {
    "m": ("m", 1),
    "km": ("km", 1),
    "deg": ("deg", 4),
    "mdeg": ("mdeg", 1),
    "acp": ("ACP", 2),
    "ppm": ("ppm", 1),
    "s": ("s", 3),
    "ratio": ("", 2),
    "z": ("sd", 1),
    "count": ("", 0),
    "latlon": ("deg", 4),
}

#: radar_bias column -> the quantity of its value
COLUMN_QUANTITY = {
    "range_bias_m": "m", "range_bias_sd_m": "m", "range_gain_ppm": "ppm", "range_gain_sd_ppm": "ppm",
    "azimuth_bias_deg": "deg", "azimuth_bias_sd_deg": "deg", "time_bias_s": "s", "time_bias_sd_s": "s",
}

#: the published constants: (value column, sd column, quantity, label)
CONSTANTS = (
    ("range_bias_m", "range_bias_sd_m", "m", "range bias"),
    ("range_gain_ppm", "range_gain_sd_ppm", "ppm", "range gain"),
    ("azimuth_bias_deg", "azimuth_bias_sd_deg", "deg", "azimuth bias"),
    ("time_bias_s", "time_bias_sd_s", "s", "time bias"),
)

DASH = "-"


def missing(value) -> bool:
    """None or NaN."""
    return value is None or (isinstance(value, float) and math.isnan(value))


def number(value, quantity: str, unit: bool = False, sign: bool = False) -> str:
    """``value`` in the format of ``quantity`` (a key of ``UNITS``); a dash when missing."""
    if missing(value):
        return DASH
    name, decimals = UNITS[quantity]
    if quantity == "count":
        text = f"{int(value):+,}" if sign else f"{int(value):,}"
    else:
        text = f"{value:+.{decimals}f}" if sign else f"{value:.{decimals}f}"
        if text.lstrip("+-").strip("0.") == "" and text.startswith("-"):
            text = text[1:]  # no "-0.0"
    return f"{text} {name}".rstrip() if unit and name else text


def plus_minus(value, sd, quantity: str, unit: bool = True) -> str:
    """``150.2 +- 0.3 m``: an estimate and its standard deviation in the quantity's format."""
    if missing(value):
        return DASH
    if missing(sd):
        return number(value, quantity, unit)
    name = UNITS[quantity][0]
    text = f"{number(value, quantity)} +- {number(sd, quantity)}"
    return f"{text} {name}" if unit and name else text


def azimuth_units(deg: float, acp_per_turn: int) -> dict[str, float]:
    """An azimuth angle in degrees, millidegrees and ACPs (``acp_per_turn`` ACPs to 360 deg)."""
    return {"deg": deg, "mdeg": deg * 1000.0, "acp": deg * acp_per_turn / 360.0}


def utc(value) -> str:
    """A time as ``2026-03-01 00:00:18 UTC`` (to the second); ISO text and datetimes accepted."""
    if missing(value) or value == "":
        return DASH
    if isinstance(value, str):
        value = datetime.fromisoformat(value.replace("Z", "+00:00"))
    if value.tzinfo is None:
        value = value.replace(tzinfo=timezone.utc)
    return value.astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def drop_empty_columns(rows: list[dict], columns: list[tuple[str, str]]) -> list[tuple[str, str]]:
    """The columns (key, label) with at least one value that is not a dash."""
    def text(value):
        return value[0] if isinstance(value, tuple) else value

    return [(k, label) for k, label in columns if any(not missing(text(r.get(k))) and text(r.get(k)) != DASH for r in rows)]


def table(rows: list[dict], columns: list[tuple[str, str]], css: str = "", keep_empty: bool = False) -> str:
    """An HTML table of pre-formatted cells (strings; other values go through ``str``). Columns
    with nothing in them are left out unless ``keep_empty``; a cell may be (text, css class)."""
    if not keep_empty:
        columns = drop_empty_columns(rows, columns)
    head = "".join(f"<th>{html.escape(label)}</th>" for _, label in columns)
    body = []
    for row in rows:
        cells = []
        for key, _ in columns:
            value = row.get(key)
            klass = ""
            if isinstance(value, tuple):
                value, klass = value
            text = DASH if missing(value) else str(value)
            cells.append(f'<td class="{klass}">{html.escape(text)}</td>' if klass else f"<td>{html.escape(text)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f'<table class="{css}"><tr>{head}</tr>{"".join(body)}</table>'
