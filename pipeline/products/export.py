"""A version's constants for a tracker: EUROCONTROL ASTERIX CAT063 (sensor status), JSON, CSV.

Pure: frames in, bytes or text out (``radar-bias export`` writes them; README, "Export for
the tracker"). CAT063 (edition 1.x, the items every edition since 1.0 has): one record per
radar, all in one data block.

| item | field | from | resolution (LSB) | range |
|---|---|---|---|---|
| I063/010 | SAC, SIC of the sender (the SDPS) | ``--sdps SAC/SIC`` | | |
| I063/030 | time of message, s since midnight UTC | the version's publication time | 1/128 s | |
| I063/050 | SAC, SIC of the sensor | the sites file | | |
| I063/070 | time-stamping bias, ms (signed) | ``time_bias_s`` | 1 ms | +-32.767 s |
| I063/080 | SSR / Mode S range gain (signed) and range bias, NM (signed) | ``range_gain_ppm``, ``range_bias_m`` | 1e-5 (10 ppm); 1/128 NM (14.47 m) | +-0.32767; +-256 NM |
| I063/081 | SSR / Mode S azimuth bias, deg (signed) | ``azimuth_bias_deg`` | 360/2^16 deg (0.0055 deg) | +-180 deg |
| I063/090 | PSR range gain and range bias | ``psr_range_gain_ppm``, ``psr_range_bias_m`` | as I063/080 | |
| I063/091 | PSR azimuth bias | ``psr_azimuth_bias_deg`` | as I063/081 | |

Signs are the contract's: a bias is what the radar adds to the truth, so the tracker corrects
``true_range = (range - bias) / (1 + gain)``, ``true_azimuth = azimuth - bias``,
``true_time = time - bias``. Terms the version did not estimate: an item none of whose fields
was estimated is left out (no time bias estimated: no I063/070; no PSR terms: no I063/090 and
I063/091); a field of an item that is present but was not estimated (the gain beside an
estimated range bias) is written as 0, the value the version's own correction uses for it.
I063/060 (status) and I063/092 (PSR elevation bias) are never written: the version knows
neither. A radar without SAC/SIC in the sites file cannot be addressed and is left out (the
caller says so). Values are rounded to the nearest LSB; a value outside an item's range is an
error.
"""

from __future__ import annotations

import json
from datetime import datetime

import polars as pl

NM_M = 1852.0
AZIMUTH_LSB_DEG = 360.0 / 2**16
RANGE_LSB_M = NM_M / 128.0
GAIN_LSB_PPM = 10.0  # 1e-5
TIME_LSB_S = 0.001
TOD_LSB_S = 1.0 / 128.0

# item -> fields (radar_bias column, LSB in the column's unit), in the item's order
SSR_ITEMS = {
    "070": (("time_bias_s", TIME_LSB_S),),
    "080": (("range_gain_ppm", GAIN_LSB_PPM), ("range_bias_m", RANGE_LSB_M)),
    "081": (("azimuth_bias_deg", AZIMUTH_LSB_DEG),),
}
PSR_ITEMS = {
    "090": (("psr_range_gain_ppm", GAIN_LSB_PPM), ("psr_range_bias_m", RANGE_LSB_M)),
    "091": (("psr_azimuth_bias_deg", AZIMUTH_LSB_DEG),),
}
# field reference number of each item (UAP of CAT063): its FSPEC bit
FRN = {"010": 1, "015": 2, "030": 3, "050": 4, "060": 5, "070": 6, "080": 7, "081": 8, "090": 9, "091": 10, "092": 11}


class ExportError(ValueError):
    """A version that cannot be written in the format asked for; the message says why."""


def _signed16(value: float, lsb: float, what: str) -> bytes:
    n = round(value / lsb)
    if not -32768 <= n <= 32767:
        raise ExportError(f"{what} = {value:g} is outside the CAT063 item's range (+-{32767 * lsb:g})")
    return int(n).to_bytes(2, "big", signed=True)


