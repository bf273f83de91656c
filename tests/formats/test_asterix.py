"""ASTERIX CAT048/CAT034: the decoder against an independent one on real bytes, bad input,
a fuzz run, and ingest of simulated ASTERIX and dual-LAN captures end to end."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from pipeline.formats import asterix, captures
from pipeline.formats.asterix_input import absolute_times
from pipeline.ingest import ingest
from pipeline.sites import Site
from pipeline.warehouse import Warehouse

FIXTURES = Path(__file__).parents[1] / "fixtures" / "asterix"
RHO_STEP_M = asterix.NM_M / 256
THETA_STEP = 360 / 65536


@pytest.fixture(scope="session")
def sample_pcap(samples) -> bytes:
    return samples["pcap"]


def _reference(name: str) -> pl.DataFrame:
    return pl.read_csv(FIXTURES / name, infer_schema_length=0)


def _ours(data: bytes, payloads=None) -> pl.DataFrame:
    """Our decoding as the reference's columns, in file order."""
    d = asterix.decode(data, payloads)
    f48, f34 = asterix.cat048_fields(data, d), asterix.cat034_fields(data, d)
    a = pl.DataFrame({
        "offset": f48["offset"], "category": 48, "sac": f48["sac"], "sic": f48["sic"], "tod_s": f48["tod_s"],
        "typ": f48["typ"], "rho_nm": f48["range_m"] / asterix.NM_M, "theta_deg": f48["azimuth_deg"],
        "mode3a": [f"{c:04o}" if c >= 0 else None for c in f48["mode3a_code"]],
        "m3a_v": f48["mode3a_vgl"] >> 2 & 1, "m3a_g": f48["mode3a_vgl"] >> 1 & 1, "m3a_l": f48["mode3a_vgl"] & 1,
        "m3a_present": f48["mode3a_vgl"] >= 0,
        "fl": f48["fl"], "fl_v": f48["fl_vg"] >> 1 & 1, "fl_g": f48["fl_vg"] & 1, "fl_present": f48["fl_vg"] >= 0,
        "address": [f"{x:06X}" if x >= 0 else None for x in f48["address"]], "track_number": f48["track_number"],
    })
    b = pl.DataFrame({
        "offset": f34["offset"], "category": 34, "sac": f34["sac"], "sic": f34["sic"], "tod_s": f34["tod_s"],
        "msg_type": f34["message_type"], "sector_deg": f34["sector_deg"], "rotation_s": f34["rotation_s"],
        "site_height_m": f34["site_height_m"], "site_lat_deg": f34["site_lat_deg"], "site_lon_deg": f34["site_lon_deg"],
    })
    return pl.concat([a, b], how="diagonal_relaxed").sort("offset"), d


def _num(ref: pl.DataFrame, col: str) -> np.ndarray:
    return ref[col].cast(pl.Float64, strict=False).to_numpy()


