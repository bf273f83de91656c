"""Which sensor made a plot: a CSV's sensor column kept as the I048/020 TYP it stands for
(report_type), as ASTERIX TYP is (the stages derive their sensor column from it: the estimate
with a PSR + SSR radar in tests/test_association.py)."""

from __future__ import annotations

from pipeline.formats import asterix
from pipeline.ingest import ingest
from pipeline.sites import Site
from pipeline.warehouse import Warehouse

SITE = Site("SYN", 45.0, 15.0, 300.0, 5.0, 40.0, 0.05, sac=25, sic=3)

SENSOR_SQL = "SELECT track_number, report_type FROM plots ORDER BY track_number"


def test_a_csv_sensor_column_becomes_the_report_type_and_a_bad_value_is_rejected(tmp_path, config):
    path = tmp_path / "sensors.csv"
    path.write_text(
        "radar,time,range_m,azimuth_deg,altitude_ft,track_number,sensor,report_type\n"
        "SYN,2026-03-01T01:00:00Z,100000,10,,1,psr,\n"
        "SYN,2026-03-01T01:00:01Z,100000,11,35000,2,SSR,\n"
        "SYN,2026-03-01T01:00:02Z,100000,12,35000,3, combined ,\n"
        "SYN,2026-03-01T01:00:03Z,100000,13,35000,4,,\n"
        "SYN,2026-03-01T01:00:04Z,100000,14,35000,5,psr,SSR+PSR\n"  # a given TYP wins
        "SYN,2026-03-01T01:00:05Z,100000,15,35000,6,radar,\n"
    )
    wh = Warehouse.open(tmp_path / "wh", create=True)
    f = ingest([path], [SITE], wh, config).files[0]
    assert (f.n_read, f.n_accepted, f.n_rejected) == (6, 5, 1)
    assert wh.connect().sql("SELECT reason FROM rejects").fetchall() == [("sensor is not psr, ssr or combined",)]
    assert wh.connect().sql(SENSOR_SQL).fetchall() == [
        (1, "PSR"), (2, "SSR"), (3, "SSR+PSR"), (4, None), (5, "SSR+PSR"),
    ]


def test_asterix_typ_gives_the_sensor(tmp_path, config):
    typ = [1, 2, 3, 5, 7]
    n = len(typ)
    data = asterix.encode_cat048(25, 3, [3600.0 + k for k in range(n)], [1e5] * n, [10.0 + k for k in range(n)],
                                 [float("nan"), 350.0, 350.0, 350.0, 350.0], [-1, -1, -1, 0xABCDEF, 0xABCDEF],
                                 [-1, 0o1234, 0o1234, -1, -1], list(range(1, n + 1)), typ)
    path = tmp_path / "typ_2026-03-01.ast"
    path.write_bytes(data)
    wh = Warehouse.open(tmp_path / "wh", create=True)
    ingest([path], [SITE], wh, config)
    assert [r[1] for r in wh.connect().sql(SENSOR_SQL).fetchall()] == [
        "PSR", "SSR", "SSR+PSR", "Mode S roll-call", "Mode S roll-call+PSR"]
