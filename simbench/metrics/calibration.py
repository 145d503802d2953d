"""Calibration of predicted polyline distributions against targets and, in simbench, truth.

Units: NLL and KL in nats (per element, or per coordinate = per element / 2N); energy score in
metres; coverage as a fraction in [0, 1]. Elements are the leading dims ``...`` of a
`PolylineDistribution` (one polyline of 2N flattened coordinates each); an optional boolean
``mask`` (...) selects the valid ones (e.g. matched predictions).

- NLL: −log p(target) under the predicted distribution.
- Mahalanobis coverage: the fraction of elements with (target − μ)ᵀΣ⁻¹(target − μ) <= the
  χ²(2N) quantile at each level (50 / 90 / 99 %). Exact for Gaussian heads; for
  ``iid-laplace`` Σ is the moment-matched covariance, so it is only an approximation.
- Energy score from samples: ES = E‖X − y‖ − ½ E‖X − X′‖ (a proper scoring rule; lower is
  better), with the unbiased all-pairs estimate of the second term.
- Mahalanobis KS: the Kolmogorov–Smirnov statistic of the targets' squared Mahalanobis
  distances against χ²(2N) (0 for a calibrated Gaussian; it sees the whole distribution of
  the residuals, not three quantiles).
- KL(N_true ‖ N_pred) when a true Gaussian is known (Σ_true dense or its Cholesky factor), and
  the NLL of a target under that Gaussian. In simbench the corruptor's N(obs, Σ_true) is the
  law of the *observation* given the GT, not the posterior of the GT: its NLL is a reference
  row, not a floor (a mapper that knows road shapes can beat it), and a KL against it
  rewards a covariance that absorbs mean errors, so it is no score for a mapper
  (`simbench.models.mapper.evaluate`).

Pure functions return per-element tensors; the accumulator classes (``update`` / ``compute``
/ ``reset``) aggregate over a dataset and return plain floats.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence

import torch
from scipy.stats import chi2

from simbench.errors import ConfigError, SimbenchError
from simbench.uncertainty import FullGauss, PolylineDistribution
from simbench.uncertainty.validation import broadcast_shape

DEFAULT_LEVELS: tuple[float, ...] = (0.5, 0.9, 0.99)


class EmptyMetricError(SimbenchError):
    """``compute()`` was called before any element was accumulated."""


# ---------------------------------------------------------------------------- pure functions
def nll(dist: PolylineDistribution, target: torch.Tensor) -> torch.Tensor:
    """−log p(target), nats per element; target (..., 2N) m, returns the broadcast shape."""
    return -dist.log_prob(target)


def nll_per_coordinate(dist: PolylineDistribution, target: torch.Tensor) -> torch.Tensor:
    """−log p(target) / 2N, nats per coordinate, per element."""
    return nll(dist, target) / dist.dim


def chi2_quantiles(dim: int, levels: Sequence[float] = DEFAULT_LEVELS) -> list[float]:
    """Quantiles of χ²(dim) at `levels` (each in (0, 1))."""
    levels = _check_levels(levels)
    return [float(chi2.ppf(level, df=dim)) for level in levels]


def mahalanobis_coverage(
    dist: PolylineDistribution,
    target: torch.Tensor,
    levels: Sequence[float] = DEFAULT_LEVELS,
    mask: torch.Tensor | None = None,
) -> dict[float, torch.Tensor]:
    """Fraction of elements whose squared Mahalanobis distance is <= the χ²(2N) quantile.

    Returns {level: 0-dim tensor in [0, 1]}, over the elements selected by `mask`.
    """
    d2 = dist.mahalanobis_sq(target).detach()
    d2 = _select(d2, mask, "mahalanobis_coverage")
    if d2.numel() == 0:
        raise EmptyMetricError("mahalanobis_coverage: no elements selected")
    quantiles = chi2_quantiles(dist.dim, levels)
    return {
        level: (d2 <= q).to(d2.dtype).mean() for level, q in zip(levels, quantiles, strict=True)
    }


def energy_score(samples: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """ES = E‖X − y‖ − ½ E‖X − X′‖ per element, in metres.

    Args:
        samples: (n, ..., 2N) m, n >= 2 draws from the predicted distribution.
        target: (..., 2N) m, broadcast against ``samples.shape[1:]``.

    Returns:
        (...) the all-pairs (unbiased) estimate; memory O(n²) per element.
    """
    if not isinstance(samples, torch.Tensor) or samples.ndim < 2 or samples.shape[0] < 2:
        shape = tuple(samples.shape) if isinstance(samples, torch.Tensor) else samples
        raise ConfigError(f"energy_score: samples must be (n >= 2, ..., 2N), got {shape}")
    if not isinstance(target, torch.Tensor) or target.shape[-1] != samples.shape[-1]:
        shape = tuple(target.shape) if isinstance(target, torch.Tensor) else target
        raise ConfigError(
            f"energy_score: target must be (..., {samples.shape[-1]}) like samples, got {shape}"
        )
    n = samples.shape[0]
    to_target = torch.linalg.vector_norm(samples - target, dim=-1).mean(0)
    x = samples.movedim(0, -2)  # (..., n, 2N)
    pairs = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")  # (..., n, n)
    spread = pairs.sum((-2, -1)) / (n * (n - 1))
    return to_target - 0.5 * spread


def true_distribution(
    mean: torch.Tensor,
    cov: torch.Tensor | None = None,
    scale_tril: torch.Tensor | None = None,
) -> FullGauss:
    """N(mean, Σ_true) from exactly one of `cov` (..., 2N, 2N) m² or its Cholesky factor."""
    if (cov is None) == (scale_tril is None):
        raise ConfigError("give exactly one of true_cov (dense) and true_scale_tril (Cholesky)")
    if cov is not None:
        return FullGauss.from_covariance(mean, cov)
    return FullGauss(mean=mean, scale_tril=scale_tril)


def gaussian_kl(
    dist: PolylineDistribution,
    true_mean: torch.Tensor,
    true_cov: torch.Tensor | None = None,
    true_scale_tril: torch.Tensor | None = None,
) -> torch.Tensor:
    """KL(N(μ_t, Σ_t) ‖ dist) in nats per element, (...).

    KL = ½ [tr(Σ_p⁻¹Σ_t) + δᵀΣ_p⁻¹δ − 2N + log|Σ_p| − log|Σ_t|], δ = μ_p − μ_t. The trace is
    Σ_j s_jᵀ Σ_p⁻¹ s_j over the columns s_j of chol(Σ_t), so a structured prediction (e.g.
    ``lrpd``) is never densified: all 2N + 1 quadratic forms share one factorisation.
    """
    truth = true_distribution(true_mean, true_cov, true_scale_tril)
    if truth.dim != dist.dim:
        raise ConfigError(f"gaussian_kl: true dim {truth.dim} != predicted dim {dist.dim}")
    cols = truth.scale_tril.mT.movedim(-2, 0)  # (2N, ..., 2N): column j of S_t in row j
    delta = (dist.mean - truth.mean).unsqueeze(0)  # (1, ..., 2N)
    shape = broadcast_shape(tuple(cols.shape[1:]), tuple(delta.shape[1:]))
    residuals = torch.cat([cols.expand(truth.dim, *shape), delta.expand(1, *shape)], 0)
    log_det_p, quad = dist.log_det_and_inv_quad(residuals)
    trace, mahal = quad[:-1].sum(0), quad[-1]
    return 0.5 * (trace + mahal - dist.dim + log_det_p - truth.log_det())


def oracle_nll(
    target: torch.Tensor,
    true_mean: torch.Tensor,
    true_cov: torch.Tensor | None = None,
    true_scale_tril: torch.Tensor | None = None,
) -> torch.Tensor:
    """−log N(target; μ_t, Σ_t), nats per element: the NLL of the true distribution."""
    return -true_distribution(true_mean, true_cov, true_scale_tril).log_prob(target)


# ---------------------------------------------------------------------------- accumulators
class Metric(ABC):
    """A torchmetrics-style accumulator: ``update(...)`` per batch, ``compute()`` -> dict."""

    def __init__(self) -> None:
        self.reset()

    @abstractmethod
    def reset(self) -> None:
        """Forget everything accumulated."""

    @abstractmethod
    def compute(self) -> dict[str, float]:
        """Aggregate over all updates so far; raises `EmptyMetricError` when empty."""

    def _require(self, count: int) -> None:
        if count == 0:
            raise EmptyMetricError(
                f"{type(self).__name__}.compute() called before any update with an element"
            )


class _MeanMetric(Metric):
    """An accumulator of the sum of per-element values, reported as their mean."""

    def reset(self) -> None:
        self.total = 0.0
        self.elements = 0

    def _add(self, values: torch.Tensor) -> None:
        """Accumulate the selected per-element values (k,); summed in float64."""
        self.total += float(values.double().sum())
        self.elements += values.numel()

    def _mean(self) -> float:
        """Mean over all accumulated elements; raises `EmptyMetricError` when there are none."""
        self._require(self.elements)
        return self.total / self.elements


class _PerCoordMetric(_MeanMetric):
    """A `_MeanMetric` that also counts coordinates (2N per element) for a per-coordinate mean."""

    def reset(self) -> None:
        super().reset()
        self.coords = 0

    def _add_coords(self, values: torch.Tensor, dim: int) -> None:
        """Accumulate per-element values (k,) of elements with `dim` = 2N coordinates each."""
        self._add(values)
        self.coords += values.numel() * dim

    def _per_coord(self) -> float:
        self._require(self.elements)
        return self.total / self.coords


class NLL(_PerCoordMetric):
    """Mean NLL over elements: {"nll": nats per element, "nll_per_coord": nats per coordinate}."""

    def update(
        self,
        dist: PolylineDistribution,
        target: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        values = _select(nll(dist, target).detach(), mask, "NLL.update")
        self._add_coords(values, dist.dim)

    def compute(self) -> dict[str, float]:
        return {"nll": self._mean(), "nll_per_coord": self._per_coord()}


class Coverage(Metric):
    """Mahalanobis coverage: {"coverage@50": fraction, "coverage@90": ..., "coverage@99": ...}."""

    def __init__(self, levels: Sequence[float] = DEFAULT_LEVELS) -> None:
        self.levels = _check_levels(levels)
        super().__init__()

    def reset(self) -> None:
        self.hits = [0] * len(self.levels)
        self.elements = 0

    def update(
        self,
        dist: PolylineDistribution,
        target: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        d2 = _select(dist.mahalanobis_sq(target).detach(), mask, "Coverage.update")
        for i, q in enumerate(chi2_quantiles(dist.dim, self.levels)):
            self.hits[i] += int((d2 <= q).sum())
        self.elements += d2.numel()

    def compute(self) -> dict[str, float]:
        self._require(self.elements)
        return {
            f"coverage@{100 * level:g}": hits / self.elements
            for level, hits in zip(self.levels, self.hits, strict=True)
        }


class EnergyScore(_MeanMetric):
    """Mean energy score over elements: {"energy_score": m}."""

    def update(
        self, samples: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
    ) -> None:
        self._add(_select(energy_score(samples, target).detach(), mask, "EnergyScore.update"))

    def compute(self) -> dict[str, float]:
        return {"energy_score": self._mean()}


class MahalanobisKS(Metric):
    """KS statistic of squared Mahalanobis distances against χ²(2N): {"ks": in [0, 1]}."""

    def reset(self) -> None:
        self.values: list[torch.Tensor] = []
        self.dim = 0

    def update(
        self,
        dist: PolylineDistribution,
        target: torch.Tensor,
        mask: torch.Tensor | None = None,
    ) -> None:
        d2 = _select(dist.mahalanobis_sq(target).detach(), mask, "MahalanobisKS.update")
        if self.dim and dist.dim != self.dim:
            raise ConfigError(f"MahalanobisKS: dimension {dist.dim} after {self.dim}")
        self.dim = dist.dim
        self.values.append(d2.double().cpu())

    def compute(self) -> dict[str, float]:
        values = torch.cat(self.values) if self.values else torch.zeros(0)
        self._require(values.numel())
        return {"ks": mahalanobis_ks(values, self.dim)}


def mahalanobis_ks(d2: torch.Tensor, dim: int) -> float:
    """sup |F̂(t) − F_χ²(dim)(t)| over the values d2 (k,)."""
    from scipy.stats import kstest

    return float(kstest(d2.double().numpy(), chi2(df=dim).cdf).statistic)


class GaussianKL(_MeanMetric):
    """Mean KL(N_true ‖ N_pred) over elements: {"kl": nats per element}."""

    def update(
        self,
        dist: PolylineDistribution,
        true_mean: torch.Tensor,
        true_cov: torch.Tensor | None = None,
        true_scale_tril: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> None:
        kl = gaussian_kl(dist, true_mean, true_cov, true_scale_tril).detach()
        self._add(_select(kl, mask, "GaussianKL.update"))

    def compute(self) -> dict[str, float]:
        return {"kl": self._mean()}


class OracleNLL(_PerCoordMetric):
    """Mean oracle NLL: {"oracle_nll": nats per element, "oracle_nll_per_coord": per coord}."""

    def update(
        self,
        target: torch.Tensor,
        true_mean: torch.Tensor,
        true_cov: torch.Tensor | None = None,
        true_scale_tril: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> None:
        values = oracle_nll(target, true_mean, true_cov, true_scale_tril).detach()
        values = _select(values, mask, "OracleNLL.update")
        self._add_coords(values, target.shape[-1])

    def compute(self) -> dict[str, float]:
        return {"oracle_nll": self._mean(), "oracle_nll_per_coord": self._per_coord()}


# ---------------------------------------------------------------------------- helpers
def _check_levels(levels: Sequence[float]) -> tuple[float, ...]:
    out = tuple(float(level) for level in levels)
    if not out or any(not (0.0 < level < 1.0) or math.isnan(level) for level in out):
        raise ConfigError(f"levels must be non-empty and each in (0, 1), got {list(levels)}")
    return out


def _select(values: torch.Tensor, mask: torch.Tensor | None, where: str) -> torch.Tensor:
    """The entries of per-element `values` (...) where the boolean `mask` (...) is true."""
    if mask is None:
        return values.reshape(-1)
    if not isinstance(mask, torch.Tensor) or mask.dtype != torch.bool:
        raise ConfigError(f"{where}: mask must be a bool tensor")
    if tuple(mask.shape) != tuple(values.shape):
        raise ConfigError(
            f"{where}: mask has shape {tuple(mask.shape)}, expected the per-element shape "
            f"{tuple(values.shape)}"
        )
    return values[mask]
