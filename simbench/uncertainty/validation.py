"""Argument checks shared by the uncertainty heads.

Every failed check raises `simbench.errors.ConfigError` with a one-line message that names the
head and the argument (e.g. ``lrpd: factor has shape (4, 40, 9) ...``), so a mapper
configured with a wrong dimension or rank fails at construction, not deep inside a solve.
"""

from __future__ import annotations

import numpy as np
import torch

from simbench.errors import ConfigError

FLOAT_DTYPES = (torch.float32, torch.float64)


def check_dim(head: str, dim: int) -> int:
    """Check that `dim` (= 2N, flattened x/y coordinates of N points) is a positive even int."""
    if isinstance(dim, bool) or not isinstance(dim, int):
        raise ConfigError(f"{head}: dim must be an integer 2N, got {dim!r}")
    if dim < 2 or dim % 2:
        raise ConfigError(
            f"{head}: dim must be even and >= 2 (x, y per point: dim = 2N), got dim = {dim}"
        )
    return dim


def check_rank(head: str, rank: int, dim: int, *, low: int = 0) -> int:
    """Check `low <= rank <= dim` for an integer rank R."""
    if isinstance(rank, bool) or not isinstance(rank, int):
        raise ConfigError(f"{head}: rank must be an integer, got {rank!r}")
    if rank < low or rank > dim:
        raise ConfigError(
            f"{head}: rank = {rank} is out of range; allowed [{low}, dim] with dim = 2N = {dim}"
        )
    return rank


