"""The report's reads from the warehouse: the input behind a version, the previous version of
the same algorithm, and the optional tables other parts of the pipeline may add.

Reads only (through ``Warehouse.query``); everything returned is a frame or a plain dict, and
the report modules draw and format it.
"""

from __future__ import annotations

import re
from datetime import datetime

import polars as pl

#: views the report reads when they exist (added by the bias-history work): a detected-changes
#: list on the first screen and a trend section
CHANGES_VIEW, HISTORY_VIEW = "bias_changes", "bias_history"
TIME_BIN_MINUTES = 10
N_TOP_REASONS = 5
DENSITY_SAMPLE = 30000


def has_view(con, name: str) -> bool:
    """Whether the open connection ``con`` defines a table or view ``name``."""
    return bool(con.execute("SELECT count(*) FROM information_schema.tables WHERE table_name = ?", [name]).fetchone()[0])


def optional_view(warehouse, name: str, algorithm: str | None = None) -> pl.DataFrame | None:
    """The rows of view ``name`` (those of ``algorithm`` where it has an algorithm column), or
    None where the warehouse has no such view."""
    with warehouse.connection() as con:
        if not has_view(con, name):
            return None
        columns = {r[0] for r in con.execute(
            "SELECT column_name FROM information_schema.columns WHERE table_name = ?", [name]).fetchall()}
        if algorithm is not None and "algorithm" in columns:
            return con.sql(f"SELECT * FROM {name} WHERE algorithm = ?", params=[algorithm]).pl()
        return con.sql(f"SELECT * FROM {name}").pl()


def input_summary(warehouse, time_from: datetime | None, time_to: datetime | None) -> dict:
    """The input behind a version: files (the manifest), plots read / accepted / rejected, the
    top reject reasons (numbers in a reason read as N: "duplicate of plot 123" counts as one),
    the time span and plots per radar in the version's window, plots per radar per time bin,
    and a sample of plot positions for the coverage map."""
    window, params, bin_minutes = "", [], TIME_BIN_MINUTES
    if time_from is not None and time_to is not None:
        window, params = "WHERE time >= ? AND time <= ?", [time_from, time_to]
        if (time_to - time_from).total_seconds() > 2 * 86400:
            bin_minutes = 60  # a few hundred bins at most over a rolling window of days
    with warehouse.connection() as con:  # one connection: each defines every view anew
        manifest = con.sql("SELECT * FROM manifest ORDER BY file_number").pl()
        reasons = con.sql(
            "SELECT regexp_replace(reason, '[0-9]+', 'N', 'g') AS reason, count(*) AS n FROM rejects "
            "GROUP BY 1 ORDER BY n DESC, reason LIMIT ?", params=[N_TOP_REASONS]).pl()
        per_radar = con.sql(
            f"SELECT radar, count(*) AS n_plots, min(time) AS time_from, max(time) AS time_to, "
            f"count(altitude_ft) AS n_with_altitude FROM plots {window} GROUP BY radar ORDER BY radar", params=params).pl()
        over_time = con.sql(
            f"SELECT radar, time_bucket(INTERVAL '{bin_minutes} minutes', time) AS bin_start, count(*) AS n "
            f"FROM plots {window} GROUP BY ALL ORDER BY radar, bin_start", params=params).pl()
        sample = con.sql(
            f"SELECT lat_deg, lon_deg FROM plots {window} USING SAMPLE reservoir({DENSITY_SAMPLE} ROWS) REPEATABLE (1)",
            params=params).pl()
    files = manifest.select("source", "size_bytes", "ingested_at", "n_read", "n_accepted", "n_rejected").to_dicts()
    return {
        "files": files,
        "n_files": manifest.height,
        "n_read": int(manifest["n_read"].sum()) if manifest.height else 0,
        "n_accepted": int(manifest["n_accepted"].sum()) if manifest.height else 0,
        "n_rejected": int(manifest["n_rejected"].sum()) if manifest.height else 0,
        "top_reject_reasons": reasons.to_dicts(),
        "per_radar": per_radar.to_dicts(),
        "over_time": over_time,
        "sample": sample,
        "bin_minutes": bin_minutes,
    }


def previous_version(catalog: list[dict], version: int, algorithm: str) -> dict | None:
    """The catalog row of the newest version of ``algorithm`` published before ``version``."""
    earlier = [r for r in catalog if r["algorithm"] == algorithm and r["version"] < version]
    return max(earlier, key=lambda r: r["version"]) if earlier else None


def down_weighted(warnings: list[str]) -> tuple[int, int] | None:
    """(down-weighted, of) encounters from a version's warnings, or None when none was."""
    for w in warnings:
        m = re.search(r"(\d+) of (\d+) encounters down-weighted", w)
        if m:
            return int(m.group(1)), int(m.group(2))
    return None
