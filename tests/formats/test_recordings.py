"""ASTERIX recording formats recognised from the content: each recorder's wrapper around the
simulator's raw blocks gives the same plots as the raw blocks; resynchronisation survives
repeated junk; an unknown binary file is one reject, never CSV."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import polars as pl
import pytest

from pipeline.formats import asterix, captures, recordings
from pipeline.ingest import ingest
from pipeline.simulation.files import asterix_blocks
from pipeline.simulation.simulate import SCENARIOS, simulate
from pipeline.warehouse import Warehouse

WRAPPERS = [("gps", True), ("gps", False), ("final", True), ("ioss-seq", True), ("oradis", True), ("hdlc", True), ("rff", True)]


@pytest.fixture(scope="module")
def simulated():
    """A small simulated network: one radar's CAT048/CAT034 blocks (with their times) and the sites."""
    scenario = dataclasses.replace(SCENARIOS["tiny"], hours=0.15, n_flights=12)
    sim = simulate(scenario, 11)
    site = sim.scenario.radars[0].site
    part = sim.plots.filter(pl.col("radar") == site.id).sort("time_s")
    blocks = asterix_blocks(part, site)
    return {"sites": [r.site for r in sim.scenario.radars], "blocks": blocks, "n_plots": part.height}


def _plots(path, sites, config, tmp_path):
    wh = Warehouse.open(tmp_path / f"wh-{path.name}", create=True)
    result = ingest([path], sites, wh, config)
    f = result.files[0]
    assert f.status == "ingested" and f.n_read == f.n_accepted + f.n_rejected
    plots = wh.connect().sql(
        "SELECT radar, time, range_m, azimuth_deg, altitude_ft, address, mode3a, track_number FROM plots ORDER BY time, range_m"
    ).pl()
    rejects = wh.connect().sql("SELECT location, reason FROM rejects ORDER BY location").fetchall()
    return plots, f, rejects


@pytest.mark.parametrize("fmt,header", WRAPPERS, ids=[f"{f}{'' if h else '-headerless'}" for f, h in WRAPPERS])
def test_each_wrapper_gives_the_raw_blocks_plots(simulated, tmp_path, config, fmt, header):
    blocks = [b for _, b in simulated["blocks"]]
    tod = [t % 86400 for t, _ in simulated["blocks"]]
    raw = tmp_path / "radar_2026-03-01.ast"
    raw.write_bytes(b"".join(blocks))
    wrapped = tmp_path / f"radar_2026-03-01.{fmt}"  # not an ASTERIX suffix: recognised from the content
    wrapped.write_bytes(recordings.wrap(blocks, fmt, tod, header=header))
    assert recordings.recognise(wrapped.read_bytes()) == (fmt, recordings.GPS_HEADER if fmt == "gps" and header else
                                                          recordings.RFF_HEADER if fmt == "rff" else 0)
    expected, f_raw, _ = _plots(raw, simulated["sites"], config, tmp_path)
    got, f, rejects = _plots(wrapped, simulated["sites"], config, tmp_path)
    assert expected.height == simulated["n_plots"] and f_raw.n_rejected == 0
    assert got.equals(expected)
    assert (f.n_read, f.n_accepted, f.n_rejected, f.n_service) == (f_raw.n_read, f_raw.n_accepted, 0, f_raw.n_service)
    assert rejects == []


def test_recorder_time_stamps_are_kept(simulated):
    blocks = [b for _, b in simulated["blocks"]]
    tod = [round(t % 86400 * 128) / 128 for t, _ in simulated["blocks"]]
    for fmt, step in (("gps", 1 / 128), ("final", 0.01), ("ioss-seq", 0.01)):
        framed = recordings.frames(recordings.wrap(blocks, fmt, tod), fmt, recordings.GPS_HEADER if fmt == "gps" else 0)
        assert len(framed.offsets) == len(blocks) and not framed.rejects
        np.testing.assert_allclose(framed.tod_s, tod, atol=step / 2 + 1e-9)


def test_the_gps_layout_of_a_real_recording_reads_whole_and_headerless(samples, tmp_path, config):
    """The real CAT048/CAT034 blocks of asterix_decoder's sample capture, wrapped as Croatia
    Control's recorder writes them (a 2200-byte 0xCD header, a 10-byte trailer after each
    block): every record, with and without the header; read as raw blocks the headerless
    body still gives every record (one reject per trailer)."""
    cap = captures.read_capture(samples["pcap"])
    blocks = [b for o, n in cap.payloads() for b in recordings.split_blocks(samples["pcap"][o:o + n])]
    raw = b"".join(blocks)
    n_records = len(asterix.decode(raw).records[48]["offset"])
    assert len(blocks) == 120 and n_records == 128
    body = recordings.wrap(blocks, "gps", [float(k) for k in range(len(blocks))], header=False)
    for data, start in ((b"\xcd" * 2200 + body, 2200), (body, 0)):
        assert recordings.recognise(data) == ("gps", start)
        framed = recordings.frames(data, "gps", start)
        d = asterix.decode(data, framed.payloads())
        assert len(d.records[48]["offset"]) == n_records and not d.rejects and not framed.rejects
        ours = asterix.cat048_fields(data, d)
        theirs = asterix.cat048_fields(raw, asterix.decode(raw))
        for k in ("sac", "sic", "tod_s", "range_m", "azimuth_deg", "mode3a_code", "fl", "address", "track_number"):
            np.testing.assert_array_equal(ours[k], theirs[k], err_msg=k)
        assert len(d.records[34]["offset"]) == 34
    d = asterix.decode(body)  # no framing: the decoder's own resynchronisation
    assert len(d.records[48]["offset"]) == n_records
    trailers = np.cumsum([len(b) + 10 for b in blocks]) - 10
    assert [o for o, _ in d.rejects] == trailers.tolist()  # one per trailer, the last one left over at the end
    assert all("10 byte(s) skipped" in r for _, r in d.rejects[:-1])
    assert d.rejects[-1][1].startswith("data block length field says")


