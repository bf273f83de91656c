"""The order of the SQL stages, from the files' own headers (as dbt derives it from ``ref()``).

Every ``sql/<name>.sql`` opens with a header comment; two of its lines are read here:

    -- Inputs: tracks, track_plots.            the tables the stage reads (a remark in
                                               parentheses is ignored)
    -- Parameters:                             then one line per parameter,
    --   gap_limit_s  what it is ...           ``--`` + 3 spaces + name(s) + 2 spaces + text
    --                more text ...            (deeper lines continue the text); or
    -- Parameters: none.

An input that is another file's stage is a dependency; the sources (``SOURCES``, the
ingested plots) are read as they are. The stages run in dependency order, ties by name.
"""

from __future__ import annotations

import graphlib
import re
from dataclasses import dataclass
from pathlib import Path

SOURCES = frozenset({"plots"})  # tables a stage may read that no stage makes

_NAME = r"[a-z_][a-z0-9_]*"
_PARAMETER_LINE = re.compile(rf"^--   ({_NAME}(?:, {_NAME})*)(?:\s{{2,}}|$)")
_CONTINUATION = re.compile(r"^--\s{4,}\S")


class StageOrderError(ValueError):
    """SQL stage headers that give no order: a missing header, an unknown input or a cycle."""


@dataclass(frozen=True)
class StageHeader:
    """What a stage file's header declares: its name (the file's), inputs and parameter names."""

    name: str
    path: Path
    inputs: tuple[str, ...]
    parameters: tuple[str, ...]


def read_header(path: Path) -> StageHeader:
    """The header of one stage file; a StageOrderError if it lacks its ``-- Inputs:`` line."""
    lines = []
    for line in Path(path).read_text().splitlines():
        if not line.startswith("--"):
            break
        lines.append(line.rstrip())
    inputs = next((line.split(":", 1)[1] for line in lines if line.startswith("-- Inputs:")), None)
    if inputs is None:
        raise StageOrderError(f"{path}: the header has no '-- Inputs:' line naming the tables the stage reads")
    names = [n.strip() for n in re.sub(r"\([^)]*\)", "", inputs).strip().rstrip(".").split(",")]
    return StageHeader(Path(path).stem, Path(path), tuple(n for n in names if n), _parameters(lines))


def _parameters(lines: list[str]) -> tuple[str, ...]:
    """The parameter names listed under ``-- Parameters:`` (none when the section is missing)."""
    start = next((k for k, line in enumerate(lines) if line.startswith("-- Parameters:")), None)
    if start is None:
        return ()
    names: list[str] = []
    for line in lines[start + 1:]:
        match = _PARAMETER_LINE.match(line)
        if match:
            names += match.group(1).split(", ")
        elif not _CONTINUATION.match(line):
            break
    return tuple(names)


def stage_order(sql_dir: Path, sources: frozenset[str] = SOURCES) -> list[StageHeader]:
    """The stage files of ``sql_dir`` (``*.sql``) in an order that builds every input before its readers.

    Raises StageOrderError naming the file for an input that is neither a stage nor a source,
    and naming the stages of a cycle."""
    headers = {h.name: h for h in (read_header(p) for p in sorted(Path(sql_dir).glob("*.sql")))}
    graph: dict[str, set[str]] = {}
    for header in headers.values():
        unknown = [n for n in header.inputs if n not in headers and n not in sources]
        if unknown:
            raise StageOrderError(
                f"{header.path}: input {', '.join(unknown)} is neither a stage in {sql_dir} nor a source "
                f"({', '.join(sorted(sources))})"
            )
        graph[header.name] = {n for n in header.inputs if n in headers}
    sorter = graphlib.TopologicalSorter(graph)
    try:
        sorter.prepare()
    except graphlib.CycleError as exc:
        raise StageOrderError(f"the stages in {sql_dir} read each other in a cycle: {' -> '.join(exc.args[1])}") from None
    order: list[StageHeader] = []
    while sorter.is_active():
        ready = sorted(sorter.get_ready())
        order += [headers[n] for n in ready]
        sorter.done(*ready)
    return order
