"""Versions: immutable, numbered, atomic; the latest views; the README table reference."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow as pa
import pytest

from pipeline import schemas
from pipeline.run import run_estimate


def _digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*.parquet"))}


def test_versions_are_immutable_and_latest_is_newest(tiny_network, dask_client):
    wh, cfg = tiny_network["warehouse"], tiny_network["config"]
    first = run_estimate(wh, cfg, "parametric", variant="linearized", client=dask_client)
    v1_files = _digest(wh.version_dir("radar_bias", first.version))
    second = run_estimate(wh, cfg, "parametric", variant="nonlinear", client=dask_client)
    assert second.version == first.version + 1
    assert _digest(wh.version_dir("radar_bias", first.version)) == v1_files
    con = wh.connect()
    try:
        latest = set(con.sql("SELECT DISTINCT version FROM radar_bias_latest").fetchall())
        catalog = con.sql("SELECT version, variant, gauge, config_sha256, input_fingerprint FROM versions ORDER BY version").fetchall()
        n_field = con.execute(f"SELECT count(*) FROM bias_field WHERE version = {second.version}").fetchone()[0]
    finally:
        con.close()
    assert latest == {(second.version,)}
    assert [row[1] for row in catalog[-2:]] == ["linearized", "nonlinear"]
    assert all(row[2] and len(row[3]) == 64 and len(row[4]) == 64 for row in catalog)
    assert n_field > 0


def test_failed_publish_leaves_nothing(tiny_network):
    wh = tiny_network["warehouse"]
    before_catalog = wh.read_catalog().num_rows
    before_dirs = sorted(p.name for p in (wh.root / "bias" / "radar_bias").glob("version=*")) if (wh.root / "bias").exists() else []
    bad = pa.table({"version": [0], "radar": ["KOLT"]})  # lacks columns: the schema check refuses it
    with pytest.raises(schemas.SchemaError):
        wh.publish(bad, bad, {})
    assert wh.read_catalog().num_rows == before_catalog
    after_dirs = sorted(p.name for p in (wh.root / "bias" / "radar_bias").glob("version=*")) if (wh.root / "bias").exists() else []
    assert after_dirs == before_dirs
    assert [p.name for p in (wh.root / "_tmp").iterdir() if not p.name.startswith("duckdb-")] == []  # no staging folder left
    # (duckdb-<pid>: a process's DuckDB spill folder, removed when its command ends)


def test_readme_table_reference_is_generated_from_the_schemas():
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert schemas.markdown() in readme
