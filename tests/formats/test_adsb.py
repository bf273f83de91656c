"""ASTERIX CAT021 (ADS-B): editions 2.x and 0.26 / 0.23 read into adsb_reports, field by field;
a mixed capture keeps ADS-B apart from the radar plots; every record accounted for."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.formats import asterix, captures
from pipeline.ingest import ingest
from pipeline.sites import Site
from pipeline.warehouse import Warehouse

SITE = Site("SYN", 45.0, 15.0, 300.0, 5.0, 40.0, 0.05, sac=25, sic=3)
TOD = [3600.5, 3601.0078125, 3602.0]
LAT, LON = [45.1, -12.25, 0.0001], [15.2, -170.5, 179.9]
ADDR = [0xABCDEF, 1, 0x3C6586]


@pytest.mark.parametrize("edition,step_deg", [("2", 180 / 2**30), ("0.26", 180 / 2**25)])
def test_cat021_editions_decode_field_by_field(edition, step_deg):
    data = asterix.encode_cat021(7, 9, TOD, LAT, LON, ADDR, [350.0, np.nan, -2.5], [35100.0, np.nan, 12.5],
                                 nacp=[8, 10, 0], nic=[7, 9, 1], sil=[2, 3, 0], ground=[0, 1, 0], edition=edition)
    d = asterix.decode(data)
    assert not d.rejects
    f = asterix.cat021_fields(data, d)
    assert f["edition"].tolist() == [edition] * 3
    assert (f["sac"].tolist(), f["sic"].tolist(), f["address"].tolist()) == ([7] * 3, [9] * 3, ADDR)
    np.testing.assert_array_equal(f["tod_s"], TOD)
    np.testing.assert_allclose(f["lat_deg"], LAT, atol=step_deg / 2 + 1e-12)
    np.testing.assert_allclose(f["lon_deg"], LON, atol=step_deg / 2 + 1e-12)
    np.testing.assert_array_equal(f["fl"], [350.0, np.nan, -2.5])
    np.testing.assert_array_equal(f["geometric_height_ft"], [35100.0, np.nan, 12.5])
    assert f["nucp_nic"].tolist() == [7, 9, 1]
    assert f["nacp"].tolist() == ([8, 10, 0] if edition == "2" else [-1] * 3)
    assert f["sil"].tolist() == ([2, 3, 0] if edition == "2" else [-1] * 3)
    assert f["ground"].tolist() == [0, 1, 0]


def test_cat021_0_23_is_told_from_0_26_by_the_position_length():
    """0.23's I021/130 is 2 x 3 bytes: the same records with a 6-byte position fill the block
    only under the 0.23 UAP."""
    block = bytearray(asterix.encode_cat021(7, 9, TOD[:1], LAT[:1], LON[:1], ADDR[:1], edition="0.26"))
    # block header (3), FSPEC (1 octet: FRN 1-5 and 7), 010 (2), 040 (2), 030 (3), then I021/130 (8 bytes in 0.26)
    pos = 3 + 1 + 2 + 2 + 3
    lat = int(round(LAT[0] / 180 * 2**23)).to_bytes(3, "big")
    lon = int(round(LON[0] / 180 * 2**23)).to_bytes(3, "big")
    block[pos:pos + 8] = lat + lon
    block[1:3] = (len(block)).to_bytes(2, "big")
    d = asterix.decode(bytes(block))
    f = asterix.cat021_fields(bytes(block), d)
    assert not d.rejects and f["edition"].tolist() == ["0.23"]
    np.testing.assert_allclose([f["lat_deg"][0], f["lon_deg"][0]], [LAT[0], LON[0]], atol=180 / 2**24)
    assert f["address"].tolist() == ADDR[:1]


def test_a_capture_with_radar_and_adsb_reports(tmp_path, config):
    radar = asterix.encode_cat048(25, 3, [3600.0, 3601.0], [1e5, 1.1e5], [10.0, 11.0], [350.0, 351.0], [0xABCDEF, -1],
                                  [0o1234, 0o4321], [1, 2])
    adsb = asterix.encode_cat021(7, 9, TOD, LAT, LON, ADDR, [350.0, 351.0, 352.0], edition="2")
    t0 = 1772323200.0
    pcap = tmp_path / "mixed.pcap"
    pcap.write_bytes(captures.write_pcap([radar, adsb], [t0 + 3600.1, t0 + 3600.6], lans=2))
    wh = Warehouse.open(tmp_path / "wh", create=True)
    f = ingest([pcap], [SITE], wh, config).files[0]
    assert (f.n_read, f.n_accepted, f.n_rejected, f.n_adsb) == (10, 5, 5, 3)  # each record twice: one copy rejected
    con = wh.connect()
    assert con.execute("SELECT count(*) FROM plots").fetchone() == (2,)
    rows = con.execute("SELECT sac, sic, round(epoch(time), 6), address, round(lat_deg, 6), flight_level, nacp, ground, edition "
                       "FROM adsb_reports ORDER BY time").fetchall()
    assert rows == [(7, 9, round(t0 + t, 6), f"{a:06X}", round(la, 6), fl, 9, False, "2")
                    for t, a, la, fl in zip(TOD, ADDR, LAT, [350.0, 351.0, 352.0])]


FIXTURES = Path(__file__).parent.parent / "fixtures" / "asterix"


def _as_decoded_by_asterix_decoder(data: bytes, reference: Path) -> None:
    """Our CAT021 fields equal asterix_decoder's decoding (dumped by jobs/cat021_reference.py), field
    by field: absent items are None there, NaN / -1 here."""
    expected = json.loads(reference.read_text())["records"]
    d = asterix.decode(data)
    f = asterix.cat021_fields(data, d)
    assert not d.rejects and len(f["address"]) == len(expected)
    assert np.diff(np.r_[d.records[21]["offset"], len(data) + 3]).tolist() == [r["length"] + 3 for r in expected]  # one record a block
    for k, r in enumerate(expected):
        for ours, theirs in (("sac", "sac"), ("sic", "sic"), ("address", "address"), ("nucp_nic", "nucp_nic"),
                             ("nacp", "nacp"), ("sil", "sil"), ("ground", "ground")):
            assert f[ours][k] == (-1 if r[theirs] is None else r[theirs]), (k, ours)
        for ours in ("tod_s", "fl", "geometric_height_ft"):
            assert (np.isnan(f[ours][k]) and r[ours] is None) or f[ours][k] == r[ours], (k, ours)
        np.testing.assert_allclose([f["lat_deg"][k], f["lon_deg"][k]], [r["lat_deg"], r["lon_deg"]], rtol=0, atol=1e-12)


def test_cat021_with_the_re_field_as_asterix_decoder_reads_it():
    """Our own file to the layout of the real cat21_re.ast (two edition 2.x blocks, I021/130, /073,
    /074, /210, /020, /016, /132, the compound /295 and the Reserved Expansion field), decoded by
    asterix_decoder into tests/fixtures/asterix/cat021_re_layout_reference.json."""
    data = (FIXTURES / "cat021_re_layout.ast").read_bytes()
    assert data[3:10] == bytes([0xC5, 0x1D, 0x31, 0x01, 0x43, 0x23, 0x04])  # FSPEC: FRN 48 (RE) set
    _as_decoded_by_asterix_decoder(data, FIXTURES / "cat021_re_layout_reference.json")
    f = asterix.cat021_fields(data, asterix.decode(data))
    assert f["edition"].tolist() == ["2", "2"] and f["ground"].tolist() == [0, 1]


REAL = os.environ.get("RADAR_BIAS_CAT21_SAMPLE")  # install/sample_data/cat21_re.ast of CroatiaControlLtd/asterix


@pytest.mark.skipif(not REAL, reason="the real cat21_re.ast is in no asterix_decoder release on PyPI (MANIFEST.in takes "
                    "only *.raw and *.pcap from install/sample_data): set RADAR_BIAS_CAT21_SAMPLE to its path")
def test_the_real_cat21_re_recording():
    """The real file against asterix_decoder's decoding of it (tests/fixtures/asterix/cat21_re_reference.json)
    and the values decoded by hand from the CAT021 2.x specification (the records carry an RE field)."""
    data = Path(REAL).read_bytes()
    _as_decoded_by_asterix_decoder(data, FIXTURES / "cat21_re_reference.json")
    d = asterix.decode(data)
    f = asterix.cat021_fields(data, d)
    assert not d.rejects and f["edition"].tolist() == ["2", "2"]
    assert (f["sac"].tolist(), f["sic"].tolist(), f["address"].tolist()) == ([0, 0], [1, 1], [1, 2])
    np.testing.assert_array_equal(f["tod_s"], [0x384176 / 128, 0x384195 / 128])  # I021/073: no I021/071 in the file
    np.testing.assert_allclose(f["lat_deg"], [0x2BB73E * 180 / 2**23, 0x2BB73A * 180 / 2**23])
    assert f["ground"].tolist() == [1, 1] and f["nucp_nic"].tolist() == [0, 0] and f["nacp"].tolist() == [-1, -1]
