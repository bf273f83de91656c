"""ASTERIX recording formats: which one a file is, recognised from its content, and where
its data blocks sit.

Recorders wrap ASTERIX data blocks in frames of their own. The layouts below are the
ones the open decoders read (Croatia Control's asterix / asterix_decoder, OpenATS
jASTERIX); each is a *framing*: a file header to skip (maybe none) and a frame that
carries one or more whole data blocks.

| format | file header | frame | time stamp |
|---|---|---|---|
| ``raw`` | none | the data blocks back to back | none |
| ``gps`` | 2200 bytes (0xCD padding), optional | one data block, then a 10-byte trailer | trailer bytes 6-8: time of day, 1/128 s |
| ``final`` (also IOSS) | none | 8-byte header (byte count of the whole frame, board, line, recording day, time), data blocks, 4 padding bytes | header bytes 5-7: time of day, 10 ms |
| ``ioss-seq`` | none | as ``final`` with a 4-byte sequence number after the byte count (12-byte header) | header bytes 9-11: time of day, 10 ms |
| ``oradis`` | none | 6-byte header (byte count of the whole frame, 4-byte time), data blocks | not used: its unit is not public |
| ``hdlc`` | none | 0x01 0x03 (address, control), data blocks, 2-byte FCS (CRC-16/X.25) | none |
| ``rff`` | 128 bytes | 4-byte relative time (ms), 2-byte little-endian length, data blocks | not used |

Recognising: each framing is walked from its start for up to ``_SNIFF_FRAMES`` frames;
the one that walks furthest (then: to the end of the file) wins (ties: the order above), so a file is never judged by
its first bytes alone (a GPS file starts with 2200 bytes of 0xCD). When no framing
walks from the start, the first 64 KiB are searched for an offset from which one
walks (padding or an unknown header before the first frame). Pure: bytes in, offsets out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

GPS_HEADER = 2200
GPS_TRAILER = 10
RFF_HEADER = 128
_SNIFF_FRAMES = 8
_SEARCH_BYTES = 1 << 16

FORMAT_NAMES = {
    "raw": "raw data blocks",
    "gps": "GPS (2200-byte header, 10-byte trailer after each block; header optional)",
    "final": "FINAL / IOSS (8-byte frame header, 4-byte padding)",
    "ioss-seq": "IOSS with sequence numbers (12-byte frame header, 4-byte padding)",
    "oradis": "ORADIS (6-byte frame header)",
    "hdlc": "HDLC (0x01 0x03, blocks, CRC-16 FCS)",
    "rff": "RFF (128-byte header, 6-byte frame header)",
}
TRIED = "pcap, pcapng, " + ", ".join(FORMAT_NAMES.values())


@dataclass
class Framed:
    """A wrapped recording's payloads (runs of whole data blocks) in file order: offset and
    length into the file, and the recorder's time of day (s, NaN where it has none);
    ``rejects``: (byte offset, reason) of the pieces that are no frame."""

    format: str
    start: int
    offsets: list[int] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    tod_s: list[float] = field(default_factory=list)
    rejects: list[tuple[int, str]] = field(default_factory=list)

    def payloads(self) -> list[tuple[int, int]]:
        return list(zip(self.offsets, self.lengths))


class NotRecognised(ValueError):
    """Bytes that no framing reads."""


# --- one frame at p: (payload offset, payload length, next frame, time of day) or None ------------------

def _u16(buf, p: int) -> int:
    return (buf[p] << 8) | buf[p + 1]


def _u24(buf, p: int) -> int:
    return (buf[p] << 16) | (buf[p + 1] << 8) | buf[p + 2]


def _blocks_fill(buf, s: int, e: int) -> bool:
    """``buf[s:e]`` is one or more data blocks back to back (category > 0, length >= 4)."""
    if e - s < 4:
        return False
    p = s
    while p < e:
        if e - p < 4 or buf[p] == 0:
            return False
        length = _u16(buf, p + 1)
        if length < 4 or p + length > e:
            return False
        p += length
    return True


_NAN = float("nan")


def _raw(buf, p: int, end: int):
    if end - p < 4 or buf[p] == 0:
        return None
    length = _u16(buf, p + 1)
    if length < 4 or p + length > end:
        return None
    return p, length, p + length, _NAN


def _gps(buf, p: int, end: int):
    block = _raw(buf, p, end)
    if block is None or block[2] + GPS_TRAILER > end:
        return None
    tod = _u24(buf, block[2] + 6) / 128.0
    if tod >= 86400.0:
        return None
    return p, block[1], block[2] + GPS_TRAILER, tod


def _final_like(header: int, tod_at: int):
    def step(buf, p: int, end: int):
        if end - p < header + 8:
            return None
        length = _u16(buf, p)
        if length < header + 8 or p + length > end or not _blocks_fill(buf, p + header, p + length - 4):
            return None
        tod = _u24(buf, p + tod_at) * 0.01
        return p + header, length - header - 4, p + length, tod if tod < 86400.0 else _NAN
    return step


def _oradis(buf, p: int, end: int):
    if end - p < 10:
        return None
    length = _u16(buf, p)
    if length < 10 or p + length > end or not _blocks_fill(buf, p + 6, p + length):
        return None
    return p + 6, length - 6, p + length, _NAN


def _rff(buf, p: int, end: int):
    if end - p < 10:
        return None
    length = buf[p + 4] | (buf[p + 5] << 8)
    if length < 4 or p + 6 + length > end or not _blocks_fill(buf, p + 6, p + 6 + length):
        return None
    return p + 6, length, p + 6 + length, _NAN


def _fcs_table() -> list[int]:
    table = []
    for byte in range(256):
        v = byte
        for _ in range(8):
            v = (v >> 1) ^ 0x8408 if v & 1 else v >> 1
        table.append(v)
    return table


_FCS = _fcs_table()
_FCS_GOOD = 0xF0B8


def hdlc_fcs(data: bytes) -> int:
    """The HDLC frame check sequence (CRC-16/X.25) of ``data``: append it little-endian."""
    fcs = 0xFFFF
    for b in data:
        fcs = (fcs >> 8) ^ _FCS[(fcs ^ b) & 0xFF]
    return fcs ^ 0xFFFF


def _hdlc(buf, p: int, end: int):
    """0x01 0x03, data blocks, FCS: the frame ends after the first block whose next two bytes
    make the check sequence good (the recorder strips the 0x7E flags)."""
    if end - p < 10 or buf[p] != 0x01 or buf[p + 1] != 0x03:
        return None
    q = p + 2
    fcs = 0xFFFF
    for b in buf[p:q]:
        fcs = (fcs >> 8) ^ _FCS[(fcs ^ b) & 0xFF]
    while q + 4 <= end and buf[q] != 0:
        length = _u16(buf, q + 1)
        if length < 4 or q + length + 2 > end:
            return None
        for b in buf[q:q + length]:
            fcs = (fcs >> 8) ^ _FCS[(fcs ^ b) & 0xFF]
        q += length
        check = fcs
        for b in buf[q:q + 2]:
            check = (check >> 8) ^ _FCS[(check ^ b) & 0xFF]
        if check == _FCS_GOOD:
            return p + 2, q - p - 2, q + 2, _NAN
    return None


FRAMINGS = {
    "raw": _raw, "gps": _gps, "final": _final_like(8, 5), "ioss-seq": _final_like(12, 9),
    "oradis": _oradis, "hdlc": _hdlc, "rff": _rff,
}
_STARTS = {"gps": (0, GPS_HEADER), "rff": (RFF_HEADER,)}


def _walk(buf, fmt: str, p: int, end: int, limit: int) -> tuple[int, bool]:
    """How many frames follow each other from p (at most ``limit``), and whether they reach the end."""
    step, n = FRAMINGS[fmt], 0
    while n < limit and p < end:
        got = step(buf, p, end)
        if got is None:
            return n, False
        n, p = n + 1, got[2]
    return n, p >= end


def recognise(buf) -> tuple[str, int]:
    """(format, offset of its first frame) of a recording that is not a capture.

    Raises NotRecognised, saying what was tried, when no framing reads the bytes."""
    end = len(buf)
    if end == 0:
        return "raw", 0
    best = None
    for fmt in FRAMINGS:
        for start in _STARTS.get(fmt, (0,)):
            if start >= end:
                continue
            n, to_end = _walk(buf, fmt, start, end, _SNIFF_FRAMES)
            enough = n >= 2 or to_end or (fmt == "raw" and n == 1 and buf[0] in (21, 34, 48))
            if n and enough and (best is None or (n, to_end) > best[0]):
                best = ((n, to_end), fmt, start)
    if best is not None:
        return best[1], best[2]
    for start in range(1, min(end, _SEARCH_BYTES)):  # padding or an unknown header before the first frame
        if buf[start] == buf[start - 1] and buf[start] in (0x00, 0xCD, 0xFF):
            continue
        for fmt in FRAMINGS:
            n, to_end = _walk(buf, fmt, start, end, 3)
            if n >= 3 or (n and to_end):
                return fmt, start
    raise NotRecognised(f"not a recognised ASTERIX recording format (tried: {TRIED})")


def frames(buf, fmt: str, start: int) -> Framed:
    """Every frame of a ``fmt`` recording from ``start``: its payload and time. Bytes that are no
    frame are one reject per piece, skipped to the next offset where two frames follow each
    other (or one ends the file): constant work per byte."""
    out = Framed(fmt, start)
    step, end, name = FRAMINGS[fmt], len(buf), fmt.upper()
    if start and not (fmt == "gps" and start == GPS_HEADER or fmt == "rff" and start == RFF_HEADER):
        out.rejects.append((0, f"{start} byte(s) before the first {name} frame are no frame (padding or an unknown header)"))
    p = start
    while p < end:
        got = step(buf, p, end)
        if got is not None:
            out.offsets.append(got[0])
            out.lengths.append(got[1])
            out.tod_s.append(got[3])
            p = got[2]
            continue
        q = p + 1
        while q < end:
            nxt = step(buf, q, end)
            if nxt is not None and (nxt[2] >= end or step(buf, nxt[2], end) is not None):
                break
            q += 1
        what = f"{end - p} byte(s) left over after the last {name} frame" if q >= end else f"no {name} frame"
        out.rejects.append((p, f"{what}; {q - p} byte(s) skipped" + ("" if q >= end else " to the next frame")))
        p = q
    return out


# --- writers (for simulated data and tests) ---------------------------------------------------------------

def split_blocks(data: bytes) -> list[bytes]:
    """Raw data blocks back to back, one by one."""
    out, p = [], 0
    while p + 3 <= len(data):
        length = _u16(data, p + 1)
        out.append(data[p:p + length])
        p += length
    return out


def wrap(blocks: list[bytes], fmt: str, tod_s: list[float] | None = None, header: bool = True) -> bytes:
    """The blocks as a ``fmt`` recording, one block a frame (time of day per block, s)."""
    tod_s = tod_s if tod_s is not None else [0.0] * len(blocks)
    out = bytearray()
    if fmt == "gps" and header:
        out += b"\xcd" * GPS_HEADER
    if fmt == "rff":
        out += b"2026-03-01 00:00:00 ".ljust(20) + b"2026-03-01 23:59:59 ".ljust(20) + bytes(88)
    for k, (block, t) in enumerate(zip(blocks, tod_s)):
        if fmt == "raw":
            out += block
        elif fmt == "gps":
            out += block + b"\x11\xd2\x8f\x0a\x00\x00" + int(round(t * 128)).to_bytes(3, "big") + b"\x00"
        elif fmt in ("final", "ioss-seq"):
            head = k.to_bytes(4, "big") if fmt == "ioss-seq" else b""
            length = 2 + len(head) + 6 + len(block) + 4
            out += length.to_bytes(2, "big") + head + bytes((0, 1, 1)) + int(round(t * 100)).to_bytes(3, "big")
            out += block + b"\xa5\xa5\xa5\xa5"
        elif fmt == "oradis":
            out += (len(block) + 6).to_bytes(2, "big") + int(round(t * 1000)).to_bytes(4, "big") + block
        elif fmt == "hdlc":
            body = b"\x01\x03" + block
            out += body + hdlc_fcs(body).to_bytes(2, "little")
        elif fmt == "rff":
            out += int(round(t * 1000)).to_bytes(4, "big") + len(block).to_bytes(2, "little") + block
        else:
            raise ValueError(f"unknown recording format {fmt!r} (one of {', '.join(FRAMINGS)})")
    return bytes(out)
