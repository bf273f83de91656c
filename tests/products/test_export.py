"""The tracker export: CAT063 bytes by hand, the file decoded by an independent decoder
(asterix_decoder from PyPI in a separate environment), JSON and CSV, from a published version."""

from __future__ import annotations

import json
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path

import pyarrow as pa
import pytest

from pipeline import schemas
from pipeline.products.export import (AZIMUTH_LSB_DEG, GAIN_LSB_PPM, RANGE_LSB_M, TIME_LSB_S, ExportError,
                                      cat063_block, cat063_record)
from pipeline.warehouse import Warehouse

ROOT = Path(__file__).parents[2]
AT = datetime(2026, 3, 6, 12, 30, 15, 500000, tzinfo=timezone.utc)
KOLT = {"radar": "KOLT", "range_bias_m": 120.3, "range_gain_ppm": None, "azimuth_bias_deg": 0.153, "time_bias_s": None}


def test_a_record_byte_by_byte():
    # FSPEC: FRN 1 (010), 3 (030), 4 (050), 7 (080), FX; FRN 8 (081).  ToD 45015.5 s * 128 = 0x57EBC0;
    # SRG 0 (gain not estimated); SRB round(120.3 / (1852 / 128)) = 8; SAB round(0.153 / (360 / 2^16)) = 28
    expected = bytes.fromhex("B380" "0709" "57EBC0" "1901" "0000" "0008" "001C")
    assert cat063_record(KOLT, 25, 1, (7, 9), 45015.5) == expected
    block = cat063_block([KOLT], {"KOLT": (25, 1)}, (7, 9), AT)
    assert block == bytes((63, 0, 3 + len(expected))) + expected


def test_out_of_range_and_unaddressable_radars_are_errors():
    with pytest.raises(ExportError, match="KOLT azimuth_bias_deg = 200 is outside"):
        cat063_record({**KOLT, "azimuth_bias_deg": 200.0}, 25, 1, (0, 0), 0.0)
    with pytest.raises(ExportError, match="no radar of the version has a SAC/SIC"):
        cat063_block([KOLT], {"KOLT": None}, (0, 0), AT)


def published(tmp_path, rows, psr: bool = False):
    """A warehouse with sites (ingested from a two-plot CSV) and one hand-made version."""
    sites = tmp_path / "sites.toml"
    sites.write_text("\n".join(
        f'[[radar]]\nid = "{rid}"\nlat_deg = {lat}\nlon_deg = 60.0\nalt_m = 300.0\nrotation_s = 6.0\n'
        f'sigma_range_m = 40.0\nsigma_azimuth_deg = 0.05\n' + (f"sac = 25\nsic = {sic}\n" if sic else "")
        for rid, lat, sic in (("KOLT", 56.9, 1), ("BERZ", 57.7, 2), ("NOID", 56.1, None))))
    csv = tmp_path / "plots.csv"
    csv.write_text("radar,time,range_m,azimuth_deg,altitude_ft\nKOLT,2026-03-06T10:00:00Z,50000,10,30000\n"
                   "BERZ,2026-03-06T10:00:01Z,60000,200,30000\n")
    from pipeline.config import load_config
    from pipeline.run import run_ingest

    cfg = load_config().override(warehouse__path=str(tmp_path / "wh"))
    wh = Warehouse.from_config(cfg, create=True)
    run_ingest([csv], sites, wh, cfg)
    full = [{c: r.get(c) for c in schemas.RADAR_BIAS.names} | {"version": 0, "algorithm": "parametric",
                                                                  "n_tracks": 1, "n_plots": 1} for r in rows]
    table = pa.Table.from_pylist(full, schema=schemas.RADAR_BIAS.schema)
    version = wh.publish(table, schemas.BIAS_FIELD.schema.empty_table(),
                         {"algorithm": "parametric", "variant": "nonlinear", "terms": "range,gain,azimuth,time",
                          "gauge": "test", "time_from": AT, "time_to": AT, "n_plots": 2})
    return wh, version, cfg


ROWS = [
    {"radar": "KOLT", "range_bias_m": 120.3, "range_bias_sd_m": 0.4, "range_gain_ppm": 412.0, "range_gain_sd_ppm": 5.0,
     "azimuth_bias_deg": 0.153, "azimuth_bias_sd_deg": 0.0003, "time_bias_s": 1.4987, "time_bias_sd_s": 0.001},
    {"radar": "BERZ", "range_bias_m": -60.7, "range_bias_sd_m": 0.4, "range_gain_ppm": -251.0, "range_gain_sd_ppm": 5.0,
     "azimuth_bias_deg": -0.0802, "azimuth_bias_sd_deg": 0.0003, "time_bias_s": -2.0004, "time_bias_sd_s": 0.001},
    {"radar": "NOID", "range_bias_m": 40.0, "range_bias_sd_m": 0.4, "azimuth_bias_deg": 0.2, "azimuth_bias_sd_deg": 0.0003},
]


