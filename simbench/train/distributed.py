"""Data-parallel training across processes launched by torchrun (gloo on CPU, nccl on CUDA).

A launch is detected from the variables torchrun sets (``WORLD_SIZE``, ``RANK``,
``LOCAL_RANK``) or from a process group the caller already initialised. Without one, every
helper here is the identity, so a single process trains exactly as before.

The training loops keep the *global* batch and the epoch order of a single process; each rank
takes its contiguous slice of every global batch (`DistContext.shard`), and the loss, which the
loss modules normalise by counts of the local slice (matched GT elements, agents), is
re-weighted to the count summed over ranks (`DistContext.reduce_loss`). The gradient averaged
by `DistributedDataParallel` is then the single-process full-batch gradient, up to float
rounding of the sums.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from simbench.errors import ConfigError

T = TypeVar("T")
RNG_KEY = "rng/torch"
_LAUNCH_VARS = ("WORLD_SIZE", "RANK", "LOCAL_RANK")


@dataclass(frozen=True)
class Launch:
    """Where this process stands in a launch: world_size processes, this one's rank and its
    rank on this node (its GPU index under nccl)."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def _env_int(env: Mapping[str, str], name: str) -> int:
    text = env.get(name)
    if text is None:
        raise ConfigError(f"{name} is not set but WORLD_SIZE is; launch with torchrun")
    try:
        return int(text)
    except ValueError:
        raise ConfigError(f"{name}={text!r} is not an integer; launch with torchrun") from None


def current_launch(env: Mapping[str, str] | None = None) -> Launch:
    """The launch of this process: an initialised process group, else torchrun's variables.

    No ``WORLD_SIZE`` (a plain ``python -m simbench``) is a single process. Inconsistent
    variables raise `ConfigError`.
    """
    import torch.distributed as dist

    env = os.environ if env is None else env
    if dist.is_available() and dist.is_initialized():
        rank = dist.get_rank()
        local = _env_int(env, "LOCAL_RANK") if "LOCAL_RANK" in env else rank
        return Launch(dist.get_world_size(), rank, local)
    if "WORLD_SIZE" not in env:
        return Launch()
    world, rank, local = (_env_int(env, name) for name in _LAUNCH_VARS)
    if world < 1 or not 0 <= rank < world or local < 0:
        raise ConfigError(
            f"inconsistent torchrun variables WORLD_SIZE={world} RANK={rank} LOCAL_RANK={local}"
        )
    return Launch(world, rank, local)


def check_divisible(batch_size: int, launch: Launch, key: str) -> None:
    """Raise `ConfigError` unless the global `batch_size` splits evenly over the processes."""
    if batch_size % launch.world_size:
        raise ConfigError(
            f"{key} = {batch_size} is not divisible by the {launch.world_size} processes of "
            f"this launch; choose a multiple of {launch.world_size} (it is the global batch)"
        )


def rank_slice(n: int, world_size: int, rank: int) -> slice:
    """Rank `rank`'s contiguous share of `n` items; shares differ in size by at most one (some
    are empty when n < world_size) and, in rank order, tile range(n)."""
    return slice(rank * n // world_size, (rank + 1) * n // world_size)


def rank_seed(seed: int, *key: int) -> int:
    """A 64-bit torch seed derived from (seed, *key) through `np.random.SeedSequence`."""
    return int(np.random.SeedSequence([seed, *key]).generate_state(1, np.uint64)[0] >> 1)


def _tensors(obj: Any) -> Iterator[torch.Tensor]:
    """Every tensor inside nested lists, tuples, dicts and dataclasses."""
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, (list, tuple)):
        for item in obj:
            yield from _tensors(item)
    elif isinstance(obj, dict):
        for item in obj.values():
            yield from _tensors(item)
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _tensors(getattr(obj, f.name))


def _with_strides_of(param: torch.Tensor) -> Any:
    """A gradient hook giving `param`'s gradient `param`'s strides.

    Autograd may hand a parameter with size-1 dimensions a gradient whose strides differ in
    those dimensions (e.g. the backward of expand + cat); the values are right, but DDP copies
    it into its bucket with a "grad strides do not match" warning on every run.
    """

    def hook(grad: torch.Tensor) -> torch.Tensor:
        if grad.stride() == param.stride():
            return grad
        return torch.empty_like(param).copy_(grad)

    return hook


