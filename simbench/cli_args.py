"""Argument helpers shared by subcommands: `--param KEY=VALUE`, poses, output paths, checked
numbers (argparse `type=` callables that give one-line errors) and torch devices."""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from simbench.errors import ConfigError, DataError, InputFileError
from simbench.io import read_json


def parse_param(text: str) -> tuple[str, Any]:
    """`KEY=VALUE` with VALUE read as a TOML value (numbers, booleans, arrays, inline tables),
    else a string. A VALUE that is TOML but more than one value (a trailing ``[table]`` or a
    second ``key = ...`` line) is an error: the rest would be dropped silently."""
    if "=" not in text:
        raise ConfigError(f"--param expects KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ConfigError(f"--param expects KEY=VALUE, got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {raw}")
    except tomllib.TOMLDecodeError:
        if "\n" in raw or "\r" in raw:
            raise ConfigError(f"--param {key}: a value spans several lines, got {raw!r}") from None
        return key, raw
    if set(parsed) != {"v"}:
        extra = sorted(set(parsed) - {"v"})[0]
        raise ConfigError(
            f"--param {key}: the value {raw!r} holds more than one TOML value (also {extra!r}); "
            "give one value, e.g. an inline table {a = 1}"
        )
    return key, parsed["v"]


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
    if not all(math.isfinite(v) for v in (x, y, yaw)):
        raise ConfigError(f"pose must be finite numbers X,Y,YAW, got {text!r}")
    return x, y, yaw


def _not_empty(path: str | Path, what: str) -> Path:
    if not str(path).strip():
        raise InputFileError(f"{what} is an empty path; give a file or directory name")
    return Path(path)


def output_path(path: str | Path, suffix: str | None = None) -> Path:
    """An output file path whose directory exists and is writable, that is not a directory
    or another non-regular file (a device node, a FIFO: renaming onto it would destroy it),
    and that ends in `suffix` (e.g. ".png") when given: matplotlib would otherwise write
    `DIR.png` for `--out DIR`."""
    path = _not_empty(path, "output")
    if path.is_dir():
        raise InputFileError(f"output is a directory, give a file name: {path}")
    if path.exists() or path.is_symlink():
        if not path.is_file():
            raise InputFileError(
                f"output {path} exists and is not a regular file (a device, FIFO or socket)"
            )
    if suffix is not None and path.suffix.lower() != suffix:
        raise InputFileError(f"output must be a {suffix} file, got {path}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise InputFileError(f"output directory does not exist: {parent}")
    if not os.access(parent, os.W_OK):
        raise InputFileError(f"output directory is not writable: {parent}")
    return path


# Files that mark what a directory holds (checked in this order), so that an output of one
# kind is never written into a directory of another: a predictor trained into a mapper run
# would overwrite its model.safetensors.
_KIND_MARKERS = (
    ("bench output", ("journal.json",)),
    ("mapper run", ("run.json", "model.json")),
    ("predictor run", ("config.json", "train_summary.json", "ckpt")),
    ("dataset", ("progress.jsonl",)),
)


def directory_kind(path: str | Path) -> str | None:
    """What the directory `path` holds: "dataset", "mapper export", "mapper run",
    "predictor run", "bench output", or None (absent, empty or unknown)."""
    path = Path(path)
    if not path.is_dir():
        return None
    manifest = path / "manifest.json"
    if manifest.is_file():
        try:  # an export's manifest says so; a dataset's has no "kind"
            data = read_json(manifest, "manifest")
        except DataError:
            data = None
        exported = isinstance(data, dict) and data.get("kind") == "mapper_predictions"
        return "mapper export" if exported else "dataset"
    for kind, markers in _KIND_MARKERS:
        if any((path / m).exists() for m in markers):
            return kind
    return None


def output_dir(path: str | Path, kind: str | None = None) -> Path:
    """An output directory: absent (created later, with its parents) or a directory; not a
    file, not below a file, not an empty path, and — when `kind` names what will be written
    (see `directory_kind`) — not a directory that holds something of another kind."""
    path = _not_empty(path, "output directory")
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file" if p == path else f"is below the file {p}"
                raise InputFileError(f"output directory {path} {what}")
            if not os.access(p, os.W_OK | os.X_OK):
                raise InputFileError(f"output directory is not writable: {p}")
            break
    found = directory_kind(path) if kind is not None else None
    if found is not None and found != kind:
        raise InputFileError(
            f"output directory {path} holds a {found}; a {kind} needs its own directory "
            "(choose another --out)"
        )
    return path


@contextmanager
def atomic_output(path: Path) -> Iterator[Path]:
    """A temporary path next to `path` (same suffix) to write to; renamed onto `path` when the
    block succeeds, removed when it fails, so that a plot is never half written."""
    fd, tmp = tempfile.mkstemp(dir=path.parent or ".", prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def int_at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    """argparse type: an integer in [low, high]."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low or (high is not None and value > high):
            span = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"must be an integer {span}, got {value}")
        return value

    return parse


def float_in(low: float, high: float) -> Callable[[str], float]:
    """argparse type: a finite float in [low, high]."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not low <= value <= high:  # NaN fails too
            raise argparse.ArgumentTypeError(f"must be a number in [{low:g}, {high:g}], got {text}")
        return value

    return parse


# Seeds feed numpy's SeedSequence, which takes non-negative integers only.
seed_type = int_at_least(0)


def torch_device(text: str) -> str:
    """argparse type: a torch device this machine has (cpu, cuda, cuda:N); meta, mps and the
    like are refused here rather than failing deep inside a model."""
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(f"not a torch device: {text!r}") from None
    if device.type == "cpu":
        return text
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise argparse.ArgumentTypeError(f"{text}: this machine has no CUDA device")
        if device.index is not None and device.index >= count:
            raise argparse.ArgumentTypeError(f"{text}: this machine has {count} CUDA device(s)")
        return text
    raise argparse.ArgumentTypeError(f"device {text!r} is not supported; use cpu or cuda[:N]")


def add_seed(parser: argparse.ArgumentParser, default: int = 0) -> None:
    parser.add_argument(
        "--seed", type=seed_type, default=default, help="root seed, >= 0 (default %(default)s)"
    )


def add_trust_unverified(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--trust-unverified",
        action="store_true",
        help="load trained runs whose weights have no recorded sha256 (made by hand or by an "
        "older simbench); a recorded sha256 that differs is refused all the same",
    )


def add_defaults_flag(parser: argparse.ArgumentParser, option: str) -> None:
    parser.add_argument(
        "--defaults",
        action="store_true",
        help=f"let an empty {option} file mean every default (without it, an empty file is "
        "an error: it is more often a mistake than a wish)",
    )
