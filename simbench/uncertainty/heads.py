"""The registry of uncertainty heads: name -> distribution class.

Each registered class is a `PolylineDistribution` subclass with the class methods
``num_params(dim, rank)`` and ``from_raw(raw, dim, rank=..., kappa=..., floor=...)``::

    head = HEADS.get("lrpd")
    dist = head.from_raw(raw, dim=40, rank=8, kappa=1.0)  # raw: (..., head.num_params(40, 8))
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from simbench.registry import Registry

if TYPE_CHECKING:
    from simbench.uncertainty.base import PolylineDistribution

HEADS: Registry[type[PolylineDistribution]] = Registry("uncertainty head")
