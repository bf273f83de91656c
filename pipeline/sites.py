"""Radar sites: the sites TOML (README, "Input"), validated."""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path


from pipeline.geometry import Frame

RADAR_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,31}$")
REQUIRED_KEYS = ("id", "lat_deg", "lon_deg", "alt_m", "rotation_s", "sigma_range_m", "sigma_azimuth_deg")
OPTIONAL_KEYS = ("sac", "sic", "name", "altitude_reference")
ALTITUDE_REFERENCES = ("pressure", "geometric")  # what the altitudes of a site's plots are


class SitesError(ValueError):
    """A sites file that cannot be used; the message names the site and the key."""


@dataclass(frozen=True)
class Site:
    """One radar site (README, "Input"): id, WGS-84 position, antenna rotation period, noise
    sigmas, SAC/SIC."""
    id: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    rotation_s: float
    sigma_range_m: float
    sigma_azimuth_deg: float
    sac: int | None = None
    sic: int | None = None
    name: str | None = None
    altitude_reference: str = "pressure"  # "geometric": its plots' altitudes are true heights (a test rig, references)

    @property
    def frame(self) -> Frame:
        """The site's local East-North-Up frame."""
        return Frame(self.lat_deg, self.lon_deg, self.alt_m)

    @property
    def position_key(self) -> str:
        """What a plot's position is derived from, as text: the site's latitude, longitude, height."""
        return f"{self.lat_deg!r} {self.lon_deg!r} {self.alt_m!r}"

    def to_dict(self) -> dict:
        """The site's fields as a dict."""
        return asdict(self)


def check_radar_id(radar_id: str) -> str:
    """Radar ids become parts of warehouse paths: only letters, digits, '_' and '-'."""
    if not isinstance(radar_id, str) or not RADAR_ID_PATTERN.match(radar_id):
        raise SitesError(
            f"radar id {radar_id!r} is not allowed: use 1-32 letters, digits, '_' or '-', starting with a letter or digit"
        )
    return radar_id


def _site_from_table(entry: dict, where: str) -> Site:
    if not isinstance(entry, dict):
        raise SitesError(f"{where}: each [[radar]] must be a table")
    missing = [k for k in REQUIRED_KEYS if k not in entry]
    if missing:
        raise SitesError(f"{where}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(entry) - set(REQUIRED_KEYS) - set(OPTIONAL_KEYS))
    if unknown:
        raise SitesError(f"{where}: unknown key(s) {', '.join(unknown)}")
    radar_id = check_radar_id(entry["id"])
    values = {}
    for key in REQUIRED_KEYS[1:]:
        value = entry[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise SitesError(f"radar {radar_id}: {key} must be a finite number, not {value!r}")
        values[key] = float(value)
    if not -90.0 <= values["lat_deg"] <= 90.0:
        raise SitesError(f"radar {radar_id}: lat_deg {values['lat_deg']} is outside [-90, 90]")
    if not -180.0 <= values["lon_deg"] <= 360.0:
        raise SitesError(f"radar {radar_id}: lon_deg {values['lon_deg']} is outside [-180, 360]")
    if not -500.0 <= values["alt_m"] <= 9000.0:
        raise SitesError(f"radar {radar_id}: alt_m {values['alt_m']} is not a ground site's height")
    for key in ("rotation_s", "sigma_range_m", "sigma_azimuth_deg"):
        if values[key] <= 0:
            raise SitesError(f"radar {radar_id}: {key} must be positive")
    extra = {}
    for key in ("sac", "sic"):
        if key in entry:
            if not isinstance(entry[key], int) or not 0 <= entry[key] <= 255:
                raise SitesError(f"radar {radar_id}: {key} must be an integer 0-255")
            extra[key] = entry[key]
    if "name" in entry:
        extra["name"] = str(entry["name"])
    if "altitude_reference" in entry:
        if entry["altitude_reference"] not in ALTITUDE_REFERENCES:
            raise SitesError(f"radar {radar_id}: altitude_reference must be \"pressure\" or \"geometric\", "
                             f"not {entry['altitude_reference']!r}")
        extra["altitude_reference"] = entry["altitude_reference"]
    return Site(id=radar_id, **values, **extra)


def parse_sites(data: dict, source: str = "sites file") -> list[Site]:
    """Sites from a parsed TOML document (``source`` names it in errors)."""
    radars = data.get("radar")
    if not isinstance(radars, list) or not radars:
        raise SitesError(f"{source}: no [[radar]] tables")
    sites = [_site_from_table(entry, f"{source}, radar #{i + 1}") for i, entry in enumerate(radars)]
    seen: set[str] = set()
    codes: dict[tuple[int, int], str] = {}
    for site in sites:
        if site.id in seen:
            raise SitesError(f"{source}: radar id {site.id} appears twice: keep one [[radar]] table per radar")
        seen.add(site.id)
        if site.sac is not None and site.sic is not None:
            other = codes.setdefault((site.sac, site.sic), site.id)
            if other != site.id:
                raise SitesError(f"{source}: radars {other} and {site.id} both have sac = {site.sac}, sic = {site.sic}: "
                                 "ASTERIX records could not say which radar they are from; give each its own")
    return sites


def load_sites(path: str | Path) -> list[Site]:
    """Sites from a TOML file (README, "Input"); a SitesError says what is wrong."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise SitesError(f"sites file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise SitesError(f"sites file {path} is not valid TOML: {exc}") from None
    return parse_sites(data, str(path))


def sites_to_toml(sites: list[Site]) -> str:
    """Sites as a TOML document that load_sites reads back."""
    lines = []
    for site in sites:
        lines.append("[[radar]]")
        for key, value in site.to_dict().items():
            if value is None or (key == "altitude_reference" and value == "pressure"):
                continue
            lines.append(f"{key} = {value!r}" if not isinstance(value, str) else f'{key} = "{value}"')
        lines.append("")
    return "\n".join(lines)
