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
from simbench.uncertainty.base import PolylineDistribution
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.transforms import SCALE_FLOOR, positive
from simbench.uncertainty.validation import (
    check_dim,
    check_finite,
    check_positive,
    check_rank,
    check_same_kind,
    check_shape,
    check_tensor,
)


def solve_lower(tril: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """S⁻¹ r for lower-triangular S (*batch, d, d) and r (..., d) broadcast against the batch.

    Extra leading dims of r become right-hand sides of one batched solve (S is not copied).
    Returns (broadcast(r.shape[:-1], batch), d).
    """
    batch = tuple(tril.shape[:-2])
    dim = tril.shape[-1]
    out = tuple(torch.broadcast_shapes(tuple(r.shape[:-1]), batch))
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
    mean: torch.Tensor
    scale_tril: torch.Tensor
    validate: bool = True

    def __post_init__(self) -> None:
        if not self.validate:
            return
        check_tensor(self.name, "mean", self.mean)
        dim = check_dim(self.name, int(self.mean.shape[-1]))
        check_tensor(self.name, "scale_tril", self.scale_tril, min_ndim=2)
        check_same_kind(self.name, "mean", self.mean, scale_tril=self.scale_tril)
        expected = (*self.mean.shape[:-1], dim, dim)
        check_shape(self.name, "scale_tril", self.scale_tril, expected, "(..., 2N, 2N)")
        check_finite(self.name, "mean", self.mean)
        check_finite(self.name, "scale_tril", self.scale_tril)
        check_positive(self.name, "scale_tril diagonal", self.scale_tril.diagonal(dim1=-2, dim2=-1))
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
    def from_raw(
        cls,
        raw: torch.Tensor,
        dim: int,
        *,
        rank: int = 0,
        kappa: float | torch.Tensor = 1.0,
        floor: float | None = None,
    ) -> Self:
        """raw (..., 2N + 2N(2N+1)/2) = [μ, lower triangle of S in `torch.tril_indices` order].

        Diagonal entries of S are softplus(raw) + floor (default 1e-3 m); the others are raw (m).
        """
        raw = cls._split_raw(raw, dim, rank)
        check_finite(cls.name, "raw", raw)
        floor = SCALE_FLOOR if floor is None else floor
        rows, cols = torch.tril_indices(dim, dim, device=raw.device)
        entries = raw[..., dim:]
        entries = torch.where(rows == cols, positive(entries, floor), entries)
        tril = raw.new_zeros(*raw.shape[:-1], dim, dim)
        tril[..., rows, cols] = entries
        return cls(mean=raw[..., :dim], scale_tril=tril)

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
