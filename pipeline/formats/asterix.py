"""EUROCONTROL ASTERIX: CAT048 (monoradar target reports) and CAT034 (monoradar service
messages), decoded from bytes into columns; and a CAT048 encoder for simulated data.

Written by hand, not taken from a library: the maintained decoders on PyPI
decode every item of every category into a dict per record (asterix_decoder, the
C++ decoder, 37k-56k records/s through its Python binding here, 10k-17k on inputs
of 10k-40k records; asterix4py is pure Python, not measured) and do not report
where a bad block sits. We need a dozen fields at
100k+ records/s, every bad piece with its byte offset, and resynchronisation after
garbage. So the per-record work is the least it can be: one pass over the FSPEC and
item lengths in Python (with a plan cached per FSPEC), recording the byte offset of
each wanted item; every field is then read for all records at once with numpy.

Items follow the standard UAPs: CAT048 edition 1.21+ (I048/020, /040, /070, /090,
/140, /161, /220 mapped; the rest skipped by their length rules) and CAT034
edition 1.27 (I034/000, /020, /030, /041, /120 mapped). The unit of ``decode`` is
a *payload*: a UDP datagram of a capture, or a whole raw file. Within a payload
data blocks follow each other; within a block, records. A record that cannot be
parsed ends its block (its length is unknown); a block that cannot be parsed is
skipped to the next plausible block start. Each such piece is a reject with its
byte offset and reason; nothing raises.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NM_M = 1852.0
CATEGORIES = (21, 34, 48)

# item kinds: ("fixed", n) | ("fx",) extensible | ("rep", n) repetitive | ("explicit",) | ("compound", sub-lengths)
# a compound's sub-lengths: int fixed, ("rep", n) repetitive
_UAP048 = {
    1: ("010", ("fixed", 2)), 2: ("140", ("fixed", 3)), 3: ("020", ("fx",)), 4: ("040", ("fixed", 4)),
    5: ("070", ("fixed", 2)), 6: ("090", ("fixed", 2)), 7: ("130", ("compound", (1, 1, 1, 1, 1, 1, 1))),
    8: ("220", ("fixed", 3)), 9: ("240", ("fixed", 6)), 10: ("250", ("rep", 8)), 11: ("161", ("fixed", 2)),
    12: ("042", ("fixed", 4)), 13: ("200", ("fixed", 4)), 14: ("170", ("fx",)),
    15: ("210", ("fixed", 4)), 16: ("030", ("fx",)), 17: ("080", ("fixed", 2)), 18: ("100", ("fixed", 4)),
    19: ("110", ("fixed", 2)), 20: ("120", ("compound", (2, ("rep", 6)))), 21: ("230", ("fixed", 2)),
    22: ("260", ("fixed", 7)), 23: ("055", ("fixed", 1)), 24: ("050", ("fixed", 2)), 25: ("065", ("fixed", 1)),
    26: ("060", ("fixed", 2)), 27: ("SP", ("explicit",)), 28: ("RE", ("explicit",)),
}
_UAP034 = {
    1: ("010", ("fixed", 2)), 2: ("000", ("fixed", 1)), 3: ("030", ("fixed", 3)), 4: ("020", ("fixed", 1)),
    5: ("041", ("fixed", 2)), 6: ("050", ("compound", (1, None, None, 1, 1, 2))),
    7: ("060", ("compound", (1, None, None, 1, 1, 1))),
    8: ("070", ("rep", 2)), 9: ("100", ("fixed", 8)), 10: ("110", ("fixed", 1)), 11: ("120", ("fixed", 8)),
    12: ("090", ("fixed", 2)), 13: ("RE", ("explicit",)), 14: ("SP", ("explicit",)),
}
# CAT021 (ADS-B target reports), edition 2.x (2.1-2.6: the same UAP)
_UAP021 = {
    1: ("010", ("fixed", 2)), 2: ("040", ("fx",)), 3: ("161", ("fixed", 2)), 4: ("015", ("fixed", 1)),
    5: ("071", ("fixed", 3)), 6: ("130", ("fixed", 6)), 7: ("131", ("fixed", 8)), 8: ("072", ("fixed", 3)),
    9: ("150", ("fixed", 2)), 10: ("151", ("fixed", 2)), 11: ("080", ("fixed", 3)), 12: ("073", ("fixed", 3)),
    13: ("074", ("fixed", 4)), 14: ("075", ("fixed", 3)), 15: ("076", ("fixed", 4)), 16: ("140", ("fixed", 2)),
    17: ("090", ("fx",)), 18: ("210", ("fixed", 1)), 19: ("070", ("fixed", 2)), 20: ("230", ("fixed", 2)),
    21: ("145", ("fixed", 2)), 22: ("152", ("fixed", 2)), 23: ("200", ("fixed", 1)), 24: ("155", ("fixed", 2)),
    25: ("157", ("fixed", 2)), 26: ("160", ("fixed", 4)), 27: ("165", ("fixed", 2)), 28: ("077", ("fixed", 3)),
    29: ("170", ("fixed", 6)), 30: ("020", ("fixed", 1)), 31: ("220", ("compound", (2, 2, 2, 1))),
    32: ("146", ("fixed", 2)), 33: ("148", ("fixed", 2)), 34: ("110", ("compound", (("fx",), ("rep", 15)))),
    35: ("016", ("fixed", 1)), 36: ("008", ("fixed", 1)), 37: ("271", ("fx",)), 38: ("132", ("fixed", 1)),
    39: ("250", ("rep", 8)), 40: ("260", ("fixed", 7)), 41: ("400", ("fixed", 1)), 42: ("295", ("compound", (1,) * 23)),
    48: ("RE", ("explicit",)), 49: ("SP", ("explicit",)),
}
# CAT021 editions 0.23 and 0.26: another UAP; they differ in I021/130 (0.23: 2 x 3 bytes, 0.26: 2 x 4 bytes)
_UAP021_0 = {
    1: ("010", ("fixed", 2)), 2: ("040", ("fixed", 2)), 3: ("030", ("fixed", 3)), 4: ("130", ("fixed", 8)),
    5: ("080", ("fixed", 3)), 6: ("140", ("fixed", 2)), 7: ("090", ("fixed", 2)), 8: ("210", ("fixed", 1)),
    9: ("230", ("fixed", 2)), 10: ("145", ("fixed", 2)), 11: ("150", ("fixed", 2)), 12: ("151", ("fixed", 2)),
    13: ("152", ("fixed", 2)), 14: ("155", ("fixed", 2)), 15: ("157", ("fixed", 2)), 16: ("160", ("fixed", 4)),
    17: ("165", ("fx",)), 18: ("170", ("fixed", 6)), 19: ("095", ("fixed", 1)), 20: ("032", ("fixed", 1)),
    21: ("200", ("fixed", 1)), 22: ("020", ("fixed", 1)), 23: ("220", ("compound", (2, 2, 2, 1))),
    24: ("146", ("fixed", 2)), 25: ("148", ("fixed", 2)), 26: ("110", ("compound", (("fx",), ("rep", 15)))),
    27: ("070", ("fixed", 2)), 28: ("131", ("fixed", 1)), 34: ("RE", ("explicit",)), 35: ("SP", ("explicit",)),
}
CAT021_EDITIONS = ("2", "0.26", "0.23")  # tried in this order: the first whose records fill the block
WANTED = {
    48: ("010", "140", "020", "040", "070", "090", "220", "161"), 34: ("010", "000", "030", "020", "041", "120"),
    21: ("010", "040", "071", "073", "030", "130", "131", "080", "140", "145", "090"),
}
_UAPS = {48: _UAP048, 34: _UAP034, 21: _UAP021, "21/2": _UAP021, "21/0.26": _UAP021_0,
         "21/0.23": _UAP021_0 | {4: ("130", ("fixed", 6))}}

REPORT_TYPES = {
    0: "no detection", 1: "PSR", 2: "SSR", 3: "SSR+PSR", 4: "Mode S all-call", 5: "Mode S roll-call",
    6: "Mode S all-call+PSR", 7: "Mode S roll-call+PSR",
}
SERVICE_MESSAGES = {1: "north marker", 2: "sector crossing", 3: "geographical filtering", 4: "jamming strobe"}


class _Bad(Exception):
    """A record that cannot be parsed: (offset, reason)."""


@dataclass
class Decoded:
    """Per category: the record offsets and each wanted item's byte offset (-1 when absent);
    per record also the payload it came from. ``rejects``: (byte offset, reason)."""

    records: dict[int, dict[str, list[int]]] = field(default_factory=dict)
    rejects: list[tuple[int, str]] = field(default_factory=list)
    n_blocks: int = 0

    def columns(self, cat: int) -> dict[str, np.ndarray]:
        got = self.records.get(cat) or _empty_records(cat)
        items = np.asarray(got["items"], dtype=np.int64).reshape(-1, len(WANTED[cat]))
        out = {"offset": np.asarray(got["offset"], np.int64), "payload": np.asarray(got["payload"], np.int64)}
        return out | {name: items[:, i] for i, name in enumerate(WANTED[cat])}


def _empty_records(cat: int) -> dict[str, list[int]]:
    return {"offset": [], "payload": [], "items": []} | ({"edition": []} if cat == 21 else {})


def _plan(cat: int, fspec: bytes, key=None) -> tuple:
    """The items an FSPEC announces, in order: (slot or None, kind), slot = wanted item index
    (``key``: which UAP, for a category with several editions)."""
    uap, wanted = _UAPS[key or cat], WANTED[cat]
    steps = []
    for k, octet in enumerate(fspec):
        for j in range(7):
            if octet & (0x80 >> j):
                frn = 7 * k + j + 1
                if frn not in uap:
                    return (f"FSPEC announces item FRN {frn}, which the CAT{cat:03d} UAP does not have",)
                name, kind = uap[frn]
                steps.append((wanted.index(name) if name in wanted else -1, kind, name))
    # merge consecutive fixed items into one skip, keeping each wanted item's relative offset
    merged = []
    for slot, kind, name in steps:
        if kind[0] == "fixed" and merged and merged[-1][0] == "fixed":
            _, length, slots = merged[-1]
            merged[-1] = ("fixed", length + kind[1], slots + ((slot, length),) if slot >= 0 else slots)
        elif kind[0] == "fixed":
            merged.append(("fixed", kind[1], ((slot, 0),) if slot >= 0 else ()))
        else:
            merged.append((kind[0], kind, slot, name))
    return tuple(merged)


def _variable(buf, p: int, end: int, kind: tuple, name: str, cat: int) -> int:
    """The end of a variable-length item starting at p."""
    what = kind[0]
    if what == "fx":
        while p < end and buf[p] & 1:
            p += 1
        return p + 1
    if what == "rep":
        if p >= end:
            return end + 1
        return p + 1 + buf[p] * kind[1]
    if what == "explicit":
        if p >= end:
            return end + 1
        if buf[p] == 0:
            raise _Bad(f"I{cat:03d}/{name} has length 0")
        return p + buf[p]
    # compound: primary subfield octets (FX-extended), then each announced subfield
    subs = kind[1]
    bits = []
    k = 0
    while True:
        if p >= end:
            return end + 1
        octet = buf[p]
        p += 1
        for j in range(7):
            if octet & (0x80 >> j):
                bits.append(7 * k + j)
        k += 1
        if not octet & 1:
            break
    for i in bits:
        sub = subs[i] if i < len(subs) else None
        if sub is None:
            raise _Bad(f"I{cat:03d}/{name} announces subfield {i + 1}, which is not defined")
        if isinstance(sub, int):
            p += sub
        elif sub[0] == "fx":
            while p < end and buf[p] & 1:
                p += 1
            p += 1
        else:
            if p >= end:
                return end + 1
            p += 1 + buf[p] * sub[1]
    return p


def _records(buf, start: int, end: int, cat: int, payload: int, out: dict, rejects: list, plans: dict, key=None) -> None:
    """Decode the records of one data block (records end at ``end``; ``key``: the UAP, see ``_plan``)."""
    items, rec_offsets, rec_payloads = out["items"], out["offset"], out["payload"]
    p = start
    n_slots = len(WANTED[cat])
    while p < end:
        rec = p
        q = p
        while q < end and buf[q] & 1:
            q += 1
        if q >= end:
            rejects.append((rec, f"CAT{cat:03d} record: FSPEC runs past the end of its data block"))
            return
        fspec = bytes(buf[p:q + 1])
        p = q + 1
        plan = plans.get(fspec)
        if plan is None:
            plan = plans[fspec] = _plan(cat, fspec, key)
        if not plan or isinstance(plan[0], str):
            reason = plan[0] if plan else "FSPEC announces no item"
            rejects.append((rec, f"CAT{cat:03d} record: {reason}; rest of the data block skipped"))
            return
        found = [-1] * n_slots
        try:
            for step in plan:
                if step[0] == "fixed":
                    for slot, rel in step[2]:
                        found[slot] = p + rel
                    p += step[1]
                else:
                    if step[2] >= 0:
                        found[step[2]] = p
                    p = _variable(buf, p, end, step[1], step[3], cat)
        except _Bad as exc:
            rejects.append((rec, f"CAT{cat:03d} record: {exc}; rest of the data block skipped"))
            return
        if p > end:
            rejects.append((rec, f"CAT{cat:03d} record runs {p - end} byte(s) past the end of its data block (truncated or a wrong length)"))
            return
        rec_offsets.append(rec)
        rec_payloads.append(payload)
        items.extend(found)


def _plausible_block(buf, p: int, end: int) -> bool:
    """Where to resume after garbage: a block of a category we decode whose length fits, whose
    first FSPEC announces items of its UAP, and which either ends the payload, or is followed
    by a block header whose length fits, or whose first record parses to the block's end or
    to the start of a second one (so a block followed by junk, such as a recorder's trailer
    after every block, is still found). Constant work per offset (at most two record
    headers), so resynchronising is linear."""
    if end - p < 4 or buf[p] not in CATEGORIES:
        return False
    length = (buf[p + 1] << 8) | buf[p + 2]
    if length < 4 or p + length > end:
        return False
    q = p + 3
    while q < p + length and buf[q] & 1 and q < p + 7:
        q += 1
    plan = _plan(buf[p], bytes(buf[p + 3:q + 1]))
    if not plan or isinstance(plan[0], str):
        return False
    nxt = p + length
    if nxt == end or (end - nxt >= 3 and buf[nxt] in CATEGORIES and _fits(buf, nxt, end)):
        return True
    first = _record_end(buf, p + 3, nxt, buf[p])
    return first == nxt or (0 < first < nxt and _record_end(buf, first, nxt, buf[p]) > 0)


def _record_end(buf, p: int, end: int, cat: int) -> int:
    """Where the record at p ends if it parses within ``end``, else -1 (resynchronisation only)."""
    q = p
    while q < end and buf[q] & 1:
        q += 1
    if q >= end or q - p > 6:
        return -1
    plan = _plan(cat, bytes(buf[p:q + 1]))
    if not plan or isinstance(plan[0], str):
        return -1
    p = q + 1
    try:
        for step in plan:
            p = p + step[1] if step[0] == "fixed" else _variable(buf, p, end, step[1], step[3], cat)
    except _Bad:
        return -1
    return p if p <= end else -1


def _fits(buf, q: int, end: int) -> bool:
    """``q`` is the end of the payload or the start of a block whose length fits in it."""
    if q == end:
        return True
    if end - q < 3:
        return False
    length = (buf[q + 1] << 8) | buf[q + 2]
    return length >= 3 and q + length <= end


def _cat021_block(buf, start: int, end: int, payload: int, out: dict, rejects: list, plans: dict) -> None:
    """A CAT021 block: its records read by the first edition's UAP (``CAT021_EDITIONS``) under
    which they fill the block exactly; if none does, by edition 2.x, with its rejects."""
    n0, width = len(out["offset"]), len(WANTED[21])
    for edition in CAT021_EDITIONS:
        trial: list = []
        _records(buf, start, end, 21, payload, out, trial, plans[edition], f"21/{edition}")
        if not trial:
            out["edition"].extend([edition] * (len(out["offset"]) - n0))
            return
        del out["offset"][n0:], out["payload"][n0:], out["items"][n0 * width:]
    _records(buf, start, end, 21, payload, out, rejects, plans["2"], "21/2")
    out["edition"].extend(["2"] * (len(out["offset"]) - n0))


def decode(data, payloads: list[tuple[int, int]] | None = None) -> Decoded:
    """Decode ``data`` (bytes), given as payloads (offset, length); by default one payload, the whole of it.

    Offsets in the result are offsets into ``data``."""
    buf = memoryview(data) if not isinstance(data, (bytes, bytearray)) else data
    if payloads is None:
        payloads = [(0, len(buf))]
    result = Decoded(records={c: _empty_records(c) for c in CATEGORIES})
    plans = {c: {} for c in CATEGORIES} | {21: {e: {} for e in CAT021_EDITIONS}}
    rejects = result.rejects
    for index, (start, length) in enumerate(payloads):
        p, end = start, start + length
        while p < end:
            if end - p < 3:
                rejects.append((p, f"{end - p} byte(s) left over after the last data block"))
                break
            cat = buf[p]
            blen = (buf[p + 1] << 8) | buf[p + 2]
            problem = None
            if blen < 3:
                problem = f"data block length field says {blen} (at least 3)"
            elif p + blen > end:
                problem = f"data block length field says {blen} but only {end - p} byte(s) remain (truncated, or a length that lies)"
            elif cat not in CATEGORIES and not _fits(buf, p + blen, end):
                problem = f"not a data block (category {cat}, length {blen}, not followed by one)"
            if problem is None:
                result.n_blocks += 1
                if cat not in CATEGORIES:
                    rejects.append((p, f"data block of category {cat} ({blen} bytes) not decoded: only CAT021, CAT034 and CAT048 are"))
                elif cat == 21:
                    _cat021_block(buf, p + 3, p + blen, index, result.records[21], rejects, plans[21])
                else:
                    _records(buf, p + 3, p + blen, cat, index, result.records[cat], rejects, plans[cat])
                p += blen
                continue
            q = p + 1  # resynchronise: the next offset where a decodable block starts
            while q < end and not _plausible_block(buf, q, end):
                q += 1
            rejects.append((p, f"{problem}; {q - p} byte(s) skipped to the next data block"))
            p = q
    return result


# --- field extraction (vectorised) -----------------------------------------------------------------

def _u(buf: np.ndarray, at: np.ndarray, n: int) -> np.ndarray:
    """Big-endian unsigned n-byte integers at offsets ``at`` (where at >= 0), else 0."""
    ok = at >= 0
    idx = np.where(ok, at, 0)
    value = np.zeros(at.size, np.int64)
    for k in range(n):
        value = (value << 8) | buf[idx + k].astype(np.int64)
    return np.where(ok, value, 0)


def _common(data, decoded: Decoded, cat: int):
    """The bytes, item offsets, presence masks, and the columns every category has (offsets, SAC/SIC)."""
    buf = np.frombuffer(data, dtype=np.uint8)
    c = decoded.columns(cat)
    has = {k: c[k] >= 0 for k in WANTED[cat]}
    out = {"offset": c["offset"], "payload": c["payload"]}
    v = _u(buf, c["010"], 2)
    out["sac"], out["sic"] = np.where(has["010"], v >> 8, -1), np.where(has["010"], v & 0xFF, -1)
    return buf, c, has, out


def cat048_fields(data, decoded: Decoded) -> dict[str, np.ndarray]:
    """CAT048 fields, NaN / -1 where absent.

    ``fl_valid``: I048/090 present with V=0 and G=0 (a code not validated or garbled is no
    altitude); ``mode3a_valid``: I048/070 with V, G and L all 0 (L: not extracted in this scan)."""
    buf, c, has, out = _common(data, decoded, 48)
    out["tod_s"] = np.where(has["140"], _u(buf, c["140"], 3) / 128.0, np.nan)
    out["typ"] = np.where(has["020"], _u(buf, c["020"], 1) >> 5, -1)
    v = _u(buf, c["040"], 4)
    out["range_m"] = np.where(has["040"], (v >> 16) / 256.0 * NM_M, np.nan)
    out["azimuth_deg"] = np.where(has["040"], (v & 0xFFFF) * (360.0 / 65536.0), np.nan)
    v = _u(buf, c["070"], 2)
    out["mode3a_code"] = np.where(has["070"], v & 0x0FFF, -1)
    out["mode3a_vgl"] = np.where(has["070"], v >> 13, -1)  # V, G, L bits: 4, 2, 1
    out["mode3a_valid"] = has["070"] & ((v & 0xE000) == 0)
    v = _u(buf, c["090"], 2)
    raw_fl = v & 0x3FFF
    raw_fl = np.where(raw_fl >= 0x2000, raw_fl - 0x4000, raw_fl)
    out["fl_vg"] = np.where(has["090"], v >> 14, -1)  # V, G bits: 2, 1
    out["fl_valid"] = has["090"] & ((v & 0xC000) == 0)
    out["fl"] = np.where(has["090"], raw_fl / 4.0, np.nan)
    out["address"] = np.where(has["220"], _u(buf, c["220"], 3), -1)
    out["track_number"] = np.where(has["161"], _u(buf, c["161"], 2) & 0x0FFF, -1)
    return out


def cat034_fields(data, decoded: Decoded) -> dict[str, np.ndarray]:
    buf, c, has, out = _common(data, decoded, 34)
    out["message_type"] = np.where(has["000"], _u(buf, c["000"], 1), -1)
    out["tod_s"] = np.where(has["030"], _u(buf, c["030"], 3) / 128.0, np.nan)
    out["sector_deg"] = np.where(has["020"], _u(buf, c["020"], 1) * (360.0 / 256.0), np.nan)
    out["rotation_s"] = np.where(has["041"], _u(buf, c["041"], 2) / 128.0, np.nan)
    at = c["120"]
    height = _u(buf, at, 2)
    height = np.where(height >= 0x8000, height - 0x10000, height)
    lat = _u(buf, np.where(at >= 0, at + 2, -1), 3)
    lon = _u(buf, np.where(at >= 0, at + 5, -1), 3)
    lat = np.where(lat >= 0x800000, lat - 0x1000000, lat)
    lon = np.where(lon >= 0x800000, lon - 0x1000000, lon)
    out["site_height_m"] = np.where(has["120"], height.astype(float), np.nan)
    out["site_lat_deg"] = np.where(has["120"], lat * (180.0 / 2**23), np.nan)
    out["site_lon_deg"] = np.where(has["120"], lon * (180.0 / 2**23), np.nan)
    return out


def _signed(v: np.ndarray, bits: int) -> np.ndarray:
    return np.where(v >= 1 << (bits - 1), v - (1 << bits), v)


def cat021_fields(data, decoded: Decoded) -> dict[str, np.ndarray]:
    """CAT021 (ADS-B) fields, NaN / -1 where absent: time of applicability (2.x: I021/071, else
    the time of reception I021/073; 0.2x: I021/030), WGS-84 position (2.x: the high-resolution
    I021/131 where present, else I021/130), flight level (I021/145), geometric height
    (I021/140, ft), NUCp or NIC, NACp and SIL (I021/090; 0.2x: NUCp only), ground bit (I021/040 GBS)."""
    buf, c, has, out = _common(data, decoded, 21)
    edition = np.asarray((decoded.records.get(21) or {}).get("edition", []), dtype=object)
    old = edition != "2" if edition.size else np.zeros(0, bool)
    out["edition"] = edition.astype(str)
    tod = np.where(has["071"], _u(buf, c["071"], 3), np.where(has["073"], _u(buf, c["073"], 3), _u(buf, c["030"], 3)))
    out["tod_s"] = np.where(has["071"] | has["073"] | has["030"], tod / 128.0, np.nan)
    at130 = c["130"]
    wide = old & (edition == "0.26")  # 0.26: 2 x 4 bytes, LSB 180 / 2^25
    lat3 = _signed(_u(buf, at130, 3), 24) * (180.0 / 2**23)
    lon3 = _signed(_u(buf, np.where(at130 >= 0, at130 + 3, -1), 3), 24) * (180.0 / 2**23)
    lat4 = _signed(_u(buf, at130, 4), 32) * (180.0 / 2**25)
    lon4 = _signed(_u(buf, np.where(at130 >= 0, at130 + 4, -1), 4), 32) * (180.0 / 2**25)
    at131 = c["131"]
    hi = has["131"] & ~old  # 0.2x's I021/131 is the signal amplitude
    lat_hi = _signed(_u(buf, at131, 4), 32) * (180.0 / 2**30)
    lon_hi = _signed(_u(buf, np.where(at131 >= 0, at131 + 4, -1), 4), 32) * (180.0 / 2**30)
    out["lat_deg"] = np.where(hi, lat_hi, np.where(has["130"], np.where(wide, lat4, lat3), np.nan))
    out["lon_deg"] = np.where(hi, lon_hi, np.where(has["130"], np.where(wide, lon4, lon3), np.nan))
    out["address"] = np.where(has["080"], _u(buf, c["080"], 3), -1)
    out["fl"] = np.where(has["145"], _signed(_u(buf, c["145"], 2), 16) / 4.0, np.nan)
    out["geometric_height_ft"] = np.where(has["140"], _signed(_u(buf, c["140"], 2), 16) * 6.25, np.nan)
    q = c["090"]
    q1 = _u(buf, q, 1)
    q2 = np.where(has["090"] & ((q1 & 1) == 1) & ~old, _u(buf, np.where(q >= 0, q + 1, -1), 1), -1)
    old_q = _u(buf, np.where(q >= 0, q + 1, -1), 1) & 0x0F  # 0.2x: PA (NUCp) in the low bits of the second octet
    out["nucp_nic"] = np.where(has["090"], np.where(old, old_q, (q1 >> 1) & 0x0F), -1)
    out["nacp"] = np.where(q2 >= 0, (q2 >> 1) & 0x0F, -1)
    out["sil"] = np.where(q2 >= 0, (q2 >> 5) & 0x03, -1)
    t1 = _u(buf, c["040"], 1)
    t2 = np.where(has["040"] & (((t1 & 1) == 1) | old), _u(buf, np.where(c["040"] >= 0, c["040"] + 1, -1), 1), -1)
    out["ground"] = np.where(has["040"], np.where(old, (t1 >> 6) & 1, np.where(t2 >= 0, (t2 >> 6) & 1, 0)), -1)
    return out


def encode_cat021(sac: int, sic: int, tod_s, lat_deg, lon_deg, address, fl=None, geometric_height_ft=None,
                  nacp=None, nic=None, sil=None, ground=None, edition: str = "2") -> bytes:
    """CAT021 records, one data block, with I021/010, /040, the time, position, /080, /090 and
    (per record where given, not NaN) /140 and /145. Edition "2" (time I021/071, position
    I021/131) or "0.26" (I021/030, I021/130 in 2 x 4 bytes). Vectorised: records of the same
    items are laid out together, then put in their places."""
    n = len(tod_s)

    def opt(values, default):
        return np.full(n, default) if values is None else np.asarray(values)

    fl, gh = opt(fl, np.nan).astype(float), opt(geometric_height_ft, np.nan).astype(float)
    nacp, nic, sil, ground = (opt(v, d).astype(np.int64) for v, d in ((nacp, 9), (nic, 8), (sil, 3), (ground, 0)))
    tod = np.rint(np.asarray(tod_s, float) * 128).astype(np.int64) % (86400 * 128)
    address = np.asarray(address, np.int64)
    lat_deg, lon_deg = np.asarray(lat_deg, float), np.asarray(lon_deg, float)
    gbs = np.where(ground != 0, 0x40, 0)
    has_gh, has_fl = np.isfinite(gh), np.isfinite(fl)
    ght = np.rint(np.where(has_gh, gh, 0.0) / 6.25).astype(np.int64)
    flt = np.rint(np.where(has_fl, fl, 0.0) * 4).astype(np.int64)
    always = np.ones(n, bool)
    if edition == "2":
        scale = 2**30 / 180
        items = [(1, always, _be(np.full(n, sac * 256 + sic), 2)), (2, always, _be(0x0100 | gbs, 2)), (5, always, _be(tod, 3)),
                 (7, always, np.hstack([_be(np.rint(lat_deg * scale).astype(np.int64), 4), _be(np.rint(lon_deg * scale).astype(np.int64), 4)])),
                 (11, always, _be(address, 3)), (16, has_gh, _be(ght, 2)),
                 (17, always, _be((((nic & 15) << 1 | 1) << 8) | ((sil & 3) << 5) | ((nacp & 15) << 1), 2)),
                 (21, has_fl, _be(flt, 2))]
    else:
        scale = 2**25 / 180
        items = [(1, always, _be(np.full(n, sac * 256 + sic), 2)), (2, always, _be(gbs << 8, 2)), (3, always, _be(tod, 3)),
                 (4, always, np.hstack([_be(np.rint(lat_deg * scale).astype(np.int64), 4), _be(np.rint(lon_deg * scale).astype(np.int64), 4)])),
                 (5, always, _be(address, 3)), (6, has_gh, _be(ght, 2)), (7, always, _be(nic & 15, 2)), (10, has_fl, _be(flt, 2))]
    return bytes((21,)) + _lay_out(items, n)


def _be(values: np.ndarray, width: int) -> np.ndarray:
    """(n, width) big-endian bytes of integers (two's complement for negatives)."""
    shifts = 8 * np.arange(width - 1, -1, -1)
    return ((np.asarray(values, np.int64)[:, None] >> shifts) & 0xFF).astype(np.uint8)


def _lay_out(items: list[tuple[int, np.ndarray, np.ndarray]], n: int) -> bytes:
    """A block's length field and records from items (FRN, present per record, (n, width) bytes):
    each record its FSPEC then its present items in FRN order."""
    present = np.stack([p for _, p, _ in items], 1)
    patterns, which = np.unique(present, axis=0, return_inverse=True)
    which = which.ravel()
    lengths = np.zeros(n, np.int64)
    laid = []
    for k, pattern in enumerate(patterns):
        rows = np.flatnonzero(which == k)
        frns = [frn for (frn, _, _), on in zip(items, pattern) if on]
        octets = np.zeros((max(frns) + 6) // 7, np.uint8)
        for frn in frns:
            octets[(frn - 1) // 7] |= 0x80 >> ((frn - 1) % 7)
        octets[:-1] |= 1
        matrix = np.hstack([np.broadcast_to(octets, (rows.size, octets.size))]
                           + [b[rows] for (_, _, b), on in zip(items, pattern) if on])
        lengths[rows] = matrix.shape[1]
        laid.append((rows, matrix))
    starts = np.r_[0, np.cumsum(lengths)[:-1]]
    body = np.zeros(int(lengths.sum()), np.uint8)
    for rows, matrix in laid:
        body[starts[rows][:, None] + np.arange(matrix.shape[1])] = matrix
    return (body.size + 3).to_bytes(2, "big") + body.tobytes()


# --- encoder (for simulated data and tests) -----------------------------------------------------------

def encode_cat048(
    sac: int, sic: int, tod_s, range_m, azimuth_deg, fl=None, address=None, mode3a=None, track_number=None,
    typ=None, records_per_block: int = 40,
) -> bytes:
    """CAT048 data blocks of records with I048/010, /140, /020, /040 and, per record where given
    (not NaN / negative), /070, /090, /220, /161. Quantised as the standard says."""
    n = len(tod_s)
    tod = np.round(np.asarray(tod_s, float) * 128).astype(np.int64) % (86400 * 128)
    rho = np.clip(np.round(np.asarray(range_m, float) / NM_M * 256), 0, 0xFFFF).astype(np.int64)
    theta = np.round(np.asarray(azimuth_deg, float) / 360.0 * 65536).astype(np.int64) % 65536

    def opt(values, default):
        return np.full(n, default) if values is None else np.asarray(values)

    fl = opt(fl, np.nan).astype(float)
    address = opt(address, -1).astype(np.int64)
    mode3a = opt(mode3a, -1).astype(np.int64)
    track = opt(track_number, -1).astype(np.int64)
    typ = opt(typ, 5).astype(np.int64)
    records = []
    for i in range(n):
        fs1 = 0xF0  # 010, 140, 020, 040
        body = bytearray((sac, sic)) + int(tod[i]).to_bytes(3, "big") + bytes(((int(typ[i]) & 7) << 5,))
        body += int(rho[i]).to_bytes(2, "big") + int(theta[i]).to_bytes(2, "big")
        if mode3a[i] >= 0:
            fs1 |= 0x08
            body += int(mode3a[i] & 0x0FFF).to_bytes(2, "big")
        if np.isfinite(fl[i]):
            fs1 |= 0x04
            body += (int(round(fl[i] * 4)) & 0x3FFF).to_bytes(2, "big")
        fs2 = 0
        if address[i] >= 0:
            fs2 |= 0x80
            body += int(address[i]).to_bytes(3, "big")
        if track[i] >= 0:
            fs2 |= 0x10
            body += int(track[i] & 0x0FFF).to_bytes(2, "big")
        fspec = bytes((fs1 | 1, fs2)) if fs2 else bytes((fs1,))
        records.append(fspec + body)
    out = bytearray()
    for i in range(0, n, records_per_block):
        chunk = b"".join(records[i:i + records_per_block])
        out += bytes((48,)) + (len(chunk) + 3).to_bytes(2, "big") + chunk
    return bytes(out)


def encode_cat034_north_markers(sac: int, sic: int, tod_s, rotation_s: float, lat_deg: float, lon_deg: float, height_m: float) -> bytes:
    """One CAT034 data block per north marker, each with I034/010, /000, /030, /041 and /120."""
    out = bytearray()
    position = (int(round(height_m)) & 0xFFFF).to_bytes(2, "big")
    position += (int(round(lat_deg / 180.0 * 2**23)) & 0xFFFFFF).to_bytes(3, "big")
    position += (int(round(lon_deg / 180.0 * 2**23)) & 0xFFFFFF).to_bytes(3, "big")
    for t in np.asarray(tod_s, float):
        body = bytes((sac, sic, 1)) + (int(round(t * 128)) % (86400 * 128)).to_bytes(3, "big")
        body += int(round(rotation_s * 128)).to_bytes(2, "big") + position
        record = bytes((0xE9, 0x10)) + body  # FRN 1, 2, 3, 5 and FX; FRN 11 (I034/120)
        out += bytes((34,)) + (len(record) + 3).to_bytes(2, "big") + record
    return bytes(out)