def check_tensor(head: str, name: str, value: object, min_ndim: int = 1) -> torch.Tensor:
    """Check that `value` is a float32/float64 tensor with at least `min_ndim` dimensions."""
    if not isinstance(value, torch.Tensor):
        raise ConfigError(f"{head}: {name} must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype not in FLOAT_DTYPES:
        raise ConfigError(f"{head}: {name} must be float32 or float64, got {value.dtype}")
    if value.ndim < min_ndim:
        raise ConfigError(
            f"{head}: {name} must have at least {min_ndim} dimension(s), got shape "
            f"{tuple(value.shape)}"
        )
    return value


def check_mean(head: str, mean: object) -> int:
    """Check the mean (..., 2N) of a head: a float tensor with an even last dim; returns 2N."""
    mean = check_tensor(head, "mean", mean)
    return check_dim(head, int(mean.shape[-1]))


def check_param(
    head: str,
    name: str,
    t: object,
    mean: torch.Tensor,
    expected: tuple[int, ...],
    hint: str,
    *,
    min_ndim: int = 1,
) -> torch.Tensor:
    """Check a parameter tensor: float, same dtype/device as `mean`, exact shape `expected`."""
    t = check_tensor(head, name, t, min_ndim=min_ndim)
    check_same_kind(head, "mean", mean, **{name: t})
    check_shape(head, name, t, expected, hint)
    return t


def check_elementwise_positive(head: str, name: str, t: torch.Tensor, mean: torch.Tensor) -> None:
    """Check a mean (..., 2N) and a per-coordinate parameter of its shape that must be > 0."""
    check_mean(head, mean)
    t = check_param(head, name, t, mean, tuple(mean.shape), "mean.shape")
    check_finite(head, "mean", mean)
    check_positive(head, name, t)


def check_cholesky_values(head: str, mean: torch.Tensor, scale_tril: torch.Tensor) -> None:
    """Check a finite mean and a finite Cholesky factor with a positive diagonal."""
    check_finite(head, "mean", mean)
    check_finite(head, "scale_tril", scale_tril)
    check_positive(head, "scale_tril diagonal", scale_tril.diagonal(dim1=-2, dim2=-1))


def check_same_kind(head: str, ref_name: str, ref: torch.Tensor, **others: torch.Tensor) -> None:
    """Check that tensors share dtype and device with `ref`."""
    for name, t in others.items():
        if t.dtype != ref.dtype:
            raise ConfigError(f"{head}: {name} has dtype {t.dtype} but {ref_name} has {ref.dtype}")
        if t.device != ref.device:
            raise ConfigError(f"{head}: {name} is on {t.device} but {ref_name} is on {ref.device}")


def check_shape(
    head: str, name: str, t: torch.Tensor, expected: tuple[int, ...], hint: str
) -> None:
    """Check an exact shape; `hint` spells the expected layout, e.g. ``(..., 2N, R)``."""
    if tuple(t.shape) != tuple(expected):
        raise ConfigError(
            f"{head}: {name} has shape {tuple(t.shape)}, expected {hint} = {tuple(expected)}"
        )


def all_finite(t: torch.Tensor) -> bool:
    """True when every entry is finite, in one reduction pass for the common case.

    A finite sum implies finite entries (NaN and ±Inf propagate through a sum); only when the
    sum is not finite (non-finite entries, or overflow of a huge but finite tensor) is the exact
    elementwise test run.
    """
    with torch.no_grad():
        if bool(torch.isfinite(t.sum())):
            return True
        return bool(torch.isfinite(t).all())


def check_finite(head: str, name: str, t: torch.Tensor) -> None:
    """Raise unless every entry of `t` is finite."""
    if not all_finite(t):
        with torch.no_grad():
            bad = int((~torch.isfinite(t)).sum())
        raise ConfigError(f"{head}: {name} has {bad} non-finite (NaN or Inf) entries")


def check_positive(head: str, name: str, t: torch.Tensor) -> None:
    """Raise unless every entry of `t` is finite and > 0."""
    check_finite(head, name, t)
    if not t.numel():
        return
    low = float(t.detach().amin())  # one reduction; ~10x cheaper than (t > 0).all() on CPU
    if not low > 0:
        raise ConfigError(f"{head}: {name} must be > 0 everywhere, got min {low:g}")


def as_kappa(head: str, kappa: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Turn κ (a float or a tensor) into a tensor of `like`'s dtype and device; check κ >= 0."""
    if isinstance(kappa, bool):
        raise ConfigError(f"{head}: kappa must be a number or tensor, got {kappa!r}")
    if isinstance(kappa, (int, float)):
        kappa_t = torch.tensor(float(kappa), dtype=like.dtype, device=like.device)
    elif isinstance(kappa, torch.Tensor):
        if not (kappa.is_floating_point() or kappa.dtype == torch.int64):
            raise ConfigError(f"{head}: kappa must be a float tensor, got {kappa.dtype}")
        kappa_t = kappa.to(dtype=like.dtype, device=like.device)
    else:
        raise ConfigError(f"{head}: kappa must be a number or tensor, got {type(kappa).__name__}")
    check_finite(head, "kappa", kappa_t)
    if kappa_t.numel() and bool((kappa_t.detach() < 0).any()):
        raise ConfigError(f"{head}: kappa must be >= 0, got min {float(kappa_t.detach().min()):g}")
    return kappa_t


def check_broadcast(head: str, name: str, t: torch.Tensor, batch: tuple[int, ...]) -> None:
    """Check that `t` broadcasts to the batch shape `batch` without changing it."""
    try:
        out = broadcast_shape(tuple(t.shape), batch)
    except ValueError:
        out = None
    if out != batch:
        raise ConfigError(
            f"{head}: {name} with shape {tuple(t.shape)} does not broadcast to the batch shape "
            f"{batch}"
        )


def broadcast_shape(*shapes: tuple[int, ...]) -> tuple[int, ...]:
    """The broadcast of `shapes` (ValueError where they do not broadcast). Shape arithmetic
    only: `torch.broadcast_shapes` imports sympy on its first call (≈ 0.8 s CPU) and costs
    0.1 ms a call after, in the closed loop's per-step mapper and predictor calls."""
    return tuple(int(n) for n in np.broadcast_shapes(*shapes))