def _compare_with_reference(ours: pl.DataFrame, ref: pl.DataFrame) -> None:
    """Every field we map equal to asterix_decoder's, record by record."""
    assert ours.height == ref.height
    assert ours["category"].to_list() == ref["category"].cast(pl.Int64).to_list()
    for col in ("sac", "sic"):
        assert ours[col].to_list() == ref[col].cast(pl.Int64).to_list(), col
    np.testing.assert_array_equal(ours["tod_s"].to_numpy(), _num(ref, "tod_s"))
    is48 = (ours["category"] == 48).to_numpy()
    o48, r48 = ours.filter(pl.Series(is48)), ref.filter(pl.Series(is48))
    # both decoders give the exact scaled integers here: the steps are powers of two
    for col in ("rho_nm", "theta_deg"):
        np.testing.assert_array_equal(o48[col].fill_nan(None).cast(pl.Float64).to_numpy(), _num(r48, col), err_msg=col)
    for col in ("typ", "track_number"):
        mine = o48[col].to_numpy()
        theirs = r48[col].cast(pl.Int64, strict=False).fill_null(-1).to_numpy()
        np.testing.assert_array_equal(mine, theirs, err_msg=col)
    assert o48["mode3a"].to_list() == r48["mode3a"].to_list()
    assert o48["address"].to_list() == r48["address"].to_list()
    np.testing.assert_array_equal(o48["fl"].fill_nan(None).cast(pl.Float64).to_numpy(), _num(r48, "fl"))
    for bit, present in (("m3a_v", "m3a_present"), ("m3a_g", "m3a_present"), ("m3a_l", "m3a_present"),
                         ("fl_v", "fl_present"), ("fl_g", "fl_present")):
        mine = np.where(o48[present].to_numpy(), o48[bit].to_numpy(), -1)
        np.testing.assert_array_equal(mine, r48[bit].cast(pl.Int64, strict=False).fill_null(-1).to_numpy(), err_msg=bit)
    o34, r34 = ours.filter(~pl.Series(is48)), ref.filter(~pl.Series(is48))
    np.testing.assert_array_equal(o34["msg_type"].to_numpy(), r34["msg_type"].cast(pl.Int64).to_numpy())
    for col in ("sector_deg", "rotation_s", "site_height_m"):
        np.testing.assert_array_equal(o34[col].fill_nan(None).cast(pl.Float64).to_numpy(), _num(r34, col), err_msg=col)
    # asterix_decoder scales I034/120 by a rounded 0.00002145767 deg instead of 180/2^23:
    # up to 5e-6 deg apart at 43 deg (0.5 m); the raw integers are the same
    for col in ("site_lat_deg", "site_lon_deg"):
        mine, theirs = o34[col].fill_nan(None).cast(pl.Float64).to_numpy(), _num(r34, col)
        assert np.array_equal(np.isnan(mine), np.isnan(theirs))
        ok = ~np.isnan(mine)
        np.testing.assert_array_equal(np.round(mine[ok] / (180 / 2**23)), np.round(theirs[ok] / 0.00002145767))


def test_real_recording_matches_the_independent_decoder(sample_pcap):
    cap = captures.read_capture(sample_pcap)
    ref = _reference("cat_034_048_reference.csv.gz")
    assert cap.n_packets == 100 and not cap.rejects
    np.testing.assert_allclose(cap.times, ref.unique("packet", maintain_order=True)["packet_ts"].cast(pl.Float64), atol=1e-6)
    ours, decoded = _ours(sample_pcap, cap.payloads())
    assert not decoded.rejects
    _compare_with_reference(ours.drop("offset"), ref)
    # the two LANs: every payload exactly twice; unique plots by SAC/SIC
    copy = np.asarray(cap.copy_of)
    assert (copy >= 0).sum() == 50
    payload_of = {o: i for i, o in enumerate(cap.offsets)}
    unique = ours.filter(pl.Series([copy[payload_of[_payload_start(cap, o)]] < 0 for o in ours["offset"]]))
    counts = dict(unique.filter(pl.col("category") == 48).group_by("sic").len().iter_rows())
    assert counts == {11: 4, 12: 19, 13: 8, 14: 2, 201: 14, 204: 14, 205: 3}
    rot = unique.filter(pl.col("rotation_s").is_not_nan())
    assert rot.select("sic", "rotation_s", "site_height_m").rows() == [(12, 4.9453125, 780.0)]


def _payload_start(cap, offset: int) -> int:
    starts = np.asarray(cap.offsets)
    return int(starts[np.searchsorted(starts, offset, side="right") - 1])


@pytest.mark.parametrize("name", ["cat048", "cat034"])
def test_raw_files_match_the_independent_decoder(samples, name):
    ref = _reference(f"{name}_raw_reference.csv.gz")
    ours, decoded = _ours(samples[name])
    assert not decoded.rejects
    _compare_with_reference(ours.drop("offset"), ref)


