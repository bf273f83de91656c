"""Reading raw plot logs as text columns, ready for validation: CSV and Parquet (contract
section 2) and ASTERIX (raw data blocks, recorders' wrappers, pcap, pcapng; see
``pipeline.formats.recordings`` and ``pipeline.formats.asterix_input``).

Every column is read as text so that a bad value becomes a reject with its reason,
not a parse error for the whole file. Mode 3/A codes keep their leading zeros. The
format is recognised from the content; the extension only selects files in folders.
"""

from __future__ import annotations

import codecs
import contextlib
import csv
import gzip
import io
import itertools
import mmap
import hashlib
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.formats import asterix_input, recordings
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


SNIFF_BYTES = 1 << 16


def is_binary(head: bytes) -> bool:
    """Control bytes other than tab, newline and carriage return: not text (an ASTERIX length's
    high byte, a capture's header, a recorder's padding all have them)."""
    return any(b < 9 or 13 < b < 32 or b == 127 for b in head)


def text_encoding(head: bytes) -> str:
    """The encoding of text starting with ``head``: "utf-16-le" / "utf-16-be" by their byte-order
    mark, or without one when the first 256 bytes are ASCII text with a NUL beside every
    character (what a spreadsheet's "Unicode text" writes); "utf-8-sig" with the UTF-8 mark;
    else "utf-8"."""
    if head[:3] == codecs.BOM_UTF8:
        return "utf-8-sig"
    if head[:2] in (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE):
        return "utf-16"
    sample = head[: min(len(head), 256) // 2 * 2]
    if len(sample) >= 4:
        even, odd = sample[0::2], sample[1::2]
        if not any(odd) and _ascii_text(even):
            return "utf-16-le"
        if not any(even) and _ascii_text(odd):
            return "utf-16-be"
    return "utf-8"


def _ascii_text(data: bytes) -> bool:
    return all(32 <= c < 127 or c in (9, 10, 13) for c in data)


def sniff(head: bytes, path: Path) -> str:
    """The format from the first ``SNIFF_BYTES`` bytes: Parquet or gzip magic; UTF-16 text is
    CSV; binary (control bytes) is ASTERIX, whose recording format
    ``pipeline.formats.recordings`` then recognises (a binary file is never read as CSV); text
    is CSV. An empty file takes its name's format."""
    if head[:4] == b"PAR1":
        return "parquet"
    if head[:2] == b"\x1f\x8b":
        return "csv"
    if text_encoding(head).startswith("utf-16"):
        return "csv"
    by_name = kind_of(path)
    if not head:
        return by_name or "csv"
    if is_binary(head):
        return "parquet" if by_name == "parquet" else "asterix"
    return "parquet" if by_name == "parquet" else "csv"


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
        head = fh.read(SNIFF_BYTES)
        digest.update(head)
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return RawFile(path, digest.hexdigest(), path.stat().st_size, sniff(head, path))


def _asterix_batches(raw: RawFile, sites: list[Site], config: IngestConfig, batch_bytes: int) -> Iterator[Batch]:
    """An ASTERIX file (raw data blocks or a capture), mapped into memory and decoded a
    window at a time; see ``pipeline.formats.asterix_input``."""
    if raw.size_bytes >= MAX_ASTERIX_BYTES:
        raise RawLogError(f"{raw.path} is {raw.size_bytes / 2**30:.1f} GiB: split ASTERIX files below 4 GiB")
    try:
        fh = open(raw.path, "rb")
    except OSError as exc:
        raise RawLogError(f"cannot read {raw.path}: {exc}") from None
    with fh, (mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if raw.size_bytes else contextlib.nullcontext(b"")) as data:
        try:
            for read in asterix_input.iter_asterix(data, raw.path.name, sites, config, batch_bytes):
                yield Batch(read.text, read.rejects, read.service, tuple(read.notes), read.adsb)
        except recordings.NotRecognised as exc:
            raise RawLogError(f"{raw.path.name}: {exc}") from None


@dataclass
class Batch:
    """A run of consecutive rows of one file, as text columns with ``location``; for ASTERIX
    also the rejects found while decoding, the CAT034 service messages and advisory notes."""

    text: pl.DataFrame
    rejects: pl.DataFrame | None = None
    service: pl.DataFrame | None = None
    notes: tuple[str, ...] = ()
    adsb: pl.DataFrame | None = None  # ASTERIX CAT021 reports
    n_blank: int = 0  # CSV: blank lines skipped (not rows: neither accepted nor rejected)
    columns: tuple[str, ...] = ()  # CSV and Parquet: the file's column names as given


def iter_batches(raw: RawFile, sites: list[Site], config: IngestConfig, batch_bytes: int = 64 << 20) -> Iterator[Batch]:
    """The file's rows, about ``batch_bytes`` of input at a time, so that a file of any size
    is read in bounded memory (ASTERIX: a quarter of that, as a decoded record takes more).

    Raises RawLogError when the file cannot be read; if that happens after some batches,
    the error says from which row on (``CutShort``)."""
    if raw.kind == "asterix":
        yield from _asterix_batches(raw, sites, config, batch_bytes // 4)  # a record takes ~1.5 KB to map
    elif raw.kind == "parquet":
        yield from _parquet_batches(raw)
    else:
        yield from _csv_batches(raw, batch_bytes)


class CutShort(RawLogError):
    """A file that could be read up to ``location`` only."""

    def __init__(self, message: str, location: str):
        super().__init__(message)
        self.location = location


def _text_blocks(fh, batch_bytes: int, encoding: str) -> Iterator[bytes]:
    """The file's text as UTF-8 blocks of about ``batch_bytes``, without a byte-order mark.

    UTF-8 input passes through as bytes (a byte that is not UTF-8 becomes a reject of its
    row later); UTF-16 is decoded incrementally (a file that is not valid UTF-16 is
    unreadable)."""
    if encoding.startswith("utf-16"):
        decoder = codecs.getincrementaldecoder(encoding)()
        for block in iter(lambda: fh.read(batch_bytes), b""):
            try:
                yield decoder.decode(block).encode("utf-8")
            except UnicodeDecodeError as exc:
                raise RawLogError(f"the file looks like {encoding.upper()} text but is not: {exc.reason}") from None
        try:
            tail = decoder.decode(b"", final=True)
        except UnicodeDecodeError as exc:
            raise RawLogError(f"the file looks like {encoding.upper()} text but is not: {exc.reason}") from None
        if tail:
            yield tail.encode("utf-8")
        return
    first = True
    for block in iter(lambda: fh.read(batch_bytes), b""):
        if first and block.startswith(codecs.BOM_UTF8):
            block = block[len(codecs.BOM_UTF8):]
        first = False
        yield block


def _lf_lines(blocks: Iterator[bytes]) -> Iterator[bytes]:
    """Blocks with every line end (CR LF, LF, or CR alone: old Mac files) made LF, a CR at a
    block's end held back until the next block says whether an LF follows it."""
    held = b""
    for block in blocks:
        data = held + block
        held = b""
        if data.endswith(b"\r"):
            data, held = data[:-1], b"\r"
        if b"\r" in data:
            data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        if data:
            yield data
    if held:
        yield b"\n"


def _rechunk(blocks: Iterator[bytes], size: int) -> Iterator[bytes]:
    """The same bytes in blocks of exactly ``size`` (the last one shorter): the rows after the
    header are cut where a plain read of ``size`` bytes would cut them, whatever came before."""
    buffer = bytearray()
    for block in blocks:
        buffer += block
        while len(buffer) >= size:
            yield bytes(buffer[:size])
            del buffer[:size]
    if buffer:
        yield bytes(buffer)


def header_names(line: bytes) -> list[str]:
    """The column names of a CSV header line, stripped of spaces; a RawLogError for a name
    given twice (which of the two columns holds the values is not knowable)."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError:
        raise RawLogError("the header line is not UTF-8 text (save the file as UTF-8 or UTF-16)") from None
    names = [n.strip() for n in next(csv.reader([text]), [])]
    seen, twice = set(), []
    for name in names:
        if name and name in seen and name not in twice:
            twice.append(name)
        seen.add(name)
    if twice:
        raise RawLogError(f"column(s) {', '.join(twice)} appear more than once in the header: keep one of each")
    return names


def _header_line(names: list[str]) -> bytes:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow(names)
    return buffer.getvalue().encode("utf-8")


def _csv_batches(raw: RawFile, batch_bytes: int) -> Iterator[Batch]:
    """CSV read by blocks cut at line ends outside quotes; each block parsed with the header.

    Any line end (LF, CR LF, CR), UTF-8 with or without a byte-order mark, UTF-16; header
    names stripped of spaces; blank lines skipped and counted (``Batch.n_blank``)."""
    next_line = 2  # the header is line 1
    try:
        fh = gzip.open(raw.path, "rb") if raw.path.name.lower().endswith(".gz") else open(raw.path, "rb")
    except OSError as exc:
        raise RawLogError(f"cannot read {raw.path}: {exc}") from None
    with fh:
        try:
            head = fh.peek(SNIFF_BYTES)[:SNIFF_BYTES] if hasattr(fh, "peek") else b""
            blocks = _lf_lines(_text_blocks(fh, batch_bytes, text_encoding(head)))
            carry = b""
            header = None
            while header is None:  # the header: the first line
                block = next(blocks, b"")
                carry += block
                if b"\n" in carry or not block:
                    line, _, carry = carry.partition(b"\n")
                    header = line
            names = header_names(header)
            if not header.strip():
                yield Batch(pl.DataFrame({"location": pl.Series([], dtype=pl.Utf8)}))
                return
            header = _header_line(names)
            blocks, carry = _rechunk(itertools.chain([carry], blocks), batch_bytes), b""
            while True:
                block = next(blocks, b"")
                data, carry = carry + block, b""
                if block:
                    cut = _last_line_end(data)
                    if cut < 0:
                        carry = data
                        continue
                    data, carry = data[:cut + 1], data[cut + 1:]
                if data.strip(b"\n"):
                    batch = _parse_csv(header + data, raw, next_line)
                    batch.columns = tuple(names)
                    next_line += batch.text.height + batch.n_blank + (batch.rejects.height if batch.rejects is not None else 0)
                    yield batch
                elif data:
                    next_line += data.count(b"\n")
                if not block:
                    return
        except (OSError, EOFError, gzip.BadGzipFile, zlib.error) as exc:
            if next_line == 2:
                raise RawLogError(f"cannot read {raw.path}: {exc}") from None
            raise CutShort(f"cannot read {raw.path} after line {next_line - 1}: {exc}", f"line {next_line}+") from None


def _last_line_end(data: bytes) -> int:
    """The last newline of ``data`` outside a quoted field (quotes balanced before it), or -1."""
    cut = data.rfind(b"\n")
    while cut >= 0 and data.count(b'"', 0, cut) % 2:
        cut = data.rfind(b"\n", 0, cut)
    return cut


def _blank(frame: pl.DataFrame) -> pl.Series:
    """Rows whose every field is empty or spaces: what a blank line parses to (the fields after
    the first are null: checked first, on the null masks alone)."""
    cols = [c for c in frame.columns if c != "location"]
    if not cols:
        return pl.Series([False] * frame.height)
    first = pl.col(cols[0]).is_null() | (pl.col(cols[0]).str.strip_chars() == "")
    if len(cols) == 1:
        return frame.select(first.alias("b"))["b"]
    rest = frame.select(pl.all_horizontal([pl.col(c).is_null() for c in cols[1:]]).alias("b"))["b"]
    if not rest.any():
        return rest
    return frame.select((pl.Series(rest) & first).alias("b"))["b"]


def _parse_csv(data: bytes, raw: RawFile, first_line: int) -> Batch:
    """One block (header first) as text columns. A block polars cannot parse (a row with
    too many or too few fields, bytes that are not UTF-8) is read again row by row with
    the csv module, and each such row becomes a reject. Blank lines are dropped and counted."""
    try:
        frame = pl.read_csv(data, infer_schema=False, truncate_ragged_lines=False)
    except (pl.exceptions.PolarsError, UnicodeDecodeError):
        return _parse_csv_rows(data, first_line)
    frame = frame.with_columns(pl.format("line {}", pl.int_range(first_line, first_line + pl.len())).alias("location"))
    blank = _blank(frame)
    n_blank = int(blank.sum())
    if n_blank:
        frame = frame.filter(~blank)
    return Batch(frame, n_blank=n_blank)


def _parse_csv_rows(data: bytes, first_line: int) -> Batch:
    lines = data.split(b"\n")
    header = next(csv.reader([lines[0].decode("utf-8", "replace")]))
    good, bad = [], []
    row_number = first_line
    n_blank = 0
    pending = b""
    for line in lines[1:]:
        pending += line
        if pending.count(b'"') % 2:  # a quoted field goes on over the newline
            pending += b"\n"
            continue
        text, pending = pending, b""
        location = f"line {row_number}"
        row_number += 1
        if not text.strip() or not text.replace(b",", b"").strip():
            n_blank += 1
            continue
        try:
            fields = next(csv.reader([text.decode("utf-8")]))
        except UnicodeDecodeError:
            bad.append((location, "not UTF-8 text", text[:200].decode("utf-8", "replace")))
            continue
        if len(fields) != len(header):
            bad.append((location, f"{len(fields)} fields where the header has {len(header)}", text[:200].decode()))
            continue
        good.append([location, *fields])
    if data.endswith(b"\n"):  # the split's empty piece after the last line end is not a line
        row_number -= 1
        n_blank -= 1
    frame = pl.DataFrame(good, schema=["location", *header], orient="row") if good else pl.DataFrame(
        schema={"location": pl.Utf8, **{h: pl.Utf8 for h in header}}
    )
    rejects = pl.DataFrame(bad, schema={"location": pl.Utf8, "reason": pl.Utf8, "raw": pl.Utf8}, orient="row")
    rejects = rejects.with_columns(pl.struct(line=pl.col("raw")).struct.json_encode().alias("raw"))
    return Batch(frame.select([*header, "location"]), rejects if rejects.height else None, n_blank=n_blank)


def _parquet_batches(raw: RawFile, batch_rows: int = 500_000) -> Iterator[Batch]:
    start = 0
    try:
        file = pq.ParquetFile(raw.path)
        for record_batch in file.iter_batches(batch_size=batch_rows):
            frame = pl.from_arrow(record_batch)
            frame = frame.with_columns(
                [
                    (pl.col(c).dt.epoch("us") / 1e6).cast(pl.Utf8)
                    if isinstance(dtype, pl.Datetime)
                    else pl.col(c).cast(pl.Utf8)
                    for c, dtype in frame.schema.items()
                ]
            )
            yield Batch(frame.with_columns(pl.format("row {}", pl.int_range(start, start + pl.len())).alias("location")))
            start += frame.height
    except (OSError, pa.ArrowException, pl.exceptions.PolarsError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if start:
            raise CutShort(f"cannot read {raw.path} after row {start - 1}: {first}", f"row {start}+") from None
        raise RawLogError(f"cannot parse {raw.path}: {first}") from None
    if start == 0:
        yield Batch(pl.DataFrame({"location": pl.Series([], dtype=pl.Utf8)}))
