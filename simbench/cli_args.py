"""Argument helpers shared by subcommands: `--param KEY=VALUE`, poses, output paths."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path
from typing import Any

from simbench.errors import ConfigError, InputFileError


def parse_param(text: str) -> tuple[str, Any]:
    """`KEY=VALUE` with VALUE read as a TOML value (numbers, booleans, arrays), else a string."""
    if "=" not in text:
        raise ConfigError(f"--param expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--param expects KEY=VALUE, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def params_from_args(items: list[str] | None) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, value = parse_param(item)
        out[key] = value
    return out


def parse_pose(text: str) -> tuple[float, float, float]:
    """`X,Y,YAW` in metres and radians."""
    try:
        x, y, yaw = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"pose must be X,Y,YAW (metres, radians), got {text!r}") from None
    return x, y, yaw


def output_path(path: str | Path) -> Path:
    """An output file path whose directory exists and is writable."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputFileError(f"output directory does not exist: {parent}")
    import os

    if not os.access(parent, os.W_OK):
        raise InputFileError(f"output directory is not writable: {parent}")
    return path


def add_seed(parser: argparse.ArgumentParser, default: int = 0) -> None:
    parser.add_argument("--seed", type=int, default=default, help="root seed (default %(default)s)")
