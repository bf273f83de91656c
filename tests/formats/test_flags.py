"""The Mode 3/A V/G/L and flight-level V/G bits (I048/070, I048/090) kept as plot columns; a
smoothed code (L) kept by default; which codes link tracks set by ingest.mode3a_codes."""

from __future__ import annotations

import pytest

from pipeline.formats import asterix
from pipeline.ingest import ingest
from pipeline.sites import Site
from pipeline.warehouse import Warehouse

SITE = Site("SYN", 45.0, 15.0, 300.0, 5.0, 40.0, 0.05, sac=25, sic=3)
# per record: I048/070 bits (V, G, L = 0x80, 0x40, 0x20 of its first octet), I048/090 bits (V, G = 0x80, 0x40)
BITS = [(0, 0), (0x80, 0x80), (0x40, 0x40), (0x20, 0), (0xA0, 0)]


def _file(tmp_path):
    n = len(BITS)
    data = bytearray(asterix.encode_cat048(25, 3, [3600.0 + k for k in range(n)], [1e5 + 1e3 * k for k in range(n)],
                                           [10.0] * n, [350.0] * n, [-1] * n, [0o1234] * n, list(range(1, n + 1))))
    d = asterix.decode(bytes(data))
    at070, at090 = d.columns(48)["070"], d.columns(48)["090"]
    for k, (b070, b090) in enumerate(BITS):
        data[at070[k]] |= b070
        data[at090[k]] |= b090
    path = tmp_path / "flags_2026-03-01.ast"
    path.write_bytes(bytes(data))
    return path


def _rows(tmp_path, config, codes, path):
    wh = Warehouse.open(tmp_path / f"wh-{codes}-{path.suffix[1:]}", create=True)
    f = ingest([path], [SITE], wh, config.override(ingest__mode3a_codes=codes)).files[0]
    assert (f.n_read, f.n_accepted, f.n_rejected) == (len(BITS), len(BITS), 0)
    return wh.connect().sql(
        "SELECT track_number, mode3a, mode3a_v, mode3a_g, mode3a_l, fl_v, fl_g, altitude_ft, aircraft_key "
        "FROM plots ORDER BY track_number"
    ).fetchall()


def test_flags_are_kept_and_a_smoothed_code_is_kept_by_default(tmp_path, config):
    rows = _rows(tmp_path, config, "validated", _file(tmp_path))
    assert rows == [
        (1, "1234", False, False, False, False, False, 35000.0, "A:1234:SYN:1"),
        (2, None, True, False, False, True, False, None, "T:SYN:2"),
        (3, None, False, True, False, False, True, None, "T:SYN:3"),
        (4, "1234", False, False, True, False, False, 35000.0, "A:1234:SYN:4"),  # smoothed: kept
        (5, None, True, False, True, False, False, 35000.0, "T:SYN:5"),
    ]


@pytest.mark.parametrize("codes,expected", [("extracted", ["1234", None, None, None, None]),
                                            ("any", ["1234"] * 5)])
def test_the_configuration_says_which_codes_link(tmp_path, config, codes, expected):
    rows = _rows(tmp_path, config, codes, _file(tmp_path))
    assert [r[1] for r in rows] == expected
    assert [r[8].startswith("A:") for r in rows] == [c is not None for c in expected]


def test_csv_with_and_without_the_flag_columns(tmp_path, config):
    head = "radar,time,range_m,azimuth_deg,altitude_ft,mode3a,track_number"
    rows = ["SYN,2026-03-01T01:00:00Z,100000,10,35000,1234,1", "SYN,2026-03-01T01:00:01Z,101000,10,35000,1234,2"]
    plain = tmp_path / "plain.csv"
    plain.write_text("\n".join([head, *rows]) + "\n")
    flagged = tmp_path / "flagged.csv"
    other = [r.replace(",10,", ",20,") for r in rows]  # not duplicates of the plain file's plots
    flagged.write_text("\n".join([head + ",mode3a_l,mode3a_v", other[0] + ",1,0", other[1] + ",true,maybe",
                                  other[1].replace(":01Z", ":02Z") + ",,1"]) + "\n")
    wh = Warehouse.open(tmp_path / "wh", create=True)
    result = ingest([plain, flagged], [SITE], wh, config)
    assert [(f.n_read, f.n_accepted, f.n_rejected) for f in result.files] == [(2, 2, 0), (3, 2, 1)]
    con = wh.connect()
    got = con.sql("SELECT mode3a, mode3a_v, mode3a_g, mode3a_l, fl_v, fl_g FROM plots ORDER BY time, source_sha256").fetchall()
    by_file = con.sql("SELECT reason FROM rejects").fetchall()
    assert by_file == [("mode3a_v is not 0 or 1 (or true / false)",)]
    assert sorted(got, key=str) == sorted([
        ("1234", None, None, None, None, None), ("1234", None, None, None, None, None),  # no flag columns: NULL
        ("1234", False, None, True, None, None),  # smoothed, kept
        (None, True, None, None, None, None),  # not validated
    ], key=str)
