"""Reading raw plot logs as text columns, ready for validation: CSV and Parquet (contract
section 2) and ASTERIX (raw data blocks, pcap, pcapng; see ``pipeline.asterix_input``).

Every column is read as text so that a bad value becomes a reject with its reason,
not a parse error for the whole file. Mode 3/A codes keep their leading zeros. The
format is recognised from the content; the extension only selects files in folders.
"""

from __future__ import annotations

import gzip
import hashlib
from dataclasses import dataclass
from pathlib import Path

import polars as pl

from pipeline import asterix_input
from pipeline.config import IngestConfig
from pipeline.sites import Site


class RawLogError(ValueError):
    """A whole file that cannot be read; the message says why."""


@dataclass(frozen=True)
class RawFile:
    path: Path
    sha256: str
    size_bytes: int
    kind: str  # "csv", "parquet" or "asterix"

    @property
    def location_unit(self) -> str:
        """How a row's location is given: 'line N', 'row N' or 'byte N'."""
        return {"csv": "line", "parquet": "row", "asterix": "byte"}[self.kind]


ASTERIX_SUFFIXES = (".ast", ".asterix", ".raw", ".pcap", ".pcapng", ".cap")
MAX_ASTERIX_BYTES = 1 << 32  # plot ids keep the byte offset in 32 bits


def kind_of(path: Path) -> str | None:
    """The format a file's name suggests (used to pick files in folders)."""
    name = path.name.lower()
    if name.endswith(".csv") or name.endswith(".csv.gz"):
        return "csv"
    if name.endswith(".parquet"):
        return "parquet"
    if name.endswith(ASTERIX_SUFFIXES):
        return "asterix"
    return None


def sniff(head: bytes, path: Path) -> str:
    """The format from the first bytes: Parquet or gzip magic, a capture, binary that starts
    with a CAT034/CAT048 block header (text has no control bytes); else the extension's
    format, text being CSV."""
    if head[:4] == b"PAR1":
        return "parquet"
    if head[:2] == b"\x1f\x8b":
        return "csv"
    binary = any(b < 9 or 13 < b < 32 or b >= 127 for b in head)
    by_name = kind_of(path)
    if asterix_input.looks_like_asterix(head) and binary or by_name == "asterix" and (binary or not head):
        return "asterix"
    return by_name if by_name == "parquet" else "csv"


def discover(paths: list[str | Path], exclude: Path | None = None) -> tuple[list[Path], list[Path]]:
    """Files to ingest (folders searched recursively), and files skipped (format, or inside ``exclude``)."""
    found, skipped = [], []
    exclude = exclude.resolve() if exclude is not None else None
    for given in paths:
        p = Path(given)
        if not p.exists():
            raise RawLogError(f"{p} does not exist")
        candidates = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
        for q in candidates:
            if q.name.startswith("."):
                continue
            if exclude is not None and q.resolve().is_relative_to(exclude):
                skipped.append(q)
                continue
            (found if kind_of(q) or not p.is_dir() else skipped).append(q)
    unique = list(dict.fromkeys(q.resolve() for q in found))
    return unique, skipped


def describe(path: Path) -> RawFile:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        head = fh.read(16)
        digest.update(head)
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return RawFile(path, digest.hexdigest(), path.stat().st_size, sniff(head, path))


def read_asterix(raw: RawFile, sites: list[Site], config: IngestConfig) -> asterix_input.AsterixRead:
    """An ASTERIX file (raw data blocks or a capture) decoded; see ``pipeline.asterix_input``."""
    if raw.size_bytes >= MAX_ASTERIX_BYTES:
        raise RawLogError(f"{raw.path} is {raw.size_bytes / 2**30:.1f} GiB: split ASTERIX files below 4 GiB")
    try:
        data = raw.path.read_bytes()
    except OSError as exc:
        raise RawLogError(f"cannot read {raw.path}: {exc}") from None
    return asterix_input.read_asterix(data, raw.path.name, sites, config)


def read_text_columns(raw: RawFile) -> pl.DataFrame:
    """All columns as text, with the row's location ('line N' or 'row N')."""
    try:
        if raw.kind == "csv":
            if raw.path.name.lower().endswith(".gz"):
                with gzip.open(raw.path, "rb") as fh:
                    data = fh.read()
            else:
                data = raw.path.read_bytes()
            if not data.strip():
                return pl.DataFrame({"location": pl.Series([], dtype=pl.Utf8)})
            frame = pl.read_csv(data, infer_schema=False, truncate_ragged_lines=False)
            location = pl.format("line {}", pl.int_range(2, pl.len() + 2))
        else:
            frame = pl.read_parquet(raw.path)
            frame = frame.with_columns(
                [
                    (pl.col(c).dt.epoch("us") / 1e6).cast(pl.Utf8)
                    if isinstance(dtype, pl.Datetime)
                    else pl.col(c).cast(pl.Utf8)
                    for c, dtype in frame.schema.items()
                ]
            )
            location = pl.format("row {}", pl.int_range(0, pl.len()))
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise RawLogError(f"cannot read {raw.path}: {exc}") from None
    except (pl.exceptions.PolarsError, UnicodeDecodeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise RawLogError(f"cannot parse {raw.path}: {first}") from None
    return frame.with_columns(location.alias("location"))