def test_resynchronisation_survives_repeated_junk():
    """Junk after every block and runs of padding: every record read, one reject per piece of
    junk at its byte offset."""
    n = 40
    data = asterix.encode_cat048(25, 3, 3600 + np.arange(n) * 0.5, np.linspace(1e4, 2e5, n), np.linspace(0, 350, n),
                                 np.full(n, 350.0), np.arange(n) + 0x400000, np.full(n, 0o1234), np.arange(n), records_per_block=2)
    blocks = recordings.split_blocks(data)
    junk = [b"\x11\xd2\x8f\x0a\x00\x00\x00\x01\x17\x00", b"\xcd" * 300, b"\x30\xff\xff\x00", b"\x00" * 7]
    out, where = bytearray(), []
    for k, block in enumerate(blocks):
        out += block
        if k < len(blocks) - 1:
            where.append(len(out))
            out += junk[k % len(junk)]
    d = asterix.decode(bytes(out))
    assert len(d.records[48]["offset"]) == n
    assert [o for o, _ in d.rejects] == where
    assert [int(r.split("; ")[1].split(" ")[0]) for _, r in d.rejects] == [len(junk[k % len(junk)]) for k in range(len(where))]


def test_a_wrapped_file_with_a_bad_frame_is_one_reject_per_piece():
    blocks = recordings.split_blocks(asterix.encode_cat048(25, 3, [10.0 + k for k in range(12)], [1e5] * 12, [10.0] * 12,
                                                           records_per_block=1))
    good = recordings.wrap(blocks, "final", [10.0 + k for k in range(12)])
    frame = len(good) // 12
    bad = good[:3 * frame] + b"\xcd" * 50 + good[3 * frame:7 * frame] + good[7 * frame:7 * frame + 5] + good[8 * frame:]
    framed = recordings.frames(bad, "final", 0)
    assert len(framed.offsets) == 11
    assert [o for o, _ in framed.rejects] == [3 * frame, 7 * frame + 50]
    assert framed.rejects[0][1] == "no FINAL frame; 50 byte(s) skipped to the next frame"


def test_asterix_over_802_3_llc(samples):
    raw = samples["cat048"]
    blocks = recordings.split_blocks(raw)
    pcap = captures.write_pcap(blocks, [1.7e9 + k for k in range(len(blocks))], lans=2, llc=True)
    cap = captures.read_capture(pcap)
    assert not cap.rejects and len(cap.offsets) == 2 * len(blocks) and cap.copy_of.count(-1) == len(blocks)
    d = asterix.decode(pcap, cap.payloads())
    n = len(asterix.decode(raw).records[48]["offset"])
    assert len(d.records[48]["offset"]) == 2 * n and not d.rejects
    # a cut 802.3 frame is a reject that says so, not "not IP"
    cut = bytearray(captures.write_pcap(blocks[:1], [1.7e9], llc=True))
    cut[24 + 16 + 12:24 + 16 + 14] = (len(blocks[0]) + 300).to_bytes(2, "big")
    cap = captures.read_capture(bytes(cut))
    assert not cap.offsets and "802.3 frame says" in cap.rejects[0][1]


def test_an_unknown_binary_file_is_one_reject_never_csv(tmp_path, config):
    rng = np.random.default_rng(5)
    sites = [SCENARIOS["tiny"].radars[0].site]
    for name in ("unknown.bin", "unknown.csv", "unknown.ast"):
        path = tmp_path / "in" / name
        path.parent.mkdir(exist_ok=True)
        path.write_bytes(bytes([0, 0, 0, 7]) + rng.integers(0, 256, 5000, dtype=np.uint8).tobytes())
        wh = Warehouse.open(tmp_path / f"wh-{name}", create=True)
        f = ingest([path], sites, wh, config).files[0]
        assert f.status == "unreadable"
        rows = wh.connect().sql("SELECT location, reason FROM rejects").fetchall()
        assert len(rows) == 1 and rows[0][0] == "file"
        assert rows[0][1].startswith(f"{name}: not a recognised ASTERIX recording format (tried: pcap, pcapng, raw data blocks, GPS")
        assert "HDLC" in rows[0][1] and "UTF-8" not in rows[0][1]


def test_a_gps_recording_named_csv_is_read_as_asterix(simulated, tmp_path):
    blocks = [b for _, b in simulated["blocks"]]
    path = tmp_path / "export_2026-03-01.csv"
    path.write_bytes(recordings.wrap(blocks, "gps", [t % 86400 for t, _ in simulated["blocks"]]))
    sites = tmp_path / "sites.toml"
    from pipeline.sites import sites_to_toml

    sites.write_text(sites_to_toml(simulated["sites"]))
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "ingest", str(path), "--radars", str(sites),
                           "--warehouse", str(tmp_path / "wh")], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    (n,) = Warehouse.open(tmp_path / "wh").connect().execute("SELECT count(*) FROM plots").fetchone()
    assert n == simulated["n_plots"]