def _fspec(frns: list[int]) -> bytes:
    """The FSPEC octets for the given field reference numbers (7 per octet, FX on all but the last)."""
    n_octets = (max(frns) + 6) // 7
    octets = bytearray(n_octets)
    for frn in frns:
        octets[(frn - 1) // 7] |= 0x80 >> ((frn - 1) % 7)
    for k in range(n_octets - 1):
        octets[k] |= 0x01
    return bytes(octets)


def cat063_items(row: dict) -> dict[str, dict[str, float]]:
    """The bias items a radar_bias row fills: item -> {column: value} (0 for a field of a present
    item that was not estimated); items with no estimated field are absent."""
    out = {}
    for item, fields in {**SSR_ITEMS, **PSR_ITEMS}.items():
        if all(row.get(col) is None for col, _ in fields):
            continue
        out[item] = {col: float(row.get(col) or 0.0) for col, _ in fields}
    return out


def cat063_record(row: dict, sac: int, sic: int, sdps: tuple[int, int], time_of_day_s: float) -> bytes:
    """One CAT063 record: the sender, the time, the sensor, its bias items (module docstring)."""
    items = cat063_items(row)
    body = bytearray(bytes(sdps))
    body += int(round(time_of_day_s / TOD_LSB_S) % (86400 * 128)).to_bytes(3, "big")
    body += bytes((sac, sic))
    lsb = {col: step for fields in (*SSR_ITEMS.values(), *PSR_ITEMS.values()) for col, step in fields}
    for item in sorted(items, key=FRN.get):
        for col, value in items[item].items():
            body += _signed16(value, lsb[col], f"{row['radar']} {col}")
    return _fspec([FRN["010"], FRN["030"], FRN["050"], *(FRN[i] for i in items)]) + bytes(body)


def cat063_block(rows: list[dict], sites: dict, sdps: tuple[int, int], message_time: datetime) -> bytes:
    """One CAT063 data block with a record per radar (``rows``: radar_bias rows; ``sites``: radar ->
    (sac, sic)); radars without SAC/SIC are left out."""
    tod = (message_time.hour * 3600 + message_time.minute * 60 + message_time.second
           + message_time.microsecond * 1e-6)
    records = [cat063_record(r, *sites[r["radar"]], sdps, tod) for r in rows if sites.get(r["radar"])]
    if not records:
        raise ExportError("no radar of the version has a SAC/SIC in the sites file: CAT063 cannot address them")
    body = b"".join(records)
    if len(body) + 3 > 0xFFFF:
        raise ExportError("too many radars for one CAT063 data block")
    return bytes((63,)) + (len(body) + 3).to_bytes(2, "big") + body


def export_json(version_row: dict, rows: list[dict], sites: dict) -> str:
    """The version's constants as JSON for a tracker configuration: the version, its window and
    gauge, and per radar its SAC/SIC and every constant with its sd (null: not estimated)."""
    def plain(v):
        return v.isoformat() if hasattr(v, "isoformat") else v

    doc = {
        "version": version_row["version"], "algorithm": version_row["algorithm"], "variant": version_row.get("variant"),
        "terms": version_row.get("terms"), "time_from": plain(version_row.get("time_from")),
        "time_to": plain(version_row.get("time_to")), "created_at": plain(version_row.get("created_at")),
        "gauge": version_row.get("gauge"),
        "sign": "a bias is what the radar adds to the truth (measured minus true)",
        "radars": [{"radar": r["radar"], "sac": (sites.get(r["radar"]) or (None, None))[0],
                    "sic": (sites.get(r["radar"]) or (None, None))[1],
                    **{k: plain(v) for k, v in r.items() if k not in ("radar", "version", "algorithm")}} for r in rows],
    }
    return json.dumps(doc, indent=1) + "\n"


def export_csv(rows: list[dict], sites: dict) -> str:
    """The version's radar_bias rows with each radar's SAC and SIC, as CSV."""
    frame = pl.DataFrame(rows).with_columns(
        pl.col("radar").map_elements(lambda r: (sites.get(r) or (None, None))[0], return_dtype=pl.Int64).alias("sac"),
        pl.col("radar").map_elements(lambda r: (sites.get(r) or (None, None))[1], return_dtype=pl.Int64).alias("sic"),
    )
    first = ["version", "algorithm", "radar", "sac", "sic"]
    return frame.select(first + [c for c in frame.columns if c not in first]).write_csv()
