"""SQL stages on hand-written plots: the rows that come out, edge cases included."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np
import pyarrow as pa
import pytest

from pipeline import schemas
from pipeline.formats.rawlogs import RawFile
from pipeline.run import run_stages
from pipeline.sites import Site
from pipeline.warehouse import Warehouse

T0 = datetime(2026, 3, 1, 12, 0, 0, tzinfo=timezone.utc)
SITES = [Site("KOLT", 56.9, 59.3, 300.0, 6.0, 40.0, 0.05), Site("BERZ", 57.7, 60.9, 250.0, 4.8, 55.0, 0.07)]


def plot_rows(radar, key, times_s, east, north, *, address=None, mode3a=None, track=None, t0=T0):
    east = np.broadcast_to(np.asarray(east, float), np.shape(times_s))
    north = np.broadcast_to(np.asarray(north, float), np.shape(times_s))
    return [
        {"radar": radar, "time": t0 + timedelta(seconds=float(t)), "range_m": 1e5, "azimuth_deg": 10.0,
         "altitude_ft": 30000.0, "address": address, "mode3a": mode3a, "track_number": track,
         "aircraft_key": key, "lat_deg": 57.0, "lon_deg": 60.0, "height_m": 9144.0,
         "east_m": float(e), "north_m": float(n), "up_m": 0.0}
        for t, e, n in zip(times_s, east, north)
    ]


def load(tmp_path, config, rows, **overrides):
    """Hand-written plots into a real warehouse (through its own write and commit), then the stages."""
    cfg = config.override(warehouse__path=str(tmp_path / "wh"), **overrides)
    wh = Warehouse.open(cfg.warehouse.path, create=True)
    wh.record_sites(SITES)
    for i, row in enumerate(rows):
        row["plot_id"] = (1 << 32) + i
        row["source_sha256"] = "f" * 64
    table = pa.Table.from_pylist(rows, schema=schemas.PLOTS.schema)
    raw = RawFile(tmp_path / "hand.csv", "f" * 64, 1, "csv")
    wh.write_ingested(raw, table, None)
    wh.commit_files([{"source_sha256": "f" * 64, "file_number": 1, "source": "hand", "size_bytes": 1,
                      "ingested_at": T0, "n_read": len(rows), "n_accepted": len(rows), "n_rejected": 0}])
    run_stages(wh, cfg, force=True)
    return wh


def sql(wh, query):
    con = wh.connect()
    try:
        return con.sql(query).pl()
    finally:
        con.close()


def test_tracks_gap_at_the_limit_and_across_midnight(tmp_path, config):
    rows = plot_rows("KOLT", "S:AAAAAA", [0, 60, 121], 0, 0, address="AAAAAA")  # gap 60 = limit, then 61
    late = datetime(2026, 3, 1, 23, 59, 30, tzinfo=timezone.utc)
    rows += plot_rows("KOLT", "S:BBBBBB", [0, 20, 40, 60], 0, 0, address="BBBBBB", t0=late)  # across midnight
    rows += plot_rows("BERZ", "A:0754:BERZ:17", [0, 6], 0, 0, mode3a="0754", track=17)
    wh = load(tmp_path, config, rows)
    tracks = sql(wh, "SELECT radar, aircraft_key, n_plots, mode3a, strftime(time_start, '%H:%M:%S') AS s "
                     "FROM tracks ORDER BY aircraft_key, time_start")
    assert tracks.rows() == [
        ("BERZ", "A:0754:BERZ:17", 2, "0754", "12:00:00"),
        ("KOLT", "S:AAAAAA", 2, None, "12:00:00"),
        ("KOLT", "S:AAAAAA", 1, None, "12:02:01"),
        ("KOLT", "S:BBBBBB", 4, None, "23:59:30"),
    ]
    days = sorted({p.parent.parent.name for p in wh.plots_dir.rglob("*.parquet")})
    assert days == ["day=2026-03-01", "day=2026-03-02"]  # stored by day, one track all the same


def test_tracks_take_the_first_mode3a_code_of_the_track_itself(tmp_path, config):
    # codes come and go within one key: each track's code is its own first (the plots between are
    # what tracks.sql looks at: a track's first plot, or a plot with a code after one without)
    codes = [None, "1000", None, "2000", "3000"] + [None, None, "4000", "5000"] + ["6000"] + [None]
    times = [0, 10, 20, 30, 40] + [200, 210, 220, 230] + [400] + [600]  # gaps of 160, 170 and 200 s: four tracks
    rows = [dict(r, mode3a=c) for r, c in zip(plot_rows("KOLT", "S:CCCCCC", times, 0, 0, address="CCCCCC"), codes)]
    wh = load(tmp_path, config, rows)
    tracks = sql(wh, "SELECT n_plots, mode3a, address, epoch(time_end) - epoch(time_start) AS span_s "
                     "FROM tracks ORDER BY time_start")
    assert tracks.rows() == [(5, "1000", "CCCCCC", 40.0), (4, "4000", "CCCCCC", 30.0), (1, "6000", "CCCCCC", 0.0),
                             (1, None, "CCCCCC", 0.0)]


def test_grid_cells_floor_negative_coordinates(tmp_path, config):
    rows = plot_rows("KOLT", "S:AAAAAA", [0, 1, 2, 3], [-1.0, 0.0, 19999.9, 20000.0], [5.0, -5.0, 0.0, 40000.0], address="AAAAAA")
    wh = load(tmp_path, config, rows)
    cells = sql(wh, "SELECT cell, cell_col, cell_row FROM grid ORDER BY plot_id")
    assert cells.rows() == [("20000_E-1_N0", -1, 0), ("20000_E0_N-1", 0, -1), ("20000_E0_N0", 0, 0), ("20000_E1_N2", 1, 2)]


def _straight(n=40, dt=6.0, speed=200.0, heading_deg=90.0, e0=0.0, n0=0.0):
    t = np.arange(n) * dt
    h = np.radians(heading_deg)
    return t, e0 + speed * t * np.sin(h), n0 + speed * t * np.cos(h)


def test_encounters_pair_mode_s_and_tell_apart_same_mode3a_far_apart(tmp_path, config):
    t, e, n = _straight()
    rows = plot_rows("KOLT", "S:ABCDEF", t, e, n, address="ABCDEF")
    # BERZ sees it 3 s later (600 m further east along its path) and 600 m off to the north
    rows += plot_rows("BERZ", "S:ABCDEF", t + 3, e + 600, n + 600, address="ABCDEF")
    # two aircraft squawking 0754 at once, 100 km apart; BERZ track 5 is the same aircraft as KOLT track 17
    rows += plot_rows("KOLT", "A:0754:KOLT:17", t, e, n + 50_000, mode3a="0754", track=17)
    rows += plot_rows("BERZ", "A:0754:BERZ:5", t + 2, e + 400, n + 50_300, mode3a="0754", track=5)
    rows += plot_rows("BERZ", "A:0754:BERZ:9", t + 1, e, n + 150_000, mode3a="0754", track=9)
    # a Mode S pair overlapping only 60 s: no encounter
    rows += plot_rows("KOLT", "S:111111", t, e, n - 50_000, address="111111")
    rows += plot_rows("BERZ", "S:111111", t + t[-1] - 60, e, n - 50_000, address="111111")
    wh = load(tmp_path, config, rows)
    enc = sql(wh, "SELECT encounter_id, aircraft_key, n_radars, median_separation_m FROM encounters ORDER BY aircraft_key")
    assert enc["aircraft_key"].to_list() == ["A:0754:BERZ:5", "A:0754:KOLT:17", "S:ABCDEF", "S:ABCDEF"]
    assert enc["n_radars"].to_list() == [2, 2, 2, 2]
    assert enc["encounter_id"].n_unique() == 2
    # separations from the time alignment: b interpolated at a's times, so the 3 s lag costs nothing
    sep = dict(zip(enc["aircraft_key"], enc["median_separation_m"]))
    assert sep["S:ABCDEF"] == pytest.approx(600.0, abs=1e-6)
    assert sep["A:0754:KOLT:17"] == pytest.approx(300.0, abs=1e-6)
    plots = sql(wh, "SELECT encounter_id, count(*) AS n, min(part) = max(part) AS one_part FROM encounter_plots GROUP BY ALL")
    assert sorted(plots["n"].to_list()) == [80, 80] and all(plots["one_part"])


def test_segments_split_at_turns_and_ignore_the_north_wrap(tmp_path, config):
    # northbound, zig-zagging 1 m about heading 0 (359.99 / 0.01 degrees), then a 90 degree turn, then east
    t1, e1, n1 = _straight(n=30, heading_deg=0.0)
    e1 = e1 + np.where(np.arange(30) % 2 == 0, 1.0, -1.0)
    turn_t = t1[-1] + 6.0 * np.arange(1, 16)
    angle = np.radians(np.linspace(0, 90, 17)[1:-1])
    radius = 200.0 * 90.0 / np.radians(90.0)
    e_turn = e1[-1] + radius * (1 - np.cos(angle))
    n_turn = n1[-1] + radius * np.sin(angle)
    t3, e3, n3 = _straight(n=30, heading_deg=90.0, e0=e_turn[-1] + 1200.0, n0=n_turn[-1])
    t3 = t3 + turn_t[-1] + 6.0
    times = np.concatenate([t1, turn_t, t3])
    rows = plot_rows("KOLT", "S:ABCDEF", times, np.concatenate([e1, e_turn, e3]), np.concatenate([n1, n_turn, n3]),
                     address="ABCDEF")
    wh = load(tmp_path, config, rows)
    seg = sql(wh, "SELECT n_plots, heading_deg, length_m FROM segments ORDER BY time_start")
    assert seg.height == 2
    headings = seg["heading_deg"].to_list()
    assert min(headings[0], 360 - headings[0]) < 0.5 and abs(headings[1] - 90.0) < 0.5
    assert all(n >= 25 for n in seg["n_plots"])


def test_encounter_separation_brackets_match_a_brute_force(tmp_path, config):
    """The time alignment's median separation against a plain loop over track a's plots: b's
    plot at or before and the next one at or after each instant, a plot of b at the same instant
    taken as both, of two plots of b at one instant the first by plot_id, gaps at the track limit
    bridged, and b's plots outside the overlap used. b flies a curve, so a wrong bracket
    interpolates to another point."""
    gap = config.tracks.gap_limit_s
    # track a (BERZ: the pair's first radar by name): off b's instants, a gap at the limit, on b's
    # instants, a gap at the limit, off b's instants; track b (KOLT) every 6 s, from before a's start
    # to after its end, so that the first and last brackets reach outside the overlap
    ta = np.concatenate([np.arange(31.0, 200.0, 7.0), np.arange(258.0, 481.0, 6.0), np.arange(540.0, 599.0, 5.0)])
    tb = np.arange(0.0, 601.0, 6.0)
    assert np.diff(ta).max() == gap

    def b_path(t):
        return 200.0 * t, 100.0 + 0.5 * t + 0.002 * t**2

    rows = plot_rows("BERZ", "S:ABCDEF", ta, 200.0 * ta, 0.0, address="ABCDEF")
    rows += plot_rows("KOLT", "S:ABCDEF", tb, *b_path(tb), address="ABCDEF")
    # a second plot of b at each of its instants, 500 m off, later by plot_id (a median would not
    # notice one wrong bracket)
    rows += plot_rows("KOLT", "S:ABCDEF", tb, b_path(tb)[0], b_path(tb)[1] + 500.0, address="ABCDEF")
    wh = load(tmp_path, config, rows)
    (got,) = sql(wh, "SELECT DISTINCT median_separation_m FROM encounters")["median_separation_m"].to_list()

    start, end = max(ta[0], tb[0]), min(ta[-1], tb[-1])
    separations = []
    for t in ta[(ta >= start) & (ta <= end)]:
        t0, t1 = tb[tb <= t].max(), tb[tb >= t].min()
        if t1 - t0 <= gap:
            w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
            (e0, n0), (e1, n1) = b_path(t0), b_path(t1)
            separations.append(np.hypot(200.0 * t - (e0 + w * (e1 - e0)), n0 + w * (n1 - n0)))
    assert len(separations) == ((ta >= start) & (ta <= end)).sum() == ta.size
    assert got == pytest.approx(float(np.median(separations)), abs=1e-6)
