"""``det``: deterministic point regression (MapTR), no covariance.

``log_prob`` is the *negative L1 loss* −Σ|x − μ| (m), not a normalised density: it equals the
log density of a unit-scale Laplace plus the constant 2N·log 2, so minimising −log_prob is
exactly MapTR's L1 point regression and every head can be trained with the same −log_prob
loss. The features carry zero variances and zero factors, ``marginals()`` and
``covariance()`` are zeros and ``sample`` returns copies of the mean (a point mass). Gaussian
quantities (``log_det``, ``inv_quad``, ``mahalanobis_sq``) are undefined and raise
`UnsupportedByHeadError`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Self

import torch

from simbench.uncertainty.base import KappaLike, PolylineDistribution, UnsupportedByHeadError
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.validation import check_dim, check_finite, check_mean, check_rank


@HEADS.register("det")
@dataclass(frozen=True, eq=False)
class Deterministic(PolylineDistribution):
    """A point prediction.

    Attributes:
        mean: (..., 2N) m, flattened (x1, y1, …, xN, yN), ego frame.
        validate: check the arguments (shapes, dtypes, finiteness) at construction.
    """

    name: ClassVar[str] = "det"
    mean: torch.Tensor
    validate: bool = True

    def __post_init__(self) -> None:
        if self.validate:
            check_mean(self.name, self.mean)
            check_finite(self.name, "mean", self.mean)

    @classmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """2N: the mean only."""
        check_rank(cls.name, rank, check_dim(cls.name, dim))
        return dim

    @classmethod
    def _check_raw(cls, raw: torch.Tensor) -> None:
        """No check here: raw is the mean, whose finiteness the constructor checks."""

    @classmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """params is empty: raw (..., 2N) is the mean (m); `rank`, `kappa`, `floor` are unused."""
        return cls(mean=mean)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """−‖x − μ‖₁ (m), shape broadcast(x.shape[:-1], batch); the negative L1 loss."""
        return -self.residual(x).abs().sum(-1)

    def _undefined(self, what: str) -> UnsupportedByHeadError:
        return UnsupportedByHeadError(
            f"det: {what} is undefined for the deterministic head (it has no covariance); "
            "use iid-laplace, iid-gauss, blockdiag, lrpd or full"
        )

    def log_det(self) -> torch.Tensor:
        raise self._undefined("log_det")

    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        raise self._undefined("inv_quad / mahalanobis_sq")

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """(n, ..., 2N) copies of the mean (a point mass); the generator is not consumed."""
        self._check_sample_args(n, generator)
        return self.mean.expand(n, *self.mean.shape).clone()

    def marginals(self) -> torch.Tensor:
        """Zeros, (..., N, 2, 2)."""
        return self.mean.new_zeros(*self.batch_shape, self.num_points, 2, 2)

    def covariance(self) -> torch.Tensor:
        """Zeros, (..., 2N, 2N)."""
        return self.mean.new_zeros(*self.batch_shape, self.dim, self.dim)
