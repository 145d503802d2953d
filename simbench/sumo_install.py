"""The SUMO installation simbench runs: where its programs are, and which version it is.

simbench pins one SUMO version for the `eclipse-sumo` package (the programs netconvert,
netgenerate and sumo), `libsumo` (SUMO in this process), `traci` and `sumolib`. A program is
looked up in the `eclipse-sumo` package first, so that it is the pinned version that libsumo
matches and that a dataset's manifest records (`sumo_version`); then in ``$SUMO_HOME/bin``;
then on ``PATH``.
"""

from __future__ import annotations

import os
import shutil
from importlib import metadata
from pathlib import Path

from simbench.errors import MissingDependencyError

# The distributions whose versions decide what SUMO computes (the programs and libsumo).
SUMO_DISTRIBUTIONS = ("eclipse-sumo", "libsumo")


def package_sumo_home() -> Path | None:
    """``SUMO_HOME`` of the installed `eclipse-sumo` package, or None without it."""
    try:
        import sumo
    except ImportError:
        return None
    return Path(sumo.SUMO_HOME)


def sumo_tool(name: str) -> str:
    """The path of SUMO program `name` ("sumo", "netconvert", "netgenerate").

    Raises `MissingDependencyError` when no installation has it.
    """
    homes = [package_sumo_home(), os.environ.get("SUMO_HOME")]
    for home in homes:
        candidate = Path(home) / "bin" / name if home else None
        if candidate is not None and candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    found = shutil.which(name)
    if found is None:
        raise MissingDependencyError(f"SUMO's {name} was not found: pip install eclipse-sumo")
    return found


def sumo_env() -> dict[str, str]:
    """The environment of a SUMO child process: this one's, with ``SUMO_HOME`` set (its XML
    validation needs it) to the `eclipse-sumo` package's when it is not set."""
    env = dict(os.environ)
    home = package_sumo_home()
    if "SUMO_HOME" not in env and home is not None:
        env["SUMO_HOME"] = str(home)
    return env


def sumo_version() -> str | None:
    """The installed SUMO's version: "1.28.0" when `eclipse-sumo` and `libsumo` are both
    installed at one version, else each one installed with its own ("eclipse-sumo 1.29.0,
    libsumo 1.28.0"); None when neither is. A SUMO outside these packages is not seen."""
    found = {}
    for dist in SUMO_DISTRIBUTIONS:
        try:
            found[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
    if not found:
        return None
    if len(found) == len(SUMO_DISTRIBUTIONS) and len(set(found.values())) == 1:
        return next(iter(found.values()))
    return ", ".join(f"{dist} {version}" for dist, version in found.items())


__all__ = ["SUMO_DISTRIBUTIONS", "package_sumo_home", "sumo_env", "sumo_tool", "sumo_version"]