def test_real_recording_through_ingest(sample_pcap, tmp_path, config):
    """Seven radars of SAC 25: unique plots and service messages land; second-LAN copies are rejects."""
    path = tmp_path / "cat_034_048.pcap"
    path.write_bytes(sample_pcap)
    sic_site = {11: (45.0, 15.0), 12: (43.571022, 16.406062), 13: (45.5, 14.5), 14: (44.5, 18.0),
                201: (42.8, 17.5), 204: (45.8, 16.0), 205: (44.0, 15.3)}  # only 25/12's position is known (from CAT034)
    sites = [Site(f"S{sic}", lat, lon, 780.0 if sic == 12 else 300.0, 4.9453125 if sic == 12 else 5.0, 40.0, 0.05, sac=25, sic=sic)
             for sic, (lat, lon) in sic_site.items()]
    wh = Warehouse.open(tmp_path / "wh", create=True)
    result = ingest([path], sites, wh, config)
    f = result.files[0]
    # 162 records: 128 CAT048 + 34 CAT034, each sent on both LANs; one unique CAT048 record (TYP 0) has no position
    assert (f.n_read, f.n_accepted, f.n_rejected, f.n_service) == (162, 63 + 17, 81 + 1, 17)
    assert f.notes == []  # 25/12's CAT034 rotation period and position agree with the sites file
    con = wh.connect()
    by_radar = dict(con.execute("SELECT radar, count(*) FROM plots GROUP BY 1").fetchall())
    ref = _reference("cat_034_048_reference.csv.gz").with_columns(pl.col("sic").cast(pl.Int64))
    first_copy = ref.filter(pl.col("category") == "48", pl.col("rho_nm").is_not_null()).unique(
        ["block_in_packet", "record_in_block", "sic", "tod_s", "rho_nm", "theta_deg", "track_number"]
    )  # one of the two identical copies; records without a position (TYP 0) are rejects
    assert by_radar == {f"S{sic}": n for sic, n in first_copy.group_by("sic").len().iter_rows()} 
    assert sum(by_radar.values()) == 63
    reasons = dict(con.execute(
        "SELECT CASE WHEN reason LIKE 'identical copy%' THEN 'copy' ELSE reason END, count(*) FROM rejects GROUP BY 1"
    ).fetchall())
    assert reasons == {"copy": 81, "no measured position (I048/040 absent)": 1}
    assert con.execute("SELECT count(*) FROM service_messages WHERE rotation_s IS NOT NULL").fetchone() == (1,)


# --- bad input -------------------------------------------------------------------------------------

def _blocks(n_blocks=5, per_block=4, sac=25, sic=3, t0=3600.0):
    n = n_blocks * per_block
    t = t0 + np.arange(n) * 0.1
    return asterix.encode_cat048(sac, sic, t, np.linspace(1e4, 2e5, n), np.linspace(0, 350, n), np.full(n, 350.0),
                                 np.arange(n) + 0x400000, np.full(n, 0o1234), np.arange(n), records_per_block=per_block)


def _block_offsets(data: bytes) -> list[int]:
    out, p = [], 0
    while p < len(data):
        out.append(p)
        p += int.from_bytes(data[p + 1:p + 3], "big")
    return out


def test_truncated_block():
    data = _blocks()
    starts = _block_offsets(data)
    cut = data[:-5]
    d = asterix.decode(cut)
    assert len(d.records[48]["offset"]) == 16  # four whole blocks
    assert d.rejects == [(starts[-1], d.rejects[0][1])] and "only" in d.rejects[0][1]


def test_length_field_that_lies():
    data = bytearray(_blocks())
    starts = _block_offsets(bytes(data))
    length = int.from_bytes(data[starts[1] + 1:starts[1] + 3], "big")
    data[starts[1] + 1:starts[1] + 3] = (length - 4).to_bytes(2, "big")  # says 4 bytes fewer than it holds
    d = asterix.decode(bytes(data))
    offs = d.records[48]["offset"]
    assert len(offs) == 5 * 4 - 1  # block 1's last record is cut; every other record is read
    assert [o for o, _ in d.rejects][0] > starts[1] and "past the end" in d.rejects[0][1]
    assert any("skipped" in r and o < starts[2] for o, r in d.rejects[1:])


