"""Mapper training: dataset mixing, AdamW + warm-up/cosine LR, kappa curriculum, checkpoints.

A run directory holds

- ``run.json``: the resolved config, data directories, mix weights, seed and epochs;
- ``checkpoints/step-<n>/``: resumable checkpoints (`simbench.train.checkpoint`);
- ``log.csv`` (+ ``tensorboard/`` when installed): one row per step;
- ``model.safetensors`` + ``model.json``: the final weights and the model config, written
  when training finishes (what `simbench eval|plot|export mapper` read).

Determinism: the model is initialised, and dropout draws, from a torch RNG seeded with the
run's seed (the global RNG is saved and restored around training, and its state is part of
every checkpoint); each epoch's frame order is drawn from a `torch.Generator` seeded from
(seed, epoch). So a seed fixes the checkpoint bytes on one thread, and a resumed run equals an
uninterrupted one.

Under torchrun (`simbench.train.distributed`) every rank runs this loop on its contiguous slice
of each global batch of `train.batch_size` frames, with the loss normalised by the matched GT
elements of the whole batch; rank 0 alone writes the run directory.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import ConcatDataset, DataLoader

from simbench.config import to_dict
from simbench.errors import ConfigError, DataError, InputFileError
from simbench.io import atomic_write_bytes, atomic_write_json
from simbench.models.mapper.config import (
    MapperConfig,
    ModelConfig,
    follow_raster_channels,
    mapper_config_from_dict,
)
from simbench.models.mapper.losses import mapper_loss
from simbench.models.mapper.model import Mapper, Proposals, count_parameters
from simbench.train.checkpoint import (
    latest_checkpoint,
    list_checkpoints,
    save_checkpoint,
    sha256_bytes,
    tensors_from_bytes,
    tensors_to_bytes,
)
from simbench.train.distributed import DistContext, check_divisible, current_launch, distributed
from simbench.train.logging import RunLogger

RUN_FILE = "run.json"
# Query embeddings and reference points are not weight-decayed (as DETR's query embeddings).
_NO_DECAY = frozenset({"inst_content", "pt_content", "inst_ref", "pt_ref"})
FINAL_WEIGHTS = "model.safetensors"
FINAL_META = "model.json"
LOG_COLUMNS = (
    "epoch",
    "lr",
    "kappa",
    "loss",
    "cls",
    "pts",
    "nll",
    "dir",
    "grad_norm",
    "frames_per_s",
)


def build_mapper(cfg: ModelConfig, seed: int) -> Mapper:
    """A freshly initialised mapper whose weights depend on `seed` only."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return Mapper(cfg)


def mapper_proposals(model: Mapper, batch: dict) -> Proposals | None:
    """The observation proposals of `batch` when `model` uses them, else None."""
    return Proposals.from_batch(batch) if model.uses_proposals else None


def clip_gradients(model: Mapper, clip: float, clip_uncertainty: float) -> torch.Tensor:
    """Clip the gradient norm: one clip for everything, or (clip_uncertainty > 0) a separate
    one for the uncertainty head. Returns the total norm before clipping."""
    if clip_uncertainty <= 0:
        return torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    unc = {id(p) for p in model.uncertainty_parameters()}
    rest = [p for p in model.parameters() if id(p) not in unc]
    a = torch.nn.utils.clip_grad_norm_(rest, clip)
    b = torch.nn.utils.clip_grad_norm_(model.uncertainty_parameters(), clip_uncertainty)
    return torch.sqrt(a**2 + b**2)


def parameter_groups(model: Mapper) -> tuple[list[str], list[str]]:
    """Names of the weight-decayed parameters and of the others (norms, biases, queries), in
    the order of AdamW's two parameter groups: optimizer state index i is the i-th name."""
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        (no_decay if p.ndim <= 1 or name in _NO_DECAY else decay).append(name)
    return decay, no_decay


def open_datasets(dirs: Sequence[str | Path]) -> list[Any]:
    """`MapDataset` for each directory; a missing directory raises `InputFileError`."""
    from simbench.data import MapDataset

    out = []
    for d in dirs:
        path = Path(d)
        if not path.is_dir():
            raise InputFileError(f"dataset directory not found: {path}")
        out.append(MapDataset(path))
    return out


def collate(frames: list[Any]) -> dict:
    from simbench.data import collate_keyframes

    return collate_keyframes(frames)


