"""Reference checkpoints: small trained models committed under ``models/reference/<preset>/``.

``simbench bench --preset P --make-reference`` trains P's models and writes each to
``models/reference/P/<name>/`` (name: ``mapper-<head>`` or ``predictor-<variant>``):

- the loadable run files: ``model.safetensors`` + ``model.json`` (mapper, read by
  `load_mapper_run`) or ``model.safetensors`` + ``config.json`` (predictor, `load_predictor`);
- ``reference.json``: the preset, the full training recipe (model config, training data
  recipe, seeds; for a predictor also the recipe of the mapper whose maps it was trained on)
  with its sha256, the weights' sha256, the metrics and the command;
- ``MODEL_CARD.md``: the same for people.

A later bench with preset P loads a reference instead of training when its recipe hash equals
the one P would train now; a present but different or damaged reference is an error (it
would silently stand in for a different model).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from simbench import __version__
from simbench.bench.journal import spec_hash
from simbench.config import first_difference
from simbench.errors import DataError, InputFileError, SimbenchError
from simbench.io import atomic_write_bytes, atomic_write_json, read_json
from simbench.resources import reference_root

REFERENCE_ROOT = reference_root()
REFERENCE_FILE = "reference.json"
CARD_FILE = "MODEL_CARD.md"
WEIGHTS = "model.safetensors"
# The files a run directory needs to be loaded, per model kind.
RUN_FILES = {"mapper": ("model.safetensors", "model.json"), "predictor": (WEIGHTS, "config.json")}


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def model_kind(name: str) -> str:
    return name.split("-", 1)[0]


def find_reference(root: Path, preset: str, name: str, recipe: dict[str, Any]) -> Path | None:
    """The reference directory of model `name` for `preset` if it matches `recipe`.

    Returns None when there is none. Raises `DataError` when one exists but was made from a
    different recipe (naming the first differing key) or its files are missing or damaged.
    """
    path = root / preset / name
    if not path.exists():
        return None
    remake = f"remake it with `simbench bench --preset {preset} --make-reference`"
    meta_path = path / REFERENCE_FILE
    try:
        meta = read_json(meta_path, "reference record")
        recorded, weights_sha = meta["recipe_sha256"], meta["weights_sha256"]
    except (DataError, KeyError, TypeError):
        raise DataError(
            f"reference checkpoint {path} has no readable {REFERENCE_FILE}; {remake}"
        ) from None
    if recorded != spec_hash(recipe):
        diff = first_difference(meta.get("recipe"), recipe) or "recipe"
        raise DataError(
            f"reference checkpoint {path} does not match preset {preset!r} (its {diff} "
            f"differs); {remake}"
        )
    for file in RUN_FILES[model_kind(name)]:
        if not (path / file).is_file():
            raise DataError(f"reference checkpoint {path} lacks {file}; {remake}")
    if file_sha256(path / WEIGHTS) != weights_sha:
        raise DataError(f"reference checkpoint {path / WEIGHTS} is damaged (sha256); {remake}")
    try:
        load_run(name, path)
    except SimbenchError as exc:
        raise DataError(f"reference checkpoint {path} no longer loads ({exc}); {remake}") from None
    return path


def load_run(name: str, run: Path) -> None:
    """Load the model of run directory `run` (a `SimbenchError` if it does not load)."""
    if model_kind(name) == "mapper":
        from simbench.models.mapper.run import load_mapper_run

        load_mapper_run(run)
    else:
        from simbench.models.predictor.run import load_predictor

        load_predictor(run)


def missing_reference_error(root: Path, preset: str, name: str) -> InputFileError:
    return InputFileError(
        f"missing reference checkpoint {root / preset / name}; preset {preset!r} evaluates "
        f"reference models: make them with `simbench bench --preset {preset} --make-reference`"
    )


def install_reference(ref: Path, work: Path) -> dict[str, Any]:
    """Copy the loadable files of reference `ref` into the run directory `work`, with its
    ``reference.json``: the weights' recorded sha256 that the run loaders check."""
    work.mkdir(parents=True)
    for file in (*RUN_FILES[model_kind(ref.name)], REFERENCE_FILE):
        shutil.copyfile(ref / file, work / file)
    return {"reference": str(ref), "weights_sha256": file_sha256(work / WEIGHTS)}


