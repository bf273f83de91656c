"""radar-bias: estimate and correct the systematic errors of ATC radars from their own plots."""

from importlib.metadata import PackageNotFoundError, version as _version
from pathlib import Path

try:
    __version__ = _version("radar-bias")
except PackageNotFoundError:  # running from a checkout that was not installed
    __version__ = "0.0.0+checkout"


def resource_dir(name: str) -> Path:
    """The folder of the project's `sql/` or `conf/` files, installed or in a checkout."""
    here = Path(__file__).resolve().parent
    for candidate in (here / name, here.parent / name):
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(f"the radar-bias '{name}' folder is missing from {here}; reinstall the package")