def test_unknown_category_and_garbage_between_blocks():
    data = _blocks()
    starts = _block_offsets(data)
    cat62 = bytes((62, 0, 6, 0x80, 1, 2))
    garbage = b"\x00\xffnot asterix at all\x13\x37"
    mixed = data[:starts[2]] + cat62 + data[starts[2]:starts[4]] + garbage + data[starts[4]:]
    d = asterix.decode(mixed)
    assert len(d.records[48]["offset"]) == 20  # every CAT048 record is read
    where = {o: r for o, r in d.rejects}
    assert "category 62" in where[starts[2]]
    g = starts[4] + len(cat62)
    assert f"{len(garbage)} byte(s) skipped" in where[g]
    assert len(d.rejects) == 2


def test_capture_cut_short():
    data = _blocks()
    payloads = [data[s:e] for s, e in zip(_block_offsets(data), _block_offsets(data)[1:] + [len(data)])]
    pcap = captures.write_pcap(payloads, [1.7e9 + i for i in range(len(payloads))], lans=1)
    cap = captures.read_capture(pcap[:-10])
    assert len(cap.offsets) == 4 and len(cap.rejects) == 1 and "cut short" in cap.rejects[0][1]
    d = asterix.decode(pcap[:-10], cap.payloads())
    assert len(d.records[48]["offset"]) == 16 and not d.rejects


def test_pcapng_and_dual_lan_copies():
    data = _blocks()
    starts = _block_offsets(data)
    payloads = [data[s:e] for s, e in zip(starts, starts[1:] + [len(data)])]
    classic = captures.read_capture(captures.write_pcap(payloads, [1.7e9 + i for i in range(5)], lans=2))
    assert classic.copy_of.count(-1) == 5 and len(classic.offsets) == 10
    ng = _as_pcapng(payloads, [1.7e9 + i for i in range(5)])
    cap = captures.read_capture(ng)
    assert not cap.rejects and len(cap.offsets) == 5
    np.testing.assert_allclose(cap.times, [1.7e9 + i for i in range(5)], atol=1e-6)
    d = asterix.decode(ng, cap.payloads())
    assert len(d.records[48]["offset"]) == 20


def _as_pcapng(payloads, times) -> bytes:
    """A minimal pcapng (section header, one Ethernet interface, enhanced packets), written
    independently of captures.write_pcap."""
    import struct

    def block(btype, body):
        body += bytes(-len(body) % 4)
        return struct.pack("<II", btype, len(body) + 12) + body + struct.pack("<I", len(body) + 12)

    out = block(0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 1, 0, -1))
    out += block(1, struct.pack("<HHI", 1, 0, 65535))
    for payload, t in zip(payloads, times):
        udp = struct.pack(">HHHH", 1, 2, 8 + len(payload), 0) + payload
        ip = struct.pack(">BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 0, 0, 64, 17, 0, b"\x0a\0\0\1", b"\xe8\1\1\1") + udp
        frame = bytes(12) + b"\x08\x00" + ip
        us = int(round(t * 1e6))
        out += block(6, struct.pack("<IIIII", 0, us >> 32, us & 0xFFFFFFFF, len(frame), len(frame)) + frame)
    return out


def test_invalid_and_garbled_codes_are_null():
    """I048/090 with V or G set, and I048/070 with V, G or L set, give no altitude / code."""
    data = bytearray(asterix.encode_cat048(25, 3, [10.0] * 4, [1e5] * 4, [10.0] * 4, [350.0] * 4, [-1] * 4, [0o777] * 4, [-1] * 4))
    d = asterix.decode(bytes(data))
    at070, at090 = d.columns(48)["070"], d.columns(48)["090"]
    for k, (bit070, bit090) in enumerate([(0, 0), (0x80, 0x80), (0x40, 0x40), (0x20, 0)]):
        data[at070[k]] |= bit070
        data[at090[k]] |= bit090
    f = asterix.cat048_fields(bytes(data), asterix.decode(bytes(data)))
    assert f["mode3a_valid"].tolist() == [True, False, False, False]
    assert f["fl_valid"].tolist() == [True, False, False, True]


def test_midnight_roll_over():
    tod = np.array([86399.0, 86399.9, 0.2, 1.0])
    t = absolute_times(tod, np.full(4, np.nan), __import__("datetime").date(2026, 3, 1))
    day = 1772323200.0  # 2026-03-01T00:00:00Z
    np.testing.assert_allclose(t, [day + 86399.0, day + 86399.9, day + 86400.2, day + 86401.0])
    ref = np.array([day + 86400.5] * 4)  # captured just after midnight: late records belong to the day before
    np.testing.assert_allclose(absolute_times(tod, ref, None), t)


# --- fuzz --------------------------------------------------------------------------------------------

_VALID = _blocks(6, 5) + asterix.encode_cat034_north_markers(25, 3, [3600.0, 3605.0], 5.0, 45.0, 15.0, 300.0)


def _check_decoding(data: bytes, payloads=None) -> None:
    d = asterix.decode(data, payloads)
    for cat in asterix.CATEGORIES:
        offs = d.records[cat]["offset"]
        assert all(0 <= o < len(data) for o in offs)
        assert offs == sorted(offs)
    assert all(0 <= o <= len(data) for o, _ in d.rejects)
    asterix.cat048_fields(data, d)
    asterix.cat034_fields(data, d)


@settings(max_examples=3000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000))
def test_fuzz_random_bytes_never_crash(data):
    _check_decoding(data)
    cap = captures.read_capture(b"\xd4\xc3\xb2\xa1" + data)
    _check_decoding(b"\xd4\xc3\xb2\xa1" + data, [(o + 0, n) for o, n in cap.payloads()])