def reference_weights_sha(ref: Path) -> str:
    return read_json(ref / REFERENCE_FILE, "reference record")["weights_sha256"]


def write_reference(
    root: Path,
    preset: str,
    name: str,
    run: Path,
    recipe: dict[str, Any],
    metrics: dict[str, Any],
    command: str,
    description: str,
    validation: str,
) -> Path:
    """Write the trained run `run` as reference `root/preset/name` (atomically replaced)."""
    dest = root / preset / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=dest.parent, prefix=f".{name}."))
    tmp.chmod(0o755)  # mkdtemp's 0700 would carry into the repository
    try:
        for file in RUN_FILES[model_kind(name)]:
            shutil.copyfile(run / file, tmp / file)
        if model_kind(name) == "predictor":
            # The run's record holds machine-specific paths; keep only the portable config.
            record = json.loads((tmp / "config.json").read_text())
            record["data"] = f"{preset} bench training data (see {REFERENCE_FILE})"
            record["maps"] = recipe["maps"] if isinstance(recipe["maps"], str) else "mapper"
            atomic_write_json(tmp / "config.json", record)
        weights_sha = file_sha256(tmp / WEIGHTS)
        meta = {
            "name": name,
            "preset": preset,
            "description": description,
            "command": command,
            "simbench_version": __version__,
            "recipe": recipe,
            "recipe_sha256": spec_hash(recipe),
            "weights_sha256": weights_sha,
            "weights_bytes": (tmp / WEIGHTS).stat().st_size,
            "metrics": metrics,
            "validation": validation,
        }
        atomic_write_json(tmp / REFERENCE_FILE, meta)
        atomic_write_bytes(tmp / CARD_FILE, model_card(meta).encode())
        old = dest.with_name(f".{name}.old")
        if dest.exists():
            os.replace(dest, old)
        os.replace(tmp, dest)
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _fmt(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.4f}"
    if isinstance(value, dict):
        return ", ".join(f"{k} {_fmt(v)}" for k, v in value.items())
    return str(value)


def model_card(meta: dict[str, Any]) -> str:
    """The Markdown model card of a reference (see `write_reference`)."""
    recipe = meta["recipe"]
    lines = [
        f"# {meta['name']} — reference checkpoint of the `{meta['preset']}` bench preset",
        "",
        meta["description"],
        "",
        "## How it was made",
        "",
        "```bash",
        meta["command"],
        "```",
        "",
        f"simbench {meta['simbench_version']}; recipe sha256 `{meta['recipe_sha256']}`;",
        f"weights `{WEIGHTS}` ({meta['weights_bytes']} bytes, sha256 `{meta['weights_sha256']}`).",
        "",
        "Training data: the bench's `data/train` dataset "
        f"(scenario `{recipe['train_data']['scenario']['name']}`, "
        f"{recipe['train_data']['scenario']['dataset']['scenes']} scenes, seed "
        f"{recipe['train_data']['scenario']['seed']}).",
        "The full recipe (model config, optimiser, data, seeds) is in `reference.json`.",
        "",
        "## Metrics",
        "",
        f"On the bench's validation data ({meta['validation']}).",
        "",
        "| metric | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in meta["metrics"].items()]
    lines += [
        "",
        "## Intended use and limits",
        "",
        f"A small CPU model for the `{meta['preset']}` bench: it shows the pipeline end to end "
        "on synthetic data; its numbers are those of a briefly trained model, not converged "
        "ones (train with `--preset paper` on a GPU for those). It loads with this version of "
        "the model code only: a change to the model or its config makes the bench refuse it "
        "until it is remade with the command above.",
        "",
    ]
    return "\n".join(lines)


__all__ = [
    "REFERENCE_ROOT",
    "find_reference",
    "install_reference",
    "missing_reference_error",
    "model_card",
    "write_reference",
]
