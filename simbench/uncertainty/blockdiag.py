"""``blockdiag``: a Gaussian with one 2×2 covariance per point (Zhang et al. 2025).

Points are independent; within a point, x and y are correlated. Each block is parametrised by
its lower Cholesky factor T = [[a, 0], [c, b]] (a, b > 0, m), so Σ_i = T Tᵀ and all the
algebra is closed-form 2×2 (no batched LAPACK calls).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Self

import torch

from simbench.errors import ConfigError
from simbench.uncertainty.base import KappaLike, PolylineDistribution
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.transforms import SCALE_FLOOR, positive
from simbench.uncertainty.validation import (
    check_cholesky_values,
    check_dim,
    check_mean,
    check_param,
    check_rank,
)


@HEADS.register("blockdiag")
@dataclass(frozen=True, eq=False)
class BlockDiagGauss(PolylineDistribution):
    """Independent points with a full 2×2 covariance each.

    Attributes:
        mean: (..., 2N) m, flattened (x1, y1, …, xN, yN).
        scale_tril: (..., N, 2, 2) m, lower-triangular Cholesky factor of each point's
            covariance, positive diagonal, zero upper entry.
        validate: check the arguments at construction.
    """

    name: ClassVar[str] = "blockdiag"
    default_floor: ClassVar[float] = SCALE_FLOOR
    mean: torch.Tensor
    scale_tril: torch.Tensor
    validate: bool = True

    def __post_init__(self) -> None:
        if not self.validate:
            return
        dim = check_mean(self.name, self.mean)
        expected = (*self.mean.shape[:-1], dim // 2, 2, 2)
        hint = "(..., N, 2, 2)"
        check_param(self.name, "scale_tril", self.scale_tril, self.mean, expected, hint, min_ndim=3)
        check_cholesky_values(self.name, self.mean, self.scale_tril)
        if bool((self.scale_tril[..., 0, 1] != 0).any()):
            raise ConfigError(f"{self.name}: scale_tril must be lower triangular ([..., 0, 1] = 0)")

    @classmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """5N: mean (2N) then (s_a, c, s_b) per point (3N)."""
        check_rank(cls.name, rank, check_dim(cls.name, dim))
        return dim + 3 * (dim // 2)

    @classmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """params (..., 3N) = (s_a, c, s_b) per point (N × 3).

        a = softplus(s_a) + floor, b = softplus(s_b) + floor (default floor 1e-3 m), c raw (m).
        """
        per_point = params.reshape(*mean.shape[:-1], mean.shape[-1] // 2, 3)
        a = positive(per_point[..., 0], floor)
        c = per_point[..., 1]
        b = positive(per_point[..., 2], floor)
        zero = torch.zeros_like(c)
        tril = torch.stack([a, zero, c, b], dim=-1).reshape(*c.shape, 2, 2)
        return cls(mean=mean, scale_tril=tril)

    def _abc(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        t = self.scale_tril
        return t[..., 0, 0], t[..., 1, 1], t[..., 1, 0]

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Gaussian log density in nats, shape broadcast(x.shape[:-1], batch)."""
        return self._gaussian_log_prob(x)

    def log_det(self) -> torch.Tensor:
        """Σ_i log|T_i T_iᵀ| = 2 Σ_i (log a_i + log b_i), (...)."""
        a, b, _ = self._abc()
        return 2.0 * (a.log() + b.log()).sum(-1)

    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        """Σ_i ‖T_i⁻¹ r_i‖² by 2×2 forward substitution."""
        a, b, c = self._abc()
        r = r.reshape(*r.shape[:-1], self.num_points, 2)
        z1 = r[..., 0] / a
        z2 = (r[..., 1] - c * z1) / b
        return (z1.square() + z2.square()).sum(-1)

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """μ + T ε per point, (n, ..., 2N) m."""
        eps = self._normal(n, generator, self.num_points, 2)
        a, b, c = self._abc()
        dx = a * eps[..., 0]
        dy = c * eps[..., 0] + b * eps[..., 1]
        return self.mean + torch.stack([dx, dy], dim=-1).reshape(n, *self.mean.shape)

    def marginals(self) -> torch.Tensor:
        """T_i T_iᵀ, (..., N, 2, 2) m²."""
        return self.scale_tril @ self.scale_tril.mT

    def covariance(self) -> torch.Tensor:
        """Block-diagonal Σ, (..., 2N, 2N) m²."""
        n = self.num_points
        blocks = self.marginals()  # (..., N, 2, 2)
        eye = torch.eye(n, dtype=self.dtype, device=self.device)
        dense = eye[:, None, :, None] * blocks.unsqueeze(-2)  # (..., N, 2, N, 2)
        return dense.reshape(*self.batch_shape, self.dim, self.dim)
