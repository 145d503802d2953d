"""Thin adapter between the mapper and the uncertainty heads of `simbench.uncertainty`.

The mapper produces, per predicted element, the point mean (2N, metres, flattened as
x1, y1, ..., xN, yN) and the head's remaining raw parameters; this module concatenates them
into the head's raw vector (mean first) and builds the distribution.
"""

from __future__ import annotations

from typing import Any

import torch


def _heads():
    from simbench.uncertainty import HEADS

    return HEADS


def head_class(name: str) -> Any:
    """The registered head class `name`; unknown names raise `RegistryError` listing the known."""
    return _heads().get(name)


def head_names() -> list[str]:
    return _heads().names()


def num_raw(name: str, num_points: int, rank: int) -> int:
    """Raw outputs per element of head `name` at dimension 2N and rank R, mean included."""
    return int(head_class(name).num_params(2 * num_points, rank))


def num_extra(name: str, num_points: int, rank: int) -> int:
    """Raw outputs per element besides the 2N mean coordinates."""
    return num_raw(name, num_points, rank) - 2 * num_points


def distribution(
    name: str,
    mean: torch.Tensor,
    extra: torch.Tensor,
    rank: int,
    kappa: float = 1.0,
    *,
    min_std: float | None = None,
    factor_bound: float | None = None,
) -> Any:
    """The head's distribution over flattened polylines.

    mean: (..., 2N) metres; extra: (..., num_extra) raw parameters; kappa scales the low-rank
    part (lrpd's curriculum; other heads ignore it). min_std (m): the floor of every
    coordinate's spread — min_std² on variances, min_std on scales — (None: the head's
    default floor). factor_bound (m): lrpd's L = b·tanh(raw / b) (None: L unbounded).
    """
    cls = head_class(name)
    dim = mean.shape[-1]
    if factor_bound is not None:
        extra = bound_factor(name, extra, dim, factor_bound)
    floor = None if min_std is None else head_floor(name, min_std)
    raw = torch.cat([mean, extra], dim=-1)
    return cls.from_raw(raw, dim, rank=rank, kappa=kappa, floor=floor)


def head_floor(name: str, min_std: float) -> float:
    """The `floor` of head `name` for a minimum spread of min_std metres per coordinate:
    min_std² for heads whose floor bounds variances, min_std for those bounding scales."""
    unit = getattr(head_class(name), "floor_unit", "scale")
    return float(min_std) ** 2 if unit == "variance" else float(min_std)


def bound_factor(name: str, extra: torch.Tensor, dim: int, bound: float) -> torch.Tensor:
    """lrpd's raw extra with its factor L mapped to b·tanh(L / b) (other heads unchanged)."""
    if name != "lrpd":
        return extra
    b = float(bound)
    return torch.cat([extra[..., :dim], b * torch.tanh(extra[..., dim:] / b)], dim=-1)


def bounded_extra(cfg: Any, extra: torch.Tensor) -> torch.Tensor:
    """`bound_factor` with a mapper `ModelConfig`'s head and bound."""
    return bound_factor(cfg.head, extra, 2 * cfg.num_points, cfg.factor_bound)


__all__ = [
    "bound_factor",
    "bounded_extra",
    "distribution",
    "head_class",
    "head_floor",
    "head_names",
    "num_extra",
    "num_raw",
]
