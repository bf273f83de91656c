"""Configuration (every key commented, typed, overridable) and sites files (validated)."""

from __future__ import annotations

import re
import tomllib

import pytest

from pipeline.config import DEFAULT_FILE, ConfigError, load_config
from pipeline.sites import SitesError, check_radar_id, load_sites


def test_every_default_key_is_commented_and_loaded():
    lines = DEFAULT_FILE.read_text().splitlines()
    for i, line in enumerate(lines):
        if re.match(r"^[a-z_]+ = ", line):
            # the nearest line above the block of keys this key belongs to is its comment
            above = [l for l in lines[:i] if l.strip() and not re.match(r"^[a-z_]+ = ", l)]
            block = lines[lines.index(above[-1]) + 1 : i + 1] if above else []
            assert above and above[-1].startswith("#") and all(l.strip() for l in block), f"no comment: {line}"
    data = tomllib.loads(DEFAULT_FILE.read_text())
    config = load_config()
    for section, values in data.items():
        for key, value in values.items():
            loaded = getattr(getattr(config, section), key)
            assert loaded == value or (loaded != loaded and value != value), (section, key)


def test_user_file_overrides_and_errors(tmp_path):
    user = tmp_path / "mine.toml"
    user.write_text("[grid]\ncell_size_m = 10000\n")
    assert load_config(user).grid.cell_size_m == 10000.0
    user.write_text("[grid]\ncell_size = 10000\n")
    with pytest.raises(ConfigError, match=r"unknown configuration key\(s\) in \[grid\]: cell_size"):
        load_config(user)
    user.write_text('[tracks]\ngap_limit_s = "long"\n')
    with pytest.raises(ConfigError, match="tracks.gap_limit_s must be float"):
        load_config(user)
    user.write_text('[gauge]\nkind = "reference"\n')
    with pytest.raises(ConfigError, match="needs gauge.reference_radar"):
        load_config(user)
    user.write_text("[nonparametric]\nheight_refits = -1\n")
    with pytest.raises(ConfigError, match="nonparametric.height_refits must be 0"):
        load_config(user)
    user.write_text('[nonparametric]\nheight_refit_correction = "plane"\n')
    with pytest.raises(ConfigError, match="nonparametric.height_refit_correction must be"):
        load_config(user)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_override_and_record():
    config = load_config().override(warehouse__path="/data/wh", tracks__gap_limit_s=30.0)
    assert config.warehouse.path == "/data/wh" and config.tracks.gap_limit_s == 30.0
    assert config.sha256() != load_config().sha256()
    with pytest.raises(ConfigError):
        load_config().override(tracks__nope=1)


SITE = """
[[radar]]
id = "{id}"
lat_deg = {lat}
lon_deg = 59.3
alt_m = 310.0
rotation_s = 6.0
sigma_range_m = 40.0
sigma_azimuth_deg = 0.05
"""


def _sites(tmp_path, text):
    path = tmp_path / "sites.toml"
    path.write_text(text)
    return path


def test_sites_validation(tmp_path):
    assert [s.id for s in load_sites(_sites(tmp_path, SITE.format(id="KOLT", lat=56.9)))] == ["KOLT"]
    with pytest.raises(SitesError, match="appears twice"):
        load_sites(_sites(tmp_path, SITE.format(id="KOLT", lat=56.9) * 2))
    with pytest.raises(SitesError, match=r"lat_deg 96.0 is outside \[-90, 90\]"):
        load_sites(_sites(tmp_path, SITE.format(id="KOLT", lat=96.0)))
    with pytest.raises(SitesError, match="is not allowed"):
        load_sites(_sites(tmp_path, SITE.format(id="../../etc", lat=56.9)))
    with pytest.raises(SitesError, match=r"missing key\(s\) sigma_azimuth_deg"):
        load_sites(_sites(tmp_path, SITE.format(id="KOLT", lat=56.9).replace("sigma_azimuth_deg = 0.05\n", "")))
    with pytest.raises(SitesError, match="not valid TOML"):
        load_sites(_sites(tmp_path, "[[radar]\n"))


@pytest.mark.parametrize("bad", ["", "a/b", "..", "x" * 33, "-lead", "sp ace", "é"])
def test_radar_ids_that_could_escape_paths_are_refused(bad):
    with pytest.raises(SitesError):
        check_radar_id(bad)