@dataclass(frozen=True)
class DistContext:
    """One run's view of the launch; with world_size 1 every method is the identity.

    device: this process's device (``cuda:<local rank>`` under nccl).
    """

    launch: Launch
    device: torch.device

    @property
    def enabled(self) -> bool:
        return self.launch.enabled

    @property
    def world_size(self) -> int:
        return self.launch.world_size

    @property
    def rank(self) -> int:
        return self.launch.rank

    @property
    def is_main(self) -> bool:
        """Rank 0: the one process that writes checkpoints, logs and the final model."""
        return self.launch.rank == 0

    def barrier(self) -> None:
        if not self.enabled:
            return
        if self.device.type == "cuda":  # nccl: on this rank's GPU, not a guessed one
            torch.distributed.barrier(device_ids=[self.device.index])
        else:
            torch.distributed.barrier()

    def all_reduce_sum(self, values: Sequence[float]) -> list[float]:
        """Element-wise sums over ranks of `values` (float64)."""
        if not self.enabled:
            return [float(v) for v in values]
        t = torch.tensor(list(values), dtype=torch.float64, device=self.device)
        torch.distributed.all_reduce(t)
        return t.cpu().tolist()

    def all_reduce_scalar(self, value: float) -> float:
        """The sum over ranks of one float."""
        return self.all_reduce_sum([value])[0]

    def shard(self, batch: Sequence[T]) -> tuple[list[T], bool]:
        """This rank's contiguous slice of a global batch, and whether it is real.

        A slice can only be empty for a final partial batch smaller than the world; every rank
        must still run forward and backward (DDP reduces gradients collectively), so an empty
        slice is replaced by a stand-in (the batch's last item) that `reduce_loss` weights 0.
        """
        if not batch:
            raise ValueError("a global batch is never empty")
        items = list(batch[rank_slice(len(batch), self.world_size, self.rank)])
        return (items, True) if items else ([batch[-1]], False)

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """`DistributedDataParallel(model)` in a launch, else `model` itself."""
        if not self.enabled:
            return model
        from torch.nn.parallel import DistributedDataParallel

        for p in model.parameters():
            if p.requires_grad:
                p.register_hook(_with_strides_of(p))
        ids = [self.device.index] if self.device.type == "cuda" else None
        return DistributedDataParallel(model, device_ids=ids)

    def reduce_loss(
        self,
        terms: Mapping[str, torch.Tensor],
        total: str,
        count: int,
        real: bool,
        outputs: Any = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss this rank back-propagates, and every term of the global-batch loss.

        terms: scalar loss terms of this rank's slice, each normalised by max(count, 1) with
        `count` the slice's normalising count (matched GT elements, training agents); total:
        the key of the term to back-propagate; real: False for a `shard` stand-in; outputs:
        the model's outputs, tied into the graph with weight 0 so that every parameter gets a
        gradient on every rank (DDP requires it) even when the loss ignores some outputs.

        The global term is sum_r max(c_r, 1) t_r / max(sum_r c_r, 1), exactly how one process
        normalises the whole batch; this rank's loss is its share of that, times the world size
        that DDP's gradient averaging divides by. Returns (loss, {key: global value}); one
        all-reduce of len(terms) + 1 floats.
        """
        if not self.enabled:
            return terms[total], {k: float(v.detach()) for k, v in terms.items()}
        keys = list(terms)
        weight = float(max(count, 1)) if real else 0.0
        sums = self.all_reduce_sum(
            [count if real else 0, *(weight * float(terms[k].detach()) for k in keys)]
        )
        norm = max(sums[0], 1.0)
        loss = terms[total] * (weight / norm * self.world_size)
        tied = [t.sum() for t in _tensors(outputs) if t.requires_grad]
        if tied:
            loss = loss + 0.0 * torch.stack(tied).sum()
        return loss, {k: s / norm for k, s in zip(keys, sums[1:])}

    def reseed(self, seed: int) -> None:
        """Seed torch's global RNG (dropout) on ranks > 0 from (seed, rank), so that their
        draws are independent of rank 0's; rank 0 and a single process keep their stream."""
        if self.rank > 0:
            torch.manual_seed(rank_seed(seed, self.rank))

    def rng_state(self) -> dict[str, torch.Tensor]:
        """Torch's global RNG state of every rank for a checkpoint (a collective call).

        Rank 0's is ``rng/torch`` (all a single process saves), rank r's ``rng/torch/rank-r``.
        """
        state = torch.get_rng_state()
        if not self.enabled:
            return {RNG_KEY: state}
        mine = state.to(self.device)
        parts = [torch.empty_like(mine) for _ in range(self.world_size)]
        torch.distributed.all_gather(parts, mine)
        out = {RNG_KEY: parts[0].cpu()}
        out.update({f"{RNG_KEY}/rank-{r}": parts[r].cpu() for r in range(1, self.world_size)})
        return out

    def restore_rng(self, extra: Mapping[str, torch.Tensor], seed: int, step: int) -> None:
        """Restore this rank's RNG state from a checkpoint's extra tensors. A checkpoint from a
        smaller world lacks the state of the new ranks: they seed from (seed, rank, step)."""
        key = RNG_KEY if self.rank == 0 else f"{RNG_KEY}/rank-{self.rank}"
        if key in extra:
            torch.set_rng_state(extra[key])
        else:
            torch.manual_seed(rank_seed(seed, self.rank, step))


def _rank_device(device: torch.device, launch: Launch) -> torch.device:
    if device.type != "cuda" or not launch.enabled:
        return device
    if device.index is not None:
        raise ConfigError(
            f"--device {device} names one GPU; under torchrun pass --device cuda and each "
            f"process uses cuda:LOCAL_RANK"
        )
    if launch.local_rank >= torch.cuda.device_count():
        raise ConfigError(
            f"LOCAL_RANK={launch.local_rank} but this node has {torch.cuda.device_count()} "
            f"CUDA device(s); lower --nproc_per_node"
        )
    return torch.device("cuda", launch.local_rank)


@contextmanager
def distributed(device: torch.device, launch: Launch | None = None) -> Iterator[DistContext]:
    """The `DistContext` of this process for one training run.

    In a torchrun launch this initialises the default process group (nccl when `device` is
    CUDA, else gloo; rendezvous from ``MASTER_ADDR``/``MASTER_PORT``) and destroys it on exit,
    on error too. A group the caller initialised is used and left alone; a single process
    initialises nothing.
    """
    launch = current_launch() if launch is None else launch
    if not launch.enabled:
        yield DistContext(launch, device)
        return
    import torch.distributed as dist

    dev = _rank_device(device, launch)
    created = not dist.is_initialized()
    if created:
        if dev.type == "cuda":
            torch.cuda.set_device(dev)
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    try:
        yield DistContext(launch, dev)
    finally:
        if created:
            dist.destroy_process_group()


__all__ = [
    "DistContext",
    "Launch",
    "check_divisible",
    "current_launch",
    "distributed",
    "rank_seed",
    "rank_slice",
]