def lr_at(step: int, total_steps: int, cfg: MapperConfig) -> float:
    """Linear warm-up over `warmup_steps`, then cosine decay to `min_lr_ratio * lr`."""
    t = cfg.train
    warm = min(t.warmup_steps, max(total_steps - 1, 0))
    if step < warm:
        return t.lr * (step + 1) / warm
    span = max(total_steps - warm, 1)
    progress = min((step - warm) / span, 1.0)
    lo = t.lr * t.min_lr_ratio
    return lo + (t.lr - lo) * 0.5 * (1 + math.cos(math.pi * progress))


def kappa_at(epoch_progress: float, cfg: MapperConfig) -> float:
    """kappa = 0 for `kappa_warmup_epochs`, then a linear ramp to 1 over `kappa_ramp_epochs`."""
    t = cfg.train
    if epoch_progress < t.kappa_warmup_epochs:
        return 0.0
    if t.kappa_ramp_epochs <= 0:
        return 1.0
    return min(1.0, (epoch_progress - t.kappa_warmup_epochs) / t.kappa_ramp_epochs)


def epoch_order(
    sizes: Sequence[int], weights: Sequence[float] | None, frames: int, seed: int, epoch: int
) -> torch.Tensor:
    """Indices into the concatenated datasets for one epoch, (frames,) int64.

    Without weights: a permutation of all frames (truncated or repeated to `frames`). With
    weights (one per dataset): frames drawn with replacement, dataset d with probability
    weights[d] / sum(weights), uniformly within it.
    """
    g = torch.Generator().manual_seed(
        int(np.random.SeedSequence([seed, epoch]).generate_state(1)[0])
    )
    total = sum(sizes)
    if weights is None:
        reps = -(-frames // total)
        return torch.cat([torch.randperm(total, generator=g) for _ in range(reps)])[:frames]
    w = torch.cat(
        [torch.full((n,), float(wd) / n, dtype=torch.float64) for n, wd in zip(sizes, weights)]
    )
    return torch.multinomial(w, frames, replacement=True, generator=g)


@dataclass(frozen=True)
class RunSpec:
    """What a run trains on, fixed at its start and checked on resume."""

    config: MapperConfig
    data: tuple[str, ...]
    mix: tuple[float, ...] | None
    seed: int
    epochs: int

    def to_json(self) -> dict[str, Any]:
        return {
            "config": to_dict(self.config),
            "data": list(self.data),
            "mix": None if self.mix is None else list(self.mix),
            "seed": self.seed,
            "epochs": self.epochs,
        }


def parse_device(device: str) -> torch.device:
    """A torch device from a user string; unknown or unavailable devices are `ConfigError`s."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ConfigError(f"--device {device!r} is not a torch device (e.g. cpu, cuda)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device!r}: CUDA is not available on this machine")
    return dev


def _move(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def _check_mix(mix: Sequence[float] | None, n: int) -> tuple[float, ...] | None:
    if mix is None:
        return None
    mix = tuple(float(w) for w in mix)
    if len(mix) != n:
        raise ConfigError(f"--mix has {len(mix)} weights for {n} dataset(s); give one per --data")
    if any(not math.isfinite(w) or w < 0 for w in mix) or sum(mix) <= 0:
        raise ConfigError(f"--mix weights must be >= 0 with a positive sum, got {list(mix)}")
    return mix


def train_mapper(
    config: MapperConfig,
    data: Sequence[str | Path],
    out: str | Path,
    *,
    mix: Sequence[float] | None = None,
    epochs: int | None = None,
    seed: int = 0,
    resume: bool = False,
    device: str = "cpu",
    progress: bool = True,
) -> dict[str, Any]:
    """Train a mapper into the run directory `out`; returns a summary dict.

    data: dataset directories (mixed with `mix` weights when given). epochs overrides
    `config.train.epochs`. resume: continue from the newest checkpoint in `out` (whose config
    must match). A non-empty `out` without `resume` is an error, so nothing is overwritten.
    Under torchrun the ranks share each global batch (`simbench.train.distributed`).
    """
    out = Path(out)
    if epochs is not None:
        if epochs < 1:
            raise ConfigError(f"--epochs must be >= 1, got {epochs}")
    launch = current_launch()
    check_divisible(config.train.batch_size, launch, "train.batch_size")
    datasets = open_datasets(data)
    config = follow_raster_channels(
        config, [d.dataset.raster_channels for d in datasets], [f"dataset {d}" for d in data]
    )
    spec = RunSpec(
        config=config,
        data=tuple(str(Path(d)) for d in data),
        mix=_check_mix(mix, len(datasets)),
        seed=int(seed),
        epochs=int(epochs if epochs is not None else config.train.epochs),
    )
    with distributed(parse_device(device), launch) as ctx:
        return _train(spec, datasets, out, resume, ctx, progress)


def _train(
    spec: RunSpec,
    datasets: list[Any],
    out: Path,
    resume: bool,
    ctx: DistContext,
    progress: bool,
) -> dict[str, Any]:
    config = spec.config
    ckpt = None
    rewrite_run = False
    if resume:
        if not (out / RUN_FILE).is_file():
            raise InputFileError(f"--resume: {out} holds no training run ({RUN_FILE} missing)")
        ckpt = latest_checkpoint(out / "checkpoints")
        rewrite_run = _check_resumable(out, spec)
    elif out.exists() and any(out.iterdir()):
        raise InputFileError(
            f"run directory {out} is not empty; pass --resume to continue it or choose a new --out"
        )
    ctx.barrier()  # every rank has checked the run directory before rank 0 writes to it
    if ctx.is_main and (rewrite_run or not resume):
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / RUN_FILE, spec.to_json())

    sizes = [len(d) for d in datasets]
    if min(sizes) == 0:
        empty = spec.data[sizes.index(0)]
        raise DataError(f"dataset {empty} has no keyframes")
    concat = ConcatDataset(datasets)
    t = config.train
    frames = t.frames_per_epoch or sum(sizes)
    steps_per_epoch = -(-frames // t.batch_size)
    total_steps = steps_per_epoch * spec.epochs
    dev = ctx.device
    if t.num_threads > 0:
        torch.set_num_threads(t.num_threads)

    with torch.random.fork_rng(devices=[]):
        model = build_mapper(config.model, spec.seed).to(dev)
        params = dict(model.named_parameters())
        decay, no_decay = parameter_groups(model)
        optim = torch.optim.AdamW(
            [
                {"params": [params[n] for n in decay], "weight_decay": t.weight_decay},
                {"params": [params[n] for n in no_decay], "weight_decay": 0.0},
            ],
            lr=t.lr,
        )
        torch.manual_seed(spec.seed)
        ctx.reseed(spec.seed)
        step = 0
        if ckpt is not None:
            model.load_state_dict(ckpt.model)
            optim.load_state_dict(ckpt.optimizer)
            ctx.restore_rng(ckpt.extra, spec.seed, ckpt.step)
            step = ckpt.step
        logger = RunLogger(out, LOG_COLUMNS) if ctx.is_main else None
        if logger is not None:
            logger.truncate_after(step)
        try:
            summary = _loop(
                model,
                ctx,
                optim,
                concat,
                sizes,
                spec,
                out,
                logger,
                step,
                steps_per_epoch,
                total_steps,
                frames,
                progress,
            )
        finally:
            if logger is not None:
                logger.close()
    summary["params"] = count_parameters(model)
    return summary


def _check_resumable(out: Path, spec: RunSpec) -> bool:
    """Raise unless `spec` may continue the run in `out`; True when run.json needs rewriting
    (only the number of epochs changed)."""
    try:
        saved = json.loads((out / RUN_FILE).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{out / RUN_FILE} is corrupted: {exc}") from None
    now = spec.to_json()
    for key in ("config", "data", "mix", "seed"):
        if saved.get(key) != now[key]:
            raise ConfigError(
                f"--resume: the {key} differs from the run in {out}; resume with the same "
                f"config, --data, --mix and --seed"
            )
    return saved.get("epochs") != now["epochs"]


def _loop(
    model: Mapper,
    ctx: DistContext,
    optim: torch.optim.Optimizer,
    concat: ConcatDataset,
    sizes: list[int],
    spec: RunSpec,
    out: Path,
    logger: RunLogger | None,
    step: int,
    steps_per_epoch: int,
    total_steps: int,
    frames: int,
    progress: bool,
) -> dict[str, Any]:
    from tqdm import tqdm

    cfg = spec.config
    t = cfg.train
    net = ctx.wrap(model)
    model.train()
    bar = tqdm(
        total=total_steps, initial=step, disable=not (progress and ctx.is_main), desc="train mapper"
    )
    last: dict[str, float] = {}
    tic = time.perf_counter()
    while step < total_steps:
        epoch = step // steps_per_epoch
        order = epoch_order(sizes, spec.mix, frames, spec.seed, epoch)
        batches = [order[i : i + t.batch_size].tolist() for i in range(0, frames, t.batch_size)][
            step - epoch * steps_per_epoch :
        ]
        shards = [ctx.shard(b) for b in batches]
        # An own generator keeps the loader from drawing its worker seed from the global RNG.
        loader = DataLoader(
            concat,
            batch_sampler=[idx for idx, _ in shards],
            collate_fn=collate,
            num_workers=t.num_workers,
            generator=torch.Generator().manual_seed(spec.seed),
        )
        for batch, global_batch, (_, real) in zip(loader, batches, shards):
            batch = _move(batch, ctx.device)
            lr = lr_at(step, total_steps, cfg)
            kappa = kappa_at(step / steps_per_epoch, cfg)
            for group in optim.param_groups:
                group["lr"] = lr
            outputs = net(batch["raster"], mapper_proposals(model, batch))
            terms = mapper_loss(model, outputs, batch, cfg.loss, kappa)
            # Hungarian matching pairs min(Q, K) elements per frame: the loss's normaliser.
            matched = int(batch["gt_mask"].sum(-1).clamp(max=model.cfg.num_queries).sum())
            loss, values = ctx.reduce_loss(terms, "total", matched, real, outputs)
            if not math.isfinite(values["total"]):
                raise DataError(
                    f"non-finite loss at step {step}; lower train.lr or check the dataset"
                )
            optim.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = clip_gradients(model, t.grad_clip, t.grad_clip_uncertainty)
            optim.step()
            step += 1
            toc = time.perf_counter()
            last = {
                "epoch": step / steps_per_epoch,
                "lr": lr,
                "kappa": kappa,
                **{k: v for k, v in values.items() if k != "total"},
                "loss": values["total"],
                "grad_norm": float(grad_norm),
                "frames_per_s": len(global_batch) / max(toc - tic, 1e-9),
            }
            tic = toc
            if logger is not None:
                logger.log(step, last)
            bar.update(1)
            bar.set_postfix(loss=f"{last['loss']:.3f}", kappa=f"{kappa:.2f}")
            epoch_end = step % steps_per_epoch == 0
            periodic = t.checkpoint_every > 0 and step % t.checkpoint_every == 0
            if epoch_end or periodic or step == total_steps:
                _save(model, ctx, optim, spec, out, step, steps_per_epoch, kappa)
    bar.close()
    if ctx.is_main:
        write_final(model, spec, out, step)
    ctx.barrier()  # the final model exists when any rank returns
    return {"steps": step, "epochs": spec.epochs, "last": last, "run": str(out)}


def _save(
    model: Mapper,
    ctx: DistContext,
    optim: torch.optim.Optimizer,
    spec: RunSpec,
    out: Path,
    step: int,
    steps_per_epoch: int,
    kappa: float,
) -> None:
    rng = ctx.rng_state()  # collective: every rank's RNG state goes to rank 0
    if not ctx.is_main:
        return
    save_checkpoint(
        out / "checkpoints",
        step,
        model.state_dict(),
        optim.state_dict(),
        {"epoch": step / steps_per_epoch, "kappa": kappa, "run": spec.to_json()},
        extra_tensors=rng,
        keep=spec.config.train.keep_checkpoints,
    )


def write_final(model: Mapper, spec: RunSpec, out: Path, step: int) -> None:
    """Write the final ``model.safetensors`` and ``model.json`` (config, step, checksum)."""
    data = tensors_to_bytes(model.state_dict())
    atomic_write_bytes(out / FINAL_WEIGHTS, data)
    meta = {
        "config": to_dict(spec.config),
        "step": step,
        "seed": spec.seed,
        "sha256": sha256_bytes(data),
        "kappa": 1.0,
    }
    atomic_write_json(out / FINAL_META, meta)


def load_mapper_run(run: str | Path, device: str = "cpu") -> tuple[Mapper, MapperConfig, dict]:
    """Load a trained mapper from a run directory (final weights, else the newest checkpoint).

    Returns (model in eval mode, its config, metadata). A missing or corrupted run raises a
    `SimbenchError` naming the file.
    """
    run = Path(run)
    if not run.is_dir():
        raise InputFileError(f"run directory not found: {run}")
    meta_path = run / FINAL_META
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise DataError(f"{meta_path} is corrupted: {exc}") from None
        weights_path = run / FINAL_WEIGHTS
        if not weights_path.is_file():
            raise DataError(f"{weights_path} is missing")
        raw = weights_path.read_bytes()
        if sha256_bytes(raw) != meta.get("sha256"):
            raise DataError(f"{weights_path} is corrupted or truncated (sha256 mismatch)")
        state = tensors_from_bytes(raw, str(weights_path))
        config = mapper_config_from_dict(meta["config"])
    elif list_checkpoints(run / "checkpoints"):
        ckpt = latest_checkpoint(run / "checkpoints")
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


__all__ = [
    "RunSpec",
    "build_mapper",
    "clip_gradients",
    "epoch_order",
    "kappa_at",
    "load_mapper_run",
    "lr_at",
    "mapper_proposals",
    "open_datasets",
    "parameter_groups",
    "train_mapper",
    "write_final",
]
