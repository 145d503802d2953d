"""Pickle-free, atomic training checkpoints: safetensors weights and optimizer state + JSON.

A checkpoint is a directory ``<root>/step-<step:08d>/`` holding

- ``model.safetensors``: the model's state dict;
- ``optimizer.safetensors``: every tensor of the optimizer state, flattened to names
  ``state/<param index>/<key>``, plus any extra tensors (e.g. ``rng/torch``);
- ``state.json``: progress, configuration, the optimizer's non-tensor state (param groups,
  scalars) and the sha256 of both safetensors files.

The directory is written under a temporary name and renamed into place, so a checkpoint is
either complete or absent; loading verifies the checksums and reports a truncated or
corrupted file as a `DataError` naming it.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as st_load
from safetensors.torch import save as st_save

from simbench.errors import DataError
from simbench.io import atomic_write_bytes, read_json

CHECKPOINT_VERSION = 1
_STEP_DIR = re.compile(r"^step-(\d{8})$")
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def tensors_to_bytes(tensors: dict[str, torch.Tensor]) -> bytes:
    """Serialise tensors to safetensors bytes (contiguous CPU copies; deterministic)."""
    return st_save({k: v.detach().cpu().contiguous() for k, v in tensors.items()})


def tensors_from_bytes(data: bytes, where: str) -> dict[str, torch.Tensor]:
    try:
        return st_load(data)
    except (SafetensorError, ValueError, OSError) as exc:
        raise DataError(f"{where} is corrupted or truncated: {exc}") from None


def flatten_optimizer_state(sd: dict[str, Any]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Split `optimizer.state_dict()` into tensors and JSON-able rest.

    Returns ({"state/<i>/<key>": tensor}, {"param_groups": [...], "scalars": {"<i>/<key>": v}}).
    """
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, Any] = {}
    for idx, entry in sd["state"].items():
        for key, value in entry.items():
            if isinstance(value, torch.Tensor):
                tensors[f"state/{idx}/{key}"] = value
            else:
                scalars[f"{idx}/{key}"] = value
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def unflatten_optimizer_state(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict:
    """Inverse of `flatten_optimizer_state` (tensors not under ``state/`` are ignored)."""
    state: dict[int, dict[str, Any]] = {}
    for name, value in tensors.items():
        parts = name.split("/")
        if parts[0] != "state" or len(parts) != 3:
            continue
        state.setdefault(int(parts[1]), {})[parts[2]] = value
    for name, value in meta["scalars"].items():
        idx, key = name.split("/", 1)
        state.setdefault(int(idx), {})[key] = value
    return {"state": dict(sorted(state.items())), "param_groups": meta["param_groups"]}


@dataclass
class Checkpoint:
    """A loaded checkpoint: model tensors, optimizer state dict, extra tensors, JSON state."""

    path: Path
    model: dict[str, torch.Tensor]
    optimizer: dict[str, Any]
    extra: dict[str, torch.Tensor]
    state: dict[str, Any]

    @property
    def step(self) -> int:
        return int(self.state["step"])


def save_checkpoint(
    root: str | Path,
    step: int,
    model_state: dict[str, torch.Tensor],
    optimizer_state: dict[str, Any],
    state: dict[str, Any],
    extra_tensors: dict[str, torch.Tensor] | None = None,
    keep: int = 2,
) -> Path:
    """Write checkpoint `step` under `root` atomically; keep only the `keep` newest.

    `state` must be JSON-serialisable; ``step``, ``version``, ``optimizer`` and ``files`` are
    added to it. Returns the checkpoint directory.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    opt_tensors, opt_meta = flatten_optimizer_state(optimizer_state)
    for name, t in (extra_tensors or {}).items():
        opt_tensors[f"extra/{name}"] = t
    model_bytes = tensors_to_bytes(model_state)
    optim_bytes = tensors_to_bytes(opt_tensors)
    full_state = dict(state)
    full_state.update(
        version=CHECKPOINT_VERSION,
        step=int(step),
        optimizer=opt_meta,
        files={MODEL_FILE: sha256_bytes(model_bytes), OPTIM_FILE: sha256_bytes(optim_bytes)},
    )
    state_bytes = (json.dumps(full_state, indent=2, sort_keys=True) + "\n").encode()
    final = root / f"step-{step:08d}"
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".step-{step:08d}.", suffix=".tmp"))
    try:
        for name, data in ((MODEL_FILE, model_bytes), (OPTIM_FILE, optim_bytes)):
            atomic_write_bytes(tmp / name, data)
        atomic_write_bytes(tmp / STATE_FILE, state_bytes)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in list_checkpoints(root)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return final


def list_checkpoints(root: str | Path) -> list[Path]:
    """Complete checkpoint directories under `root`, oldest first."""
    root = Path(root)
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and _STEP_DIR.match(p.name)]
    return sorted(found, key=lambda p: p.name)


def read_verified(path: Path, expected_sha: object, trust_unverified: bool = False) -> bytes:
    """The bytes of weights file `path`, checked against the sha256 recorded for it.

    A missing file, a digest that differs and (unless `trust_unverified`) a missing digest
    raise `DataError`: weights that cannot be verified could be any weights.
    """
    if not path.is_file():
        raise DataError(f"weights file missing: {path}")
    data = path.read_bytes()
    if not isinstance(expected_sha, str) or not expected_sha:
        if trust_unverified:
            return data
        raise DataError(
            f"{path} has no recorded sha256, so it cannot be verified; pass "
            "--trust-unverified to load it anyway"
        )
    if sha256_bytes(data) != expected_sha:
        raise DataError(f"{path} is corrupted or truncated (sha256 mismatch)")
    return data


def load_checkpoint(path: str | Path, trust_unverified: bool = False) -> Checkpoint:
    """Load and verify the checkpoint directory `path` (see `read_verified`)."""
    path = Path(path)
    state_path = path / STATE_FILE
    if not state_path.is_file():
        raise DataError(f"checkpoint {path} has no {STATE_FILE}")
    state = read_json(state_path, "checkpoint state")
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        found = state.get("version") if isinstance(state, dict) else None
        raise DataError(
            f"checkpoint {path} has unsupported version {found!r}; expected {CHECKPOINT_VERSION}"
        )
    files = state.get("files")
    files = files if isinstance(files, dict) else {}
    model = tensors_from_bytes(
        read_verified(path / MODEL_FILE, files.get(MODEL_FILE), trust_unverified),
        str(path / MODEL_FILE),
    )
    opt_tensors = tensors_from_bytes(
        read_verified(path / OPTIM_FILE, files.get(OPTIM_FILE), trust_unverified),
        str(path / OPTIM_FILE),
    )
    extra = {k[len("extra/") :]: v for k, v in opt_tensors.items() if k.startswith("extra/")}
    try:
        optimizer = unflatten_optimizer_state(opt_tensors, state["optimizer"])
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise DataError(f"checkpoint {state_path} is damaged ({type(exc).__name__})") from None
    return Checkpoint(path, model, optimizer, extra, state)


def latest_checkpoint(root: str | Path, trust_unverified: bool = False) -> Checkpoint | None:
    """The newest checkpoint under `root`, verified; None when there is none."""
    found = list_checkpoints(root)
    return load_checkpoint(found[-1], trust_unverified) if found else None


__all__ = [
    "Checkpoint",
    "flatten_optimizer_state",
    "latest_checkpoint",
    "list_checkpoints",
    "load_checkpoint",
    "read_verified",
    "save_checkpoint",
    "tensors_from_bytes",
    "tensors_to_bytes",
    "unflatten_optimizer_state",
]
