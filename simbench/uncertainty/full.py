"""``full``: a dense Gaussian per element, Σ = S Sᵀ with S a lower Cholesky factor.

The reference of the paper (unstable to train at scale: O(N²) outputs, O(N³) solves), and the
container the calibration metrics use for the known true covariance of the corruptor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Self

import torch

from simbench.errors import ConfigError
from simbench.uncertainty.base import KappaLike, PolylineDistribution
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.transforms import SCALE_FLOOR, positive
from simbench.uncertainty.validation import (
    broadcast_shape,
    check_cholesky_values,
    check_dim,
    check_finite,
    check_mean,
    check_param,
    check_rank,
    check_tensor,
)


def solve_lower(tril: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """S⁻¹ r for lower-triangular S (*batch, d, d) and r (..., d) broadcast against the batch.

    Extra leading dims of r become right-hand sides of one batched solve (S is not copied).
    Returns (broadcast(r.shape[:-1], batch), d).
    """
    batch = tuple(tril.shape[:-2])
    dim = tril.shape[-1]
    out = broadcast_shape(tuple(r.shape[:-1]), batch)
    lead = out[: len(out) - len(batch)]
    tail = out[len(out) - len(batch) :]
    if tail != batch:
        tril = tril.expand(*tail, dim, dim)
    n_lead = math.prod(lead)
    cols = r.expand(*out, dim).reshape(n_lead, *tail, dim).movedim(0, -1)  # (*tail, d, S)
    z = torch.linalg.solve_triangular(tril, cols, upper=False)
    return z.movedim(-1, 0).reshape(*out, dim)


@HEADS.register("full")
@dataclass(frozen=True, eq=False)
class FullGauss(PolylineDistribution):
    """A dense Gaussian.

    Attributes:
        mean: (..., 2N) m, flattened (x1, y1, …, xN, yN).
        scale_tril: (..., 2N, 2N) m, lower-triangular Cholesky factor S of Σ = S Sᵀ,
            positive diagonal.
        validate: check the arguments at construction.
    """

    name: ClassVar[str] = "full"
    default_floor: ClassVar[float] = SCALE_FLOOR
    mean: torch.Tensor
    scale_tril: torch.Tensor
    validate: bool = True

    def __post_init__(self) -> None:
        if not self.validate:
            return
        dim = check_mean(self.name, self.mean)
        expected = (*self.mean.shape[:-1], dim, dim)
        hint = "(..., 2N, 2N)"
        check_param(self.name, "scale_tril", self.scale_tril, self.mean, expected, hint, min_ndim=2)
        check_cholesky_values(self.name, self.mean, self.scale_tril)
        if bool((self.scale_tril.triu(1) != 0).any()):
            raise ConfigError(f"{self.name}: scale_tril must be lower triangular")

    @classmethod
    def from_covariance(cls, mean: torch.Tensor, covariance: torch.Tensor) -> Self:
        """From a dense SPD covariance (..., 2N, 2N) m²; not positive definite -> ConfigError."""
        check_tensor(cls.name, "covariance", covariance, min_ndim=2)
        check_finite(cls.name, "covariance", covariance)
        chol, info = torch.linalg.cholesky_ex(covariance)
        if bool((info != 0).any()):
            raise ConfigError(
                f"{cls.name}: covariance is not positive definite "
                f"({int((info != 0).sum())} of {info.numel()} matrices)"
            )
        return cls(mean=mean, scale_tril=chol)

    @classmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """2N + 2N(2N + 1)/2: mean then the lower triangle of S."""
        check_rank(cls.name, rank, check_dim(cls.name, dim))
        return dim + dim * (dim + 1) // 2

    @classmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """params (..., 2N(2N+1)/2) = the lower triangle of S in `torch.tril_indices` order.

        Diagonal entries of S are softplus(raw) + floor (default 1e-3 m); the others are raw (m).
        """
        dim = mean.shape[-1]
        rows, cols = torch.tril_indices(dim, dim, device=params.device)
        entries = torch.where(rows == cols, positive(params, floor), params)
        tril = params.new_zeros(*params.shape[:-1], dim, dim)
        tril[..., rows, cols] = entries
        return cls(mean=mean, scale_tril=tril)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Gaussian log density in nats, shape broadcast(x.shape[:-1], batch)."""
        return self._gaussian_log_prob(x)

    def log_det(self) -> torch.Tensor:
        """2 Σ log diag S, (...)."""
        return 2.0 * self.scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)

    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        """‖S⁻¹ r‖² by one batched triangular solve."""
        return solve_lower(self.scale_tril, r).square().sum(-1)

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """μ + S ε, (n, ..., 2N) m."""
        self._check_sample_args(n, generator)
        shape = (*self.batch_shape, self.dim, n)
        eps = torch.randn(shape, generator=generator, dtype=self.dtype, device=self.device)
        return self.mean + (self.scale_tril @ eps).movedim(-1, 0)

    def marginals(self) -> torch.Tensor:
        """The 2×2 diagonal blocks of S Sᵀ, (..., N, 2, 2) m²."""
        rows = self.scale_tril.reshape(*self.batch_shape, self.num_points, 2, self.dim)
        return rows @ rows.mT

    def covariance(self) -> torch.Tensor:
        """S Sᵀ, (..., 2N, 2N) m²."""
        return self.scale_tril @ self.scale_tril.mT
