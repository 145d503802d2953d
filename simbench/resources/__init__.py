"""The files simbench ships as package data: built-in scenarios, model configs, reference models.

They live in this package (``simbench/resources/{scenarios,models}/``) so that an installed
wheel has them; a checkout's top-level ``scenarios`` and ``models`` are symlinks to them, so
the paths in the docs (``scenarios/correlated.toml``, ``models/mapper-lrpd.toml``) work there.
Every reader finds them through `importlib.resources`, never through the source tree.

Layout::

    scenarios/<name>.toml            built-in scenarios (`simbench.scenario.load_scenario`)
    scenarios/examples/              an example scenario and the SUMO network it reads
    models/<mapper|predictor>-*.toml model configs the bench builds on
    models/reference/<preset>/<name> reference checkpoints (`simbench.bench.reference`)
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from simbench.errors import InputFileError


def resources_dir() -> Path:
    """The directory of simbench's package data.

    Raises `InputFileError` when simbench is imported from somewhere that is not a directory
    (a zip archive): the scenarios and models are read, and references written, as files.
    """
    root = files(__name__)
    if not isinstance(root, Path):
        raise InputFileError(
            f"simbench's package data is not a directory ({root}); install simbench with pip "
            "(a wheel installs as files) instead of importing it from an archive"
        )
    return root


def scenarios_dir() -> Path:
    """The built-in scenarios: ``<name>.toml`` files (``scenarios/`` in a checkout)."""
    return resources_dir() / "scenarios"


def models_dir() -> Path:
    """The model configs ``mapper-<head>.toml`` and ``predictor-*.toml`` (``models/``)."""
    return resources_dir() / "models"


def reference_root() -> Path:
    """The reference checkpoints, ``<preset>/<name>/`` (``models/reference/``)."""
    return models_dir() / "reference"


__all__ = ["models_dir", "reference_root", "resources_dir", "scenarios_dir"]
