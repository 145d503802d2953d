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
    name: str, mean: torch.Tensor, extra: torch.Tensor, rank: int, kappa: float = 1.0
) -> Any:
    """The head's distribution over flattened polylines.

    mean: (..., 2N) metres; extra: (..., num_extra) raw parameters; kappa scales the low-rank
    part (lrpd's curriculum; other heads ignore it).
    """
    cls = head_class(name)
    raw = torch.cat([mean, extra], dim=-1)
    return cls.from_raw(raw, mean.shape[-1], rank=rank, kappa=kappa)


__all__ = ["distribution", "head_class", "head_names", "num_extra", "num_raw"]
