"""Shared pieces of the experiment scripts: derived TOML configs and logged subprocess runs."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def _table_lines(name: str, values: dict[str, Any]) -> list[str]:
    scalars = {k: v for k, v in values.items() if not isinstance(v, dict)}
    lines = [f"[{name}]"] + [f"{k} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, v in values.items():
        if isinstance(v, dict):
            lines += _table_lines(f"{name}.{k}", v)
    return lines


def write_config(src: Path, dst: Path, overrides: dict[str, dict[str, Any]]) -> None:
    """`src` with `overrides[table][key]` replaced and one torch thread for training."""
    data = tomllib.loads(src.read_text())
    for table, values in overrides.items():
        data.setdefault(table, {}).update(values)
    data.setdefault("train", {})["num_threads"] = 1
    lines = [f"# {src.name} with the experiment's overrides"]
    for table, values in data.items():
        lines += _table_lines(table, values)
    dst.write_text("\n".join(lines) + "\n")


def run(cmd: list[str]) -> str:
    """Run `cmd` (echoed to stderr); its stdout, or exit with its stderr's tail on failure."""
    print("$ " + " ".join(cmd), file=sys.stderr, flush=True)
    if cmd[0] == "simbench":  # the entry point of this interpreter's environment, PATH or not
        cmd = [sys.executable, "-m", "simbench", *cmd[1:]]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"failed ({done.returncode}): {' '.join(cmd)}\n{done.stderr[-2000:]}")
    return done.stdout


def dataset(preset: str, out: Path, scenes: int, seed: int, workers: int) -> str:
    """`out`, generated from scenario `preset` unless it already holds a dataset."""
    if not (out / "manifest.json").is_file():
        run(["simbench", "generate", "--scenario", preset, "--out", str(out),
             "--scenes", str(scenes), "--seed", str(seed), "--workers", str(workers)])  # fmt: skip
    return str(out)


def train_and_eval_mapper(job: dict[str, Any], *eval_args: str) -> dict[str, Any]:
    """Train job["config"] on job["train"] into job["out"] (resuming a checkpointed run) and
    return `simbench eval mapper` on job["val"]; cached in <out>/val_eval.json."""
    out = Path(job["out"])

    def train_and_eval() -> dict[str, Any]:
        resume = ["--resume"] if (out / "checkpoints").is_dir() else []
        run(["simbench", "train", "mapper", "--config", job["config"], "--data", job["train"],
             "--out", str(out), "--seed", str(job["seed"]), "--quiet", *resume])  # fmt: skip
        return json.loads(run(["simbench", "eval", "mapper", str(out), "--data", job["val"],
                               "--json", *eval_args]))  # fmt: skip

    return cached_json(out / "val_eval.json", train_and_eval)


def cached_json(path: Path, compute: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """The JSON at `path`, or `compute()`'s result written there (so finished runs are reused)."""
    if path.is_file():
        return json.loads(path.read_text())
    result = compute()
    path.write_text(json.dumps(result, indent=2, sort_keys=True))
    return result


def spread(values: list[float]) -> dict[str, Any]:
    """mean, std (ddof 1; 0 for one value) and the values themselves."""
    arr = np.asarray(values, dtype=float)
    std = float(arr.std(ddof=1)) if len(arr) > 1 else 0.0
    return {"mean": float(arr.mean()), "std": std, "values": arr.tolist()}
