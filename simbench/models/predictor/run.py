"""A predictor run directory, for inference: its config file and loading its trained model.

A run holds ``config.json`` (the resolved `PredictorRunConfig`, the data and maps it was
trained on), ``model.safetensors`` and, from training (`simbench.train.predictor`),
``train_summary.json`` with the weights' sha256. The config file's [train] table is part of
the run's record, so its schema lives here with the [model] one. Loading needs no training
code: the env, evaluation and the bench read runs here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from simbench.config import check_range, from_dict, load_toml, to_dict
from simbench.errors import DataError, InputFileError
from simbench.io import atomic_write_bytes, atomic_write_json, read_json
from simbench.models.checkpoint import (
    read_verified,
    sha256_bytes,
    tensors_from_bytes,
    tensors_to_bytes,
)
from simbench.models.predictor.config import PredictorConfig
from simbench.models.predictor.model import HiVTPredictor


@dataclass(frozen=True)
class PredictorTrainConfig:
    """Optimisation settings (AdamW + cosine schedule with linear warm-up, as the paper).

    min_score: mapper queries below this best-class score are dropped from the map.
    num_threads: torch CPU threads while training (0: torch's default).
    """

    epochs: int = 20
    batch_size: int = 16
    lr: float = 6e-4
    weight_decay: float = 1e-2
    warmup_steps: int = 50
    grad_clip: float = 5.0
    min_score: float = 0.3
    seed: int = 0
    num_threads: int = 0

    def __post_init__(self) -> None:
        check_range("train.epochs", self.epochs, 1, 100_000)
        check_range("train.batch_size", self.batch_size, 1, 4096)
        check_range("train.lr", self.lr, 0.0, 1.0, lo_open=True)
        check_range("train.weight_decay", self.weight_decay, 0.0, 10.0)
        check_range("train.warmup_steps", self.warmup_steps, 0, 10**7)
        check_range("train.grad_clip", self.grad_clip, 0.0, 1e6, lo_open=True)
        check_range("train.min_score", self.min_score, 0.0, 1.0)
        check_range("train.seed", self.seed, 0, 2**63 - 1)
        check_range("train.num_threads", self.num_threads, 0, 1024)


@dataclass(frozen=True)
class PredictorRunConfig:
    """A predictor config file: [model] and [train] tables."""

    name: str = "predictor"
    model: PredictorConfig = field(default_factory=PredictorConfig)
    train: PredictorTrainConfig = field(default_factory=PredictorTrainConfig)


def load_predictor_config(path: str | Path, allow_empty: bool = False) -> PredictorRunConfig:
    """Load and validate a predictor TOML config; an empty file is an error unless
    `allow_empty` (then it means every default)."""
    data = load_toml(path, allow_empty)
    data.setdefault("name", Path(path).stem)
    return from_dict(PredictorRunConfig, data)


SUMMARY_FILE = "train_summary.json"
# A reference checkpoint (`simbench.bench.reference`) records its weights' sha256 here.
REFERENCE_FILE = "reference.json"


def recorded_sha256(run: Path) -> str | None:
    """The weights' sha256 recorded with run `run`: by training (``train_summary.json``) or,
    for a reference checkpoint, in its ``reference.json``; None when neither records one."""
    for name, key in ((SUMMARY_FILE, "sha256"), (REFERENCE_FILE, "weights_sha256")):
        path = run / name
        if path.is_file():
            data = read_json(path, "run record")
            value = data.get(key) if isinstance(data, dict) else None
            if isinstance(value, str) and value:
                return value
    return None


def write_untrained_run(cfg: PredictorRunConfig, out: str | Path, seed: int = 0) -> Path:
    """A predictor run directory `out` with `cfg` and randomly initialised weights (torch seed
    `seed`, the global generator left as it was): for throughput benchmarks and tests, which
    need a loadable run but not a trained one. Its weights' sha256 is recorded as training
    records it."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = HiVTPredictor(cfg.model)
    data = tensors_to_bytes(model.state_dict())
    atomic_write_bytes(out / "model.safetensors", data)
    atomic_write_json(out / "config.json", {"config": to_dict(cfg), "data": "", "maps": "gt"})
    atomic_write_json(out / SUMMARY_FILE, {"untrained": True, "sha256": sha256_bytes(data)})
    return out


def _check_record(record: Any, path: Path) -> None:
    """A run record of the shape training writes: a JSON object whose data and maps are
    strings and whose N (when recorded) is an integer."""
    if not isinstance(record, dict) or not isinstance(record.get("config"), dict):
        raise DataError(f"run config {path} is damaged: no 'config' table")
    for key in ("data", "maps"):
        if not isinstance(record.get(key), str):
            raise DataError(
                f"run config {path} is damaged: {key!r} must be a path string, got "
                f"{record.get(key)!r}"
            )
    n = record.get("num_points")
    if "num_points" in record and (isinstance(n, bool) or not isinstance(n, int) or n < 2):
        raise DataError(f"run config {path} is damaged: num_points = {n!r} is not an N >= 2")


def load_predictor(
    run: str | Path, trust_unverified: bool = False
) -> tuple[HiVTPredictor, PredictorRunConfig, dict[str, Any]]:
    """The trained model of run directory `run` (in eval mode), its config and run record.

    The weights must match their recorded sha256 (`recorded_sha256`); weights without one are
    refused unless `trust_unverified`.
    """
    run = Path(run)
    cfg_path, weights = run / "config.json", run / "model.safetensors"
    if not cfg_path.is_file() or not weights.is_file():
        raise InputFileError(f"{run} is not a finished predictor run (config/model missing)")
    record = read_json(cfg_path, "run config")
    _check_record(record, cfg_path)
    try:
        cfg = from_dict(PredictorRunConfig, record["config"])
    except (KeyError, TypeError) as exc:
        raise DataError(f"run config {cfg_path} is corrupted: {exc}") from None
    raw = read_verified(weights, recorded_sha256(run), trust_unverified)
    model = HiVTPredictor(cfg.model)
    state = tensors_from_bytes(raw, str(weights))
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise DataError(f"predictor weights {weights} do not match its config: {first}") from None
    return model.eval(), cfg, record


__all__ = [
    "PredictorRunConfig",
    "PredictorTrainConfig",
    "load_predictor",
    "load_predictor_config",
    "recorded_sha256",
    "write_untrained_run",
]
