"""``iid-gauss``: a diagonal Gaussian, Σ = diag(D).

log N(x; μ, diag D) = −½ (2N·log 2π + Σ log D + Σ (x − μ)² / D). The terms are computed with
the same expressions as the ``lrpd`` head's, so ``lrpd`` with κ = 0 returns the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Self

import torch

from simbench.uncertainty.base import KappaLike, PolylineDistribution
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.transforms import VAR_FLOOR, positive
from simbench.uncertainty.validation import check_dim, check_elementwise_positive, check_rank


@HEADS.register("iid-gauss")
@dataclass(frozen=True, eq=False)
class IIDGauss(PolylineDistribution):
    """Independent Gaussian coordinates.

    Attributes:
        mean: (..., 2N) m, flattened (x1, y1, …, xN, yN).
        var: (..., 2N) m², variances D > 0.
        validate: check the arguments at construction.
    """

    name: ClassVar[str] = "iid-gauss"
    default_floor: ClassVar[float] = VAR_FLOOR
    floor_unit: ClassVar[str] = "variance"
    mean: torch.Tensor
    var: torch.Tensor
    validate: bool = True

    def __post_init__(self) -> None:
        if self.validate:
            check_elementwise_positive(self.name, "var", self.var, self.mean)

    @classmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """4N: mean (2N) then raw variances (2N)."""
        check_rank(cls.name, rank, check_dim(cls.name, dim))
        return 2 * dim

    @classmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """params (..., 2N) = s, D = softplus(s) + floor (default 1e-6 m²)."""
        return cls(mean=mean, var=positive(params, floor))

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Gaussian log density in nats, shape broadcast(x.shape[:-1], batch)."""
        return self._gaussian_log_prob(x)

    def log_det(self) -> torch.Tensor:
        """Σ log D, (...)."""
        return self.var.log().sum(-1)

    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        """Σ r² / D."""
        return (r.square() * self.var.reciprocal()).sum(-1)

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """μ + √D·ε, (n, ..., 2N) m."""
        return self.mean + self.var.sqrt() * self._normal(n, generator, self.dim)

    def marginals(self) -> torch.Tensor:
        """diag(D_x, D_y) per point, (..., N, 2, 2) m²."""
        return torch.diag_embed(self.var.reshape(*self.batch_shape, self.num_points, 2))

    def covariance(self) -> torch.Tensor:
        """diag(D), (..., 2N, 2N) m²."""
        return torch.diag_embed(self.var)