@settings(max_examples=2000, deadline=None)
@given(st.lists(st.tuples(st.integers(0, len(_VALID) - 1), st.integers(0, 255)), max_size=8),
       st.integers(0, len(_VALID)), st.binary(max_size=40), st.integers(0, len(_VALID)))
@pytest.mark.slow
def test_fuzz_mutated_files_never_crash(flips, cut, insert, at):
    data = bytearray(_VALID)
    for i, v in flips:
        data[i] = v
    data = bytes(data[:at]) + insert + bytes(data[at:])
    _check_decoding(data[:cut + len(insert)])
    pcap = captures.write_pcap([data[:100], data[100:]], [1.7e9, 1.7e9 + 1], lans=2)
    for end in (len(pcap), len(pcap) - 7):
        cap = captures.read_capture(pcap[:end])
        _check_decoding(pcap[:end], cap.payloads())


# --- end to end ---------------------------------------------------------------------------------------

def test_simulated_asterix_matches_the_csv_ingest(tiny_network, tmp_path_factory, config):
    """The same simulation as CSV, as per-radar .ast files, and as a dual-LAN pcap: the same plots,
    within ASTERIX's quantisation (range 1/256 NM, azimuth 360/2^16 deg, time 1/128 s)."""
    from conftest import build_network
    from pipeline.simulation.simulate import SCENARIOS

    csv = tiny_network["warehouse"].connect().sql("SELECT * FROM plots").pl()
    for fmt in ("asterix", "pcap"):
        net = build_network(tmp_path_factory, f"tiny_{fmt}", SCENARIOS["tiny"], 3, config, fmt)
        f = net["ingest"]
        copies = f.n_rejected
        assert f.n_read == f.n_accepted + f.n_rejected
        assert f.n_accepted - sum(x.n_service for x in f.files) == csv.height
        assert copies == (f.n_read // 2 if fmt == "pcap" else 0)
        ast = net["warehouse"].connect().sql("SELECT * FROM plots").pl()
        key = ["radar", "track_number", "time"]
        a, c = ast.sort(key), csv.sort(key)
        assert a["track_number"].to_list() == c["track_number"].to_list()
        assert np.abs((a["time"] - c["time"]).dt.total_microseconds().to_numpy()).max() <= 1e6 / 256 + 1
        assert np.abs(a["range_m"].to_numpy() - c["range_m"].to_numpy()).max() <= RHO_STEP_M / 2 + 1e-6
        daz = (a["azimuth_deg"].to_numpy() - c["azimuth_deg"].to_numpy() + 180) % 360 - 180
        assert np.abs(daz).max() <= THETA_STEP / 2 + 1e-9
        for col in ("altitude_ft", "address", "mode3a"):
            assert a[col].to_list() == c[col].to_list(), col
        assert set(a["report_type"].unique()) == {"Mode S roll-call", "SSR"}
        assert set(csv["report_type"].unique().to_list()) == {"SSR"}  # the CSV's sensor column: ssr


def test_raw_file_dates_from_option_or_name(tmp_path):
    """A raw .ast without a date in its name needs --date; with one, every record lands."""
    from pipeline.simulation.simulate import SCENARIOS, simulate
    from pipeline.simulation.files import write_simulation

    sim = simulate(SCENARIOS["tiny"], 4)
    files = write_simulation(sim, tmp_path / "sim", "asterix")
    one = sorted(files["logs"].glob("*.ast"))[0]
    undated = tmp_path / "undated.ast"
    undated.write_bytes(one.read_bytes())
    cli = [sys.executable, "-m", "pipeline.cli", "ingest", str(undated), "--radars", str(files["sites"])]
    first = subprocess.run([*cli, "--warehouse", str(tmp_path / "a")], capture_output=True, text=True)
    assert first.returncode == 0, first.stderr
    con = Warehouse.open(tmp_path / "a").connect()
    (n_plots,) = con.execute("SELECT count(*) FROM plots").fetchone()
    reasons = con.execute("SELECT DISTINCT reason FROM rejects").fetchall()
    assert n_plots == 0 and reasons == [("time of day cannot be dated: give --date YYYY-MM-DD (ingest.asterix_date) or put the date in the file name",)]
    bad = subprocess.run([*cli, "--warehouse", str(tmp_path / "b"), "--date", "March 1st"], capture_output=True, text=True)
    assert bad.returncode == 2 and "'March 1st' does not match the format '%Y-%m-%d'" in bad.stderr
    dated = subprocess.run([*cli, "--warehouse", str(tmp_path / "c"), "--date", "2026-03-01"], capture_output=True, text=True)
    assert dated.returncode == 0, dated.stderr
    con = Warehouse.open(tmp_path / "c").connect()
    radar = one.name.split("_")[0]
    expected = sim.plots.filter(pl.col("radar") == radar).height
    assert con.execute("SELECT count(*), min(time)::DATE FROM plots").fetchone() == (expected, __import__("datetime").date(2026, 3, 1))
    assert con.execute("SELECT count(*) FROM rejects").fetchone() == (0,)


@pytest.mark.slow
def test_windows_give_the_same_result_as_one_read(tmp_path, config):
    """Decoded in small windows (bounded memory) or whole: the same plots and rejects, also
    across midnight in a raw file (the roll-over carried from window to window)."""
    import dataclasses
    from datetime import datetime, timezone

    from pipeline.simulation.simulate import SCENARIOS, simulate
    from pipeline.simulation.files import write_simulation

    scenario = dataclasses.replace(SCENARIOS["tiny"], hours=0.5, n_flights=40,
                                   start=datetime(2026, 3, 1, 23, 45, tzinfo=timezone.utc))
    sim = simulate(scenario, 6)
    for fmt in ("asterix", "pcap"):
        files = write_simulation(sim, tmp_path / fmt, fmt)
        tables = {}
        for label, size in (("whole", 64 << 20), ("windows", 20_000)):
            wh = Warehouse.open(tmp_path / f"{fmt}-{label}", create=True)
            result = ingest([files["logs"]], _sites_of(files), wh, config.override(ingest__batch_bytes=size))
            con = wh.connect()
            tables[label] = (
                con.sql("SELECT * EXCLUDE (source_sha256) FROM plots ORDER BY plot_id").fetchall(),
                con.sql("SELECT location, reason FROM rejects ORDER BY source, location").fetchall(),
                sum(f.n_batches for f in result.files),
            )
        assert tables["windows"][2] > 3 * tables["whole"][2]
        assert tables["windows"][:2] == tables["whole"][:2]
        days = {row[2].date().isoformat() for row in tables["whole"][0]}
        assert days == {"2026-03-01", "2026-03-02"} and len(tables["whole"][0]) == sim.plots.height


def _sites_of(files):
    from pipeline.sites import load_sites

    return load_sites(files["sites"])
