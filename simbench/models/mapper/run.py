"""A trained mapper run directory, for inference: build a mapper, load a run's weights.

A finished run holds ``model.safetensors`` + ``model.json`` (the final weights with the
config, step, seed and checksum that `simbench.train.mapper` writes when training ends); an
unfinished one only its checkpoints (`simbench.models.checkpoint`), of which the newest is
loaded. Loading needs no training code: the env, evaluation and the bench read runs here.
"""

from __future__ import annotations

from pathlib import Path

import torch

from simbench.errors import DataError, InputFileError
from simbench.io import read_json
from simbench.models.checkpoint import (
    latest_checkpoint,
    list_checkpoints,
    read_verified,
    tensors_from_bytes,
)
from simbench.models.device import parse_device
from simbench.models.mapper.config import MapperConfig, ModelConfig, mapper_config_from_dict
from simbench.models.mapper.model import Mapper

FINAL_WEIGHTS = "model.safetensors"
FINAL_META = "model.json"


def build_mapper(cfg: ModelConfig, seed: int) -> Mapper:
    """A freshly initialised mapper whose weights depend on `seed` only."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return Mapper(cfg)


def load_mapper_run(
    run: str | Path, device: str = "cpu", trust_unverified: bool = False
) -> tuple[Mapper, MapperConfig, dict]:
    """Load a trained mapper from a run directory (final weights, else the newest checkpoint).

    Returns (model in eval mode, its config, metadata). A missing or corrupted run raises a
    `SimbenchError` naming the file; so do weights without a recorded sha256 unless
    `trust_unverified` (`simbench.models.checkpoint.read_verified`).
    """
    run = Path(run)
    if not run.is_dir():
        raise InputFileError(f"run directory not found: {run}")
    meta_path = run / FINAL_META
    if meta_path.is_file():
        meta = read_json(meta_path, "mapper run metadata")
        if not isinstance(meta, dict) or not isinstance(meta.get("config"), dict):
            raise DataError(
                f"{meta_path} is damaged: not an object with the run's config; it does not "
                "have the layout `simbench train mapper` writes"
            )
        weights_path = run / FINAL_WEIGHTS
        if not weights_path.is_file():
            raise DataError(f"{weights_path} is missing")
        raw = read_verified(weights_path, meta.get("sha256"), trust_unverified)
        state = tensors_from_bytes(raw, str(weights_path))
        config = mapper_config_from_dict(meta["config"])
    elif list_checkpoints(run / "checkpoints"):
        ckpt = latest_checkpoint(run / "checkpoints", trust_unverified)
        assert ckpt is not None
        state = ckpt.model
        config = mapper_config_from_dict(ckpt.state["run"]["config"])
        meta = {"step": ckpt.step, "seed": ckpt.state["run"]["seed"], "kappa": 1.0}
    else:
        raise InputFileError(f"{run} holds no trained mapper ({FINAL_META} or checkpoints)")
    model = build_mapper(config.model, 0)
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise DataError(
            f"weights in {run} do not fit its config: {str(exc).splitlines()[0]}"
        ) from None
    return model.to(parse_device(device)).eval(), config, meta


__all__ = ["FINAL_META", "FINAL_WEIGHTS", "build_mapper", "load_mapper_run"]
