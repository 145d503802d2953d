"""Training and evaluation of the HiVT-style predictor on frozen maps.

A run directory holds ``config.json`` (the resolved config, the data and maps it was trained
on, their N, head and rank), checkpoints ``ckpt/step-*/`` (safetensors + JSON, see
`simbench.models.checkpoint`), ``log.csv`` and, when training finishes, ``model.safetensors``
and ``train_summary.json``. Training resumes from the newest checkpoint; a resumed run ends
with the same weights, byte for byte, as an uninterrupted one (the shuffling of epoch e is
drawn from a generator seeded by (seed, e), and torch's RNG state is checkpointed).

Under torchrun (`simbench.train.distributed`, gloo) every rank takes its contiguous slice of
each global batch of `train.batch_size` keyframes, with the loss normalised by the training
agents of the whole batch; rank 0 alone writes the run directory.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from simbench.config import to_dict
from simbench.errors import ConfigError, DataError, InputFileError
from simbench.io import atomic_write_bytes, atomic_write_json, read_json
from simbench.metrics.forecast import ForecastMetrics, constant_velocity_forecast
from simbench.models.checkpoint import (
    latest_checkpoint,
    save_checkpoint,
    sha256_bytes,
    tensors_to_bytes,
)
from simbench.models.predictor.data import (
    BUILTIN_MAPS,
    PredictorBatch,
    PredictorDataset,
    collate_predictor,
)
from simbench.models.predictor.loss import prediction_loss, to_local
from simbench.models.predictor.model import HiVTPredictor
from simbench.models.predictor.run import PredictorRunConfig
from simbench.train.distributed import DistContext, check_divisible, current_launch, distributed
from simbench.train.logging import RunLogger

WHO = ("ego", "all")
SETS = (*WHO, "turning")


def predictor_dataset(
    cfg: PredictorRunConfig, data: str | Path, maps: str | Path
) -> PredictorDataset:
    """`data` paired with `maps` ("gt" or an export directory) as `cfg` needs them."""
    m = cfg.model
    return PredictorDataset(
        data,
        maps,
        m.map_rank,
        m.history_steps,
        m.future_steps,
        min_score=cfg.train.min_score,
        max_agents=m.max_agents,
        uses_lowrank=m.map_uncertainty == "lowrank",
        invariant=m.reads_invariant,
        factor_rank=m.map_rank if m.map_samples else 0,
    )


def iterate_batches(
    ds: PredictorDataset,
    batch_size: int,
    rank: int,
    order: torch.Tensor | None = None,
    anchors: bool = False,
) -> Iterator[PredictorBatch]:
    """Collated batches of `ds` in `order` (default: dataset order)."""
    idx = range(len(ds)) if order is None else order.tolist()
    idx = list(idx)
    for start in range(0, len(idx), batch_size):
        yield collate_predictor([ds[i] for i in idx[start : start + batch_size]], rank, anchors)


def _lr_factor(step: int, total: int, warmup: int) -> float:
    if warmup and step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


@contextmanager
def _threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _run_record(cfg: PredictorRunConfig, ds: PredictorDataset, maps: str | Path) -> dict:
    maps_path = str(maps) if str(maps) in BUILTIN_MAPS else str(Path(maps).resolve())
    return {
        "config": to_dict(cfg),
        "data": str(Path(ds.root).resolve()),
        "maps": maps_path,
        "num_points": ds.num_points,
        "map_head": ds.map_head,
        "map_rank": ds.map_rank_in,
    }


def train_predictor(
    cfg: PredictorRunConfig,
    data: str | Path,
    maps: str | Path,
    out: str | Path,
    progress: bool = False,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """Train (or resume) a predictor run in `out`; returns the training summary.

    on_epoch(epoch, losses) is called after each epoch's checkpoint is written. Under torchrun
    the ranks share each global batch (`simbench.train.distributed`).
    """
    out = Path(out)
    launch = current_launch()
    check_divisible(cfg.train.batch_size, launch, "train.batch_size")
    ds = predictor_dataset(cfg, data, maps)
    record = _run_record(cfg, ds, maps)
    config_path = out / "config.json"
    if not config_path.exists() and out.is_dir() and any(out.iterdir()):
        raise InputFileError(
            f"run directory {out} is not empty and holds no predictor run (no config.json); "
            "choose a new --out"
        )
    if config_path.exists():
        old = read_json(config_path, "run config")
        if old != record:
            raise ConfigError(
                f"run {out} was started with another config/data/maps; use a new --out"
            )
        summary_path = out / "train_summary.json"
        if (out / "model.safetensors").is_file() and summary_path.is_file():
            return read_json(summary_path, "training summary")  # already finished
    with distributed(torch.device("cpu"), launch) as ctx:
        return _train(cfg, ds, record, out, ctx, progress, on_epoch)


def _train(
    cfg: PredictorRunConfig,
    ds: PredictorDataset,
    record: dict[str, Any],
    out: Path,
    ctx: DistContext,
    progress: bool,
    on_epoch: Callable[[int, dict[str, float]], None] | None,
) -> dict[str, Any]:
    ctx.barrier()  # every rank has checked the run directory before rank 0 writes to it
    if ctx.is_main:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out / "config.json", record)

    tc = cfg.train
    with _threads(tc.num_threads), torch.random.fork_rng(devices=[]):
        torch.manual_seed(tc.seed)  # init and dropout use torch's global RNG, forked here
        model = HiVTPredictor(cfg.model)
        opt = torch.optim.AdamW(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        steps_per_epoch = math.ceil(len(ds) / tc.batch_size)
        total = steps_per_epoch * tc.epochs
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda s: _lr_factor(s, total, tc.warmup_steps)
        )
        logger = RunLogger(out, ["epoch", "loss", "reg", "cls", "lr"]) if ctx.is_main else None
        start_epoch = 0
        ctx.reseed(tc.seed)
        ckpt = latest_checkpoint(out / "ckpt")
        if ckpt is not None:
            model.load_state_dict(ckpt.model)
            opt.load_state_dict(ckpt.optimizer)
            sched.load_state_dict(ckpt.state["scheduler"])
            ctx.restore_rng(ckpt.extra, tc.seed, ckpt.step)
            start_epoch = int(ckpt.state["epoch"]) + 1
            if logger is not None:
                logger.truncate_after(ckpt.step)
        step = start_epoch * steps_per_epoch
        net = ctx.wrap(model)
        epochs: Any = range(start_epoch, tc.epochs)
        if progress and ctx.is_main:
            from tqdm import tqdm

            epochs = tqdm(epochs, desc="train predictor", unit="epoch")
        last: dict[str, float] = {}
        for epoch in epochs:
            model.train()
            sums = {"loss": 0.0, "reg": 0.0, "cls": 0.0}
            gen = torch.Generator().manual_seed(tc.seed * 100_003 + epoch)
            order = torch.randperm(len(ds), generator=gen).tolist()
            for start in range(0, len(order), tc.batch_size):
                local, real = ctx.shard(order[start : start + tc.batch_size])
                batch = collate_predictor(
                    [ds[i] for i in local], cfg.model.map_rank, cfg.model.lane_anchor
                )
                forecast = net(batch.inputs)
                losses = prediction_loss(
                    forecast, batch.future, batch.future_valid, batch.inputs.agent_mask
                )
                # the loss's normaliser: agents with a valid future step
                agents = int((batch.inputs.agent_mask & batch.future_valid.any(-1)).sum())
                loss, values = ctx.reduce_loss(losses, "loss", agents, real, forecast)
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), tc.grad_clip)
                opt.step()
                sched.step()
                step += 1
                for k in sums:
                    sums[k] += values[k]
            last = {k: v / steps_per_epoch for k, v in sums.items()}
            if not all(np.isfinite(v) for v in last.values()):
                raise DataError(f"predictor training diverged at epoch {epoch}: {last}")
            rng = ctx.rng_state()  # collective: every rank's RNG state goes to rank 0
            if logger is not None:  # rank 0
                logger.log(step, {"epoch": epoch, **last, "lr": sched.get_last_lr()[0]})
                save_checkpoint(
                    out / "ckpt",
                    step,
                    model.state_dict(),
                    opt.state_dict(),
                    {"epoch": epoch, "scheduler": sched.state_dict()},
                    extra_tensors=rng,
                )
            if on_epoch is not None:
                on_epoch(epoch, last)
        if logger is not None:
            logger.close()
    summary = {
        "epochs": tc.epochs,
        "steps": step,
        "keyframes": len(ds),
        "skipped": ds.skipped,
        **last,
    }
    if ctx.is_main:
        data = tensors_to_bytes(model.state_dict())
        atomic_write_bytes(out / "model.safetensors", data)
        # The weights' checksum, checked on load as the mapper's is.
        atomic_write_json(out / "train_summary.json", {**summary, "sha256": sha256_bytes(data)})
    ctx.barrier()  # the final model exists when any rank returns
    return summary


TURN_THRESHOLD = np.deg2rad(20.0)  # a "map-dependent" agent turns by more than this in 3 s


def _mixture_nll(forecast: Any, future: torch.Tensor) -> torch.Tensor:
    """−log p(future) under the K-mode Laplace mixture, nats per agent: (B, A)."""
    target = to_local(future, forecast.origin, forecast.heading)[:, :, None]
    dist = torch.distributions.Laplace(forecast.loc, forecast.scale)
    log_k = dist.log_prob(target).sum((-1, -2))  # (B, A, K)
    return -torch.logsumexp(log_k + forecast.logits.log_softmax(-1), -1)


def evaluate_predictor(
    model: HiVTPredictor,
    cfg: PredictorRunConfig,
    record: dict[str, Any],
    data: str | Path,
    maps: str | Path,
    batch_size: int = 32,
    map_shift: float = 0.0,
    wrong_map: bool = False,
) -> dict[str, Any]:
    """minADE_K / minFDE_K / MR (2 m), minADE1 / minFDE1 (the most probable mode) and the
    forecast NLL (nats per agent, the whole 3 s future under the mixture) for the ego, all
    agents, and the map-dependent subset `turning` (agents whose heading changes by more than
    20° over the future); plus the constant-velocity baseline (one mode) on the same agents,
    on `data` with `maps`. map_shift / wrong_map perturb the maps (`perturb.perturb_maps`).

    Raises `DataError` when the dataset's N differs from the one the model was trained on.
    """
    from simbench.models.predictor.perturb import perturb_maps

    ds = predictor_dataset(cfg, data, maps)
    if ds.num_points != record["num_points"]:
        raise DataError(
            f"dataset {data} has N = {ds.num_points} points per element but the predictor was "
            f"trained with N = {record['num_points']}"
        )
    perturb_maps(ds, shift=map_shift, wrong=wrong_map)
    metrics = {(who, what): ForecastMetrics() for who in SETS for what in ("model", "cv", "top")}
    nll: dict[str, list[np.ndarray]] = {who: [] for who in SETS}
    f = cfg.model.future_steps
    with torch.inference_mode():
        for start in range(0, len(ds), batch_size):
            items = [ds[i] for i in range(start, min(len(ds), start + batch_size))]
            batch = collate_predictor(items, cfg.model.map_rank, cfg.model.lane_anchor)
            inp = batch.inputs
            b, a = inp.agent_mask.shape
            out = model(inp)
            modes = out.loc_scene().reshape(b * a, cfg.model.num_modes, f, 2).numpy()
            top = out.logits.argmax(-1).reshape(-1).numpy()
            top_mode = modes[np.arange(b * a), top][:, None]
            agent_nll = _mixture_nll(out, batch.future).reshape(-1).numpy()
            hist = inp.history.reshape(b * a, -1, 2).numpy()
            cv = constant_velocity_forecast(hist, inp.history_valid.reshape(b * a, -1).numpy(), f)
            fut, fvalid = batch.future.reshape(b * a, f, 2), batch.future_valid.reshape(b * a, f)
            mask = inp.agent_mask.numpy()
            ego = np.zeros_like(mask)
            ego[np.arange(b), batch.ego_index.numpy()] = True
            turn = np.zeros(mask.shape, np.float32)
            for row, (sample, _) in enumerate(items):
                if sample.turn is not None:
                    turn[row, : len(sample.turn)] = sample.turn
            turning = mask & (turn > TURN_THRESHOLD)
            full = fvalid.numpy().all(-1)
            for who, sel in (("ego", ego & mask), ("all", mask), ("turning", turning)):
                sel = sel.reshape(-1)
                t, v = fut.numpy()[sel], fvalid.numpy()[sel]
                metrics[who, "model"].update(modes[sel], t, v)
                metrics[who, "top"].update(top_mode[sel], t, v)
                metrics[who, "cv"].update(cv[sel], t, v)
                nll[who].append(agent_nll[sel & full])
    k = cfg.model.num_modes

    def table(what: str) -> dict[str, dict[str, float]]:
        res = {who: metrics[who, what].compute() for who in SETS}
        return {
            f"minADE{k}": {w: r["minADE"] for w, r in res.items()},
            f"minFDE{k}": {w: r["minFDE"] for w, r in res.items()},
            "MR": {w: r["MR"] for w, r in res.items()},
        }

    top_res = {who: metrics[who, "top"].compute() for who in SETS}

    def mean(parts: list[np.ndarray]) -> float:
        vals = np.concatenate(parts) if parts else np.zeros(0)
        return float(vals.mean()) if len(vals) else float("nan")

    return {
        **table("model"),
        "minADE1": {w: r["minADE"] for w, r in top_res.items()},
        "minFDE1": {w: r["minFDE"] for w, r in top_res.items()},
        "NLL": {w: mean(nll[w]) for w in SETS},
        "constant_velocity": table("cv"),
        "count": {who: metrics[who, "model"].count for who in SETS},
        "keyframes": len(ds),
        "skipped": ds.skipped,
        "data": str(Path(data).resolve()),
        "maps": str(maps),
        "map_head": ds.map_head,
        "map_shift": map_shift,
        "wrong_map": wrong_map,
    }
