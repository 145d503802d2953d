"""``lrpd``: low-rank plus diagonal Gaussian, Σ = diag(D) + κ·L·Lᵀ (the paper's head).

L ∈ R^{2N×R} (R ≪ 2N) captures the along-line correlation (e.g. a rigid shift or a bend of the
whole polyline), D the per-coordinate noise, and κ >= 0 the curriculum weight of the low-rank
part (κ = 0 during warm-up gives exactly the ``iid-gauss`` head). Densities use the Woodbury
identity and the matrix determinant lemma (`simbench.uncertainty.woodbury`), O(N·R² + R³) per
element; the 2N × 2N matrix is only formed by ``covariance()``. Gradients of ``log_prob``,
``inv_quad`` and ``log_det`` are analytic and first-order only (a double backward raises).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Self

import torch

from simbench.uncertainty.base import KappaLike, PolylineDistribution
from simbench.uncertainty.heads import HEADS
from simbench.uncertainty.transforms import VAR_FLOOR, positive, safe_sqrt
from simbench.uncertainty.validation import (
    as_kappa,
    check_broadcast,
    check_dim,
    check_finite,
    check_mean,
    check_positive,
    check_rank,
    check_same_kind,
    check_shape,
    check_tensor,
)
from simbench.uncertainty.woodbury import lrpd_log_det_and_inv_quad


@HEADS.register("lrpd")
@dataclass(frozen=True, eq=False)
class LRPDGauss(PolylineDistribution):
    """Low-rank plus diagonal Gaussian.

    Attributes:
        mean: (..., 2N) m, flattened (x1, y1, …, xN, yN).
        diag: (..., 2N) m², the diagonal D > 0.
        factor: (..., 2N, R) m, the low-rank factor L, 1 <= R <= 2N; row 2i belongs to x_i and
            row 2i + 1 to y_i.
        kappa: κ >= 0, a float or a tensor broadcastable to the batch shape ``...``; stored as
            a tensor of the parameters' dtype.
        validate: check the arguments at construction.
    """

    name: ClassVar[str] = "lrpd"
    default_floor: ClassVar[float] = VAR_FLOOR
    floor_unit: ClassVar[str] = "variance"
    mean: torch.Tensor
    diag: torch.Tensor
    factor: torch.Tensor
    kappa: torch.Tensor | float = 1.0
    validate: bool = True

    def __post_init__(self) -> None:
        if not self.validate:
            if not isinstance(self.kappa, torch.Tensor):
                kappa = torch.tensor(float(self.kappa), dtype=self.dtype, device=self.device)
                object.__setattr__(self, "kappa", kappa)
            return
        dim = check_mean(self.name, self.mean)
        check_tensor(self.name, "diag", self.diag)
        check_tensor(self.name, "factor", self.factor, min_ndim=2)
        check_same_kind(self.name, "mean", self.mean, diag=self.diag, factor=self.factor)
        check_shape(self.name, "diag", self.diag, tuple(self.mean.shape), "mean.shape")
        rank = int(self.factor.shape[-1])
        check_rank(self.name, rank, dim, low=1)
        check_shape(self.name, "factor", self.factor, (*self.mean.shape, rank), "(..., 2N, R)")
        check_finite(self.name, "mean", self.mean)
        check_positive(self.name, "diag", self.diag)
        check_finite(self.name, "factor", self.factor)
        kappa = as_kappa(self.name, self.kappa, self.mean)
        check_broadcast(self.name, "kappa", kappa, self.batch_shape)
        object.__setattr__(self, "kappa", kappa)

    @property
    def rank(self) -> int:
        """R, the number of columns of L."""
        return int(self.factor.shape[-1])

    @property
    def kappa_t(self) -> torch.Tensor:
        """κ as a tensor (always the case after construction)."""
        assert isinstance(self.kappa, torch.Tensor)
        return self.kappa

    def _kappa_for(self, extra: int) -> torch.Tensor:
        """κ with `extra` trailing singleton dims, to broadcast against per-element tensors."""
        k = self.kappa_t
        return k.reshape(*k.shape, *([1] * extra))

    @classmethod
    def num_params(cls, dim: int, rank: int = 0) -> int:
        """4N + 2N·R: mean (2N), raw diagonal (2N), then L row-major (2N × R)."""
        dim = check_dim(cls.name, dim)
        check_rank(cls.name, rank, dim, low=1)
        return 2 * dim + dim * rank

    @classmethod
    def _from_params(
        cls, mean: torch.Tensor, params: torch.Tensor, rank: int, kappa: KappaLike, floor: float
    ) -> Self:
        """params (..., 2N + 2N·R) = [s (2N), L (2N·R, row-major)].

        D = softplus(s) + floor (default 1e-6 m²); L is used as is (m).
        """
        dim = mean.shape[-1]
        factor = params[..., dim:].reshape(*params.shape[:-1], dim, rank)
        diag = positive(params[..., :dim], floor)
        return cls(mean=mean, diag=diag, factor=factor, kappa=kappa)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Gaussian log density in nats via Woodbury, shape broadcast(x.shape[:-1], batch)."""
        return self._gaussian_log_prob(x)

    def log_det_and_inv_quad(self, r: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log|Σ| (...), rᵀΣ⁻¹r) from one capacitance factorisation."""
        return lrpd_log_det_and_inv_quad(r, self.diag, self.factor, self.kappa_t)

    def log_det(self) -> torch.Tensor:
        """Σ log D + log|I + κ Lᵀ D⁻¹ L|, (...)."""
        return self.log_det_and_inv_quad(self.mean.new_zeros(self.dim))[0]

    def inv_quad(self, r: torch.Tensor) -> torch.Tensor:
        """rᵀ(D + κLLᵀ)⁻¹r via Woodbury."""
        return self.log_det_and_inv_quad(r)[1]

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """μ + √D·ε₁ + √κ·L·ε₂ with ε₁ (n, ..., 2N), ε₂ (n, ..., R); returns (n, ..., 2N) m."""
        eps_d = self._normal(n, generator, self.dim)
        eps_l = torch.randn(
            (*self.batch_shape, self.rank, n),
            generator=generator,
            dtype=self.dtype,
            device=self.device,
        )
        low_rank = (self.factor @ eps_l).movedim(-1, 0)  # (n, ..., 2N)
        return self.mean + self.diag.sqrt() * eps_d + safe_sqrt(self._kappa_for(1)) * low_rank

    def marginals(self) -> torch.Tensor:
        """diag(D_x, D_y) + κ L_i L_iᵀ per point (L_i the rows of point i), (..., N, 2, 2) m²."""
        rows = self.factor.reshape(*self.batch_shape, self.num_points, 2, self.rank)
        diag = self.diag.reshape(*self.batch_shape, self.num_points, 2)
        return torch.diag_embed(diag) + self._kappa_for(3) * (rows @ rows.mT)

    def covariance(self) -> torch.Tensor:
        """diag(D) + κ L Lᵀ, (..., 2N, 2N) m²."""
        return torch.diag_embed(self.diag) + self._kappa_for(2) * (self.factor @ self.factor.mT)

    def features(self, rank: int | None = None) -> torch.Tensor:
        """(..., N, 4 + 2R): [μx, μy, D_x, D_y, √κ·l_x (R), √κ·l_y (R)] per point.

        σ² are the diagonal D (not the marginal variances D + κ‖l‖²); the factor rows are
        scaled by √κ so that the features describe the distribution actually used (zero rows
        during a κ = 0 warm-up). `rank` >= R zero-pads the rows.
        """
        rank = self._feature_rank(rank)
        rows = safe_sqrt(self._kappa_for(2)) * self.factor
        return self._assemble_features(self.diag, rows.expand_as(self.factor), rank)