def test_json_and_csv_from_the_command_line(tmp_path):
    from click.testing import CliRunner

    from pipeline.cli import main

    wh, version, _ = published(tmp_path, ROWS)
    cli = ["export", "--version", str(version), "--warehouse", str(wh.root)]
    done = CliRunner().invoke(main, [*cli, "--format", "json", "--out", str(tmp_path / "b.json")])
    assert done.exit_code == 0, done.output
    doc = json.loads((tmp_path / "b.json").read_text())
    radars = {r["radar"]: r for r in doc["radars"]}
    assert doc["version"] == version and radars["KOLT"]["sac"] == 25 and radars["KOLT"]["sic"] == 1
    assert radars["BERZ"]["time_bias_s"] == -2.0004 and radars["NOID"]["range_gain_ppm"] is None
    done = CliRunner().invoke(main, [*cli, "--format", "csv", "--out", str(tmp_path / "b.csv")])
    lines = (tmp_path / "b.csv").read_text().splitlines()
    assert done.exit_code == 0 and lines[0].startswith("version,algorithm,radar,sac,sic,") and len(lines) == 4
    bad = CliRunner().invoke(main, [*cli, "--format", "cat063", "--out", str(tmp_path / "x"), "--sdps", "300/1"])
    assert bad.exit_code == 1 and not (tmp_path / "x").exists()


@pytest.fixture(scope="session")
def asterix_decoder_python(pytestconfig) -> Path:
    """A separate environment with asterix_decoder 0.7.11 from PyPI (built from its source: about
    30 s once; kept in pytest's cache)."""
    venv = Path(pytestconfig.cache.mkdir("asterix_decoder_venv"))
    python = venv / "bin" / "python"
    if subprocess.run([str(python), "-c", "import asterix"], capture_output=True).returncode != 0 if python.exists() else True:
        made = subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], capture_output=True, text=True)
        assert made.returncode == 0, made.stderr
        done = subprocess.run([str(python), "-m", "pip", "install", "-q", "asterix_decoder==0.7.11"],
                              capture_output=True, text=True, timeout=900)
        assert done.returncode == 0, f"could not install asterix_decoder from PyPI: {done.stderr[-500:]}"
    return python


@pytest.mark.slow
@pytest.mark.network
def test_cat063_decoded_by_an_independent_decoder(tmp_path, asterix_decoder_python):
    """Every value asterix_decoder reads back equals the version's to half the item's LSB; the
    radar without SAC/SIC is left out with a warning; items of terms not estimated are absent."""
    wh, version, _ = published(tmp_path, ROWS)
    out = tmp_path / "biases.c063"
    done = subprocess.run([sys.executable, "-m", "pipeline.cli", "export", "--version", str(version), "--format",
                           "cat063", "--out", str(out), "--sdps", "25/200", "--warehouse", str(wh.root)],
                          capture_output=True, text=True, env={"PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr
    assert "left out (no sac/sic in the sites file): NOID" in done.stderr
    decoded = subprocess.run([str(asterix_decoder_python), str(ROOT / "jobs" / "cat063_decode.py"), str(out)],
                             capture_output=True, text=True, timeout=120)
    assert decoded.returncode == 0, decoded.stderr
    records = json.loads(decoded.stdout)
    assert [r["category"] for r in records] == [63, 63]
    created = wh.query("SELECT created_at FROM versions")["created_at"].item()
    by_sic = {r["I050"]["SIC"]: r for r in records}
    for sic, row in ((1, ROWS[0]), (2, ROWS[1])):
        r = by_sic[sic]
        assert r["I010"] == {"SAC": 25, "SIC": 200} and r["I050"]["SAC"] == 25
        tod = created.hour * 3600 + created.minute * 60 + created.second + created.microsecond * 1e-6
        assert abs(r["I030"]["ToD"] - tod) <= 1 / 256 + 1e-9
        # the decoder's units: TSB ms, SRG dimensionless, SRB NM, SAB deg
        assert abs(r["I070"]["TSB"] * 1e-3 - row["time_bias_s"]) <= TIME_LSB_S / 2
        assert abs(r["I080"]["SRG"] * 1e6 - row["range_gain_ppm"]) <= GAIN_LSB_PPM / 2 + 1e-6
        assert abs(r["I080"]["SRB"] * 1852.0 - row["range_bias_m"]) <= RANGE_LSB_M / 2
        assert abs(r["I081"]["SAB"] - row["azimuth_bias_deg"]) <= AZIMUTH_LSB_DEG / 2
        assert not {"I060", "I090", "I091", "I092"} & set(r)  # no status known, no PSR terms


@pytest.mark.slow
@pytest.mark.network
def test_cat063_psr_items_when_psr_terms_exist(tmp_path, asterix_decoder_python):
    """Rows with psr_* terms (issue 22's primary radar constants) get I063/090 and I063/091."""
    rows = [{**KOLT, "range_gain_ppm": 30.0, "time_bias_s": 0.0021, "psr_range_bias_m": 310.0,
             "psr_range_gain_ppm": None, "psr_azimuth_bias_deg": -0.4}]
    out = tmp_path / "psr.c063"
    out.write_bytes(cat063_block(rows, {"KOLT": (25, 1)}, (7, 9), AT))
    decoded = subprocess.run([str(asterix_decoder_python), str(ROOT / "jobs" / "cat063_decode.py"), str(out)],
                             capture_output=True, text=True, timeout=120)
    (r,) = json.loads(decoded.stdout)
    assert r["I090"]["PRG"] == 0.0 and abs(r["I090"]["PRB"] * 1852.0 - 310.0) <= RANGE_LSB_M / 2
    assert abs(r["I091"]["PAB"] + 0.4) <= AZIMUTH_LSB_DEG / 2
    assert abs(r["I070"]["TSB"] - 2.0) < 1e-9 and abs(r["I080"]["SRG"] * 1e6 - 30.0) <= GAIN_LSB_PPM / 2
