"""Positivity transforms from raw (unconstrained) network outputs to distribution parameters.

All are smooth, elementwise, dtype-preserving and autograd-safe for any finite input:
softplus never overflows (it is linear for large inputs), and the floor keeps variances and
scales away from zero so that 1/D and log D stay finite.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Floor added to variances (D of iid-gauss and lrpd), m². 1e-6 m² is a 1 mm standard deviation.
VAR_FLOOR = 1e-6
#: Floor added to scales (Laplace b, Cholesky diagonals), m.
SCALE_FLOOR = 1e-3


def positive(raw: torch.Tensor, floor: float) -> torch.Tensor:
    """softplus(raw) + floor, elementwise; same shape and dtype as `raw`, > floor everywhere."""
    return F.softplus(raw) + floor


def safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """√x for x >= 0 whose gradient is finite (zero) at x = 0 instead of infinite."""
    tiny = torch.finfo(x.dtype).tiny
    return torch.where(x > 0, x.clamp_min(tiny).sqrt(), torch.zeros_like(x))
