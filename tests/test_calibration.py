"""Tests of simbench.metrics.calibration.

Statistical checks use seeded generators; each tolerance is a fixed number of standard errors
derived from the sample size (stated next to it), not tuned.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from simbench.errors import ConfigError
from simbench.metrics.calibration import (
    NLL,
    Coverage,
    EmptyMetricError,
    EnergyScore,
    GaussianKL,
    OracleNLL,
    chi2_quantiles,
    energy_score,
    gaussian_kl,
    mahalanobis_coverage,
    nll,
    nll_per_coordinate,
    oracle_nll,
)
from simbench.uncertainty import (
    HEADS,
    FullGauss,
    IIDGauss,
    LRPDGauss,
    PolylineDistribution,
    UnsupportedByHeadError,
)

GAUSSIAN_HEADS = ["iid-gauss", "blockdiag", "lrpd", "full"]
F64 = torch.float64


def make(name: str, batch: tuple[int, ...], dim: int, rank: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    head = HEADS.get(name)
    raw = 0.5 * torch.randn(*batch, head.num_params(dim, rank), generator=g, dtype=F64)
    return head.from_raw(raw, dim, rank=rank, kappa=0.8)


def correlated_truth(batch: int, dim: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A true mean (batch, dim) and a strongly correlated SPD covariance (batch, dim, dim)."""
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(batch, dim, generator=g, dtype=F64)
    a = torch.randn(batch, dim, 3, generator=g, dtype=F64)
    cov = a @ a.mT + 0.05 * torch.eye(dim, dtype=F64)
    return mean, cov


# ---------------------------------------------------------------------------- coverage
def test_chi2_quantiles() -> None:
    q = chi2_quantiles(2, (0.5, 0.9, 0.99))  # χ²(2) is exponential with mean 2
    assert q == pytest.approx([-2 * math.log(1 - p) for p in (0.5, 0.9, 0.99)], rel=1e-9)


@pytest.mark.parametrize("name", GAUSSIAN_HEADS)
def test_coverage_of_true_samples_is_nominal(name: str) -> None:
    m = 4000
    dist = make(name, (m,), 10, 3, seed=1)
    target = dist.sample(1, torch.Generator().manual_seed(2))[0]
    cov = mahalanobis_coverage(dist, target)
    metric = Coverage()
    metric.update(dist, target, mask=torch.arange(m) < m // 2)  # two updates = one pass
    metric.update(dist, target, mask=torch.arange(m) >= m // 2)
    summary = metric.compute()
    for level in (0.5, 0.9, 0.99):
        # hits ~ Binomial(m, level): allow 4 standard errors
        tol = 4.0 * math.sqrt(level * (1 - level) / m)
        assert abs(cov[level].item() - level) < tol
        assert summary[f"coverage@{100 * level:g}"] == pytest.approx(cov[level].item())


def test_coverage_detects_overconfidence() -> None:
    dist = make("lrpd", (2000,), 10, 3, seed=3)
    target = dist.sample(1, torch.Generator().manual_seed(4))[0]
    tight = LRPDGauss(dist.mean, dist.diag / 4, dist.factor / 2, dist.kappa)  # Σ / 4
    cov = mahalanobis_coverage(tight, target)
    assert cov[0.5].item() < 0.2 and cov[0.9].item() < 0.6


def test_coverage_rejects_det_and_bad_levels() -> None:
    det = make("det", (3,), 6, 0)
    with pytest.raises(UnsupportedByHeadError):
        mahalanobis_coverage(det, det.mean)
    with pytest.raises(ConfigError, match=r"levels must be non-empty and each in \(0, 1\)"):
        Coverage(levels=(0.5, 1.0))


# ---------------------------------------------------------------------------- KL
@pytest.mark.parametrize("name", GAUSSIAN_HEADS)
def test_kl_of_a_distribution_with_itself_is_zero(name: str) -> None:
    dist = make(name, (5,), 8, 2, seed=5)
    kl = gaussian_kl(dist, dist.mean, true_cov=dist.covariance())
    torch.testing.assert_close(kl, torch.zeros(5, dtype=F64), rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", [*GAUSSIAN_HEADS, "iid-laplace"])
@pytest.mark.parametrize("form", ["dense", "cholesky"])
def test_kl_matches_torch(name: str, form: str) -> None:
    dist = make(name, (6,), 8, 2, seed=6)
    mean_t, cov_t = correlated_truth(6, 8, seed=7)
    if form == "dense":
        kl = gaussian_kl(dist, mean_t, true_cov=cov_t)
    else:
        kl = gaussian_kl(dist, mean_t, true_scale_tril=torch.linalg.cholesky(cov_t))
    # iid-laplace: the moment-matched Gaussian diag(2b²)
    pred = MultivariateNormal(dist.mean, covariance_matrix=dist.covariance())
    ref = kl_divergence(MultivariateNormal(mean_t, covariance_matrix=cov_t), pred)
    torch.testing.assert_close(kl, ref, rtol=1e-6, atol=1e-9)
    metric = GaussianKL()
    metric.update(dist, mean_t, true_cov=cov_t)
    assert metric.compute()["kl"] == pytest.approx(ref.mean().item(), rel=1e-6)


def test_kl_input_errors() -> None:
    dist = make("lrpd", (2,), 6, 2)
    mean_t, cov_t = correlated_truth(2, 6, seed=0)
    with pytest.raises(ConfigError, match="exactly one of true_cov"):
        gaussian_kl(dist, mean_t)
    with pytest.raises(ConfigError, match="exactly one of true_cov"):
        gaussian_kl(dist, mean_t, cov_t, torch.linalg.cholesky(cov_t))
    with pytest.raises(ConfigError, match="covariance is not positive definite"):
        gaussian_kl(dist, mean_t, true_cov=-cov_t)
    with pytest.raises(ConfigError, match="true dim 4 != predicted dim 6"):
        gaussian_kl(dist, mean_t[:, :4], true_cov=cov_t[:, :4, :4])


# ---------------------------------------------------------------------------- NLL / oracle
def test_nll_metric_matches_log_prob() -> None:
    dist = make("blockdiag", (4, 3), 10, 0)
    target = dist.mean + torch.randn(
        4, 3, 10, generator=torch.Generator().manual_seed(0), dtype=F64
    )
    values = -dist.log_prob(target)
    torch.testing.assert_close(nll(dist, target), values)
    torch.testing.assert_close(nll_per_coordinate(dist, target), values / 10)
    metric = NLL()
    mask = torch.ones(4, 3, dtype=torch.bool)
    mask[0] = False
    metric.update(dist, target, mask=mask)
    out = metric.compute()
    assert out["nll"] == pytest.approx(values[1:].mean().item())
    assert out["nll_per_coord"] == pytest.approx(values[1:].mean().item() / 10)
    metric.reset()
    with pytest.raises(EmptyMetricError, match=r"NLL.compute\(\) called before any update"):
        metric.compute()
    with pytest.raises(ConfigError, match=r"mask has shape \(3,\)"):
        metric.update(dist, target, mask=torch.ones(3, dtype=torch.bool))


def test_oracle_nll_is_the_true_log_density() -> None:
    mean_t, cov_t = correlated_truth(5, 8, seed=8)
    target = torch.randn(5, 8, generator=torch.Generator().manual_seed(1), dtype=F64)
    ref = -MultivariateNormal(mean_t, covariance_matrix=cov_t).log_prob(target)
    torch.testing.assert_close(oracle_nll(target, mean_t, true_cov=cov_t), ref)
    chol = torch.linalg.cholesky(cov_t)
    torch.testing.assert_close(oracle_nll(target, mean_t, true_scale_tril=chol), ref)
    metric = OracleNLL()
    metric.update(target, mean_t, true_cov=cov_t)
    assert metric.compute()["oracle_nll_per_coord"] == pytest.approx(ref.mean().item() / 8)


def test_oracle_nll_is_below_misspecified_nll_on_average() -> None:
    """Gibbs: E[NLL_q] − E[NLL_true] = KL(true ‖ q) >= 0; here q ignores the correlations."""
    m, dim = 3000, 10
    mean_t, cov_t = correlated_truth(m, dim, seed=9)
    truth = FullGauss.from_covariance(mean_t, cov_t)
    target = truth.sample(1, torch.Generator().manual_seed(10))[0]
    iid = IIDGauss(mean_t, torch.diagonal(cov_t, dim1=-2, dim2=-1))  # right marginals only
    oracle = OracleNLL()
    oracle.update(target, mean_t, true_cov=cov_t)
    model = NLL()
    model.update(iid, target)
    gap = nll(iid, target) - oracle_nll(target, mean_t, true_cov=cov_t)
    assert model.compute()["nll"] > oracle.compute()["oracle_nll"]
    # the mean gap estimates the mean KL: agree within 5 standard errors of the mean gap
    kl = gaussian_kl(iid, mean_t, true_cov=cov_t).mean()
    stderr = gap.std() / math.sqrt(m)
    assert abs(gap.mean() - kl) < 5 * stderr
    assert kl > 10 * stderr  # the test has power: the misspecification is clearly visible


# ---------------------------------------------------------------------------- energy score
def test_energy_score_of_a_point_mass_is_the_distance() -> None:
    y = torch.tensor([[3.0, 4.0]], dtype=F64)
    samples = torch.zeros(5, 1, 2, dtype=F64)
    torch.testing.assert_close(energy_score(samples, y), torch.tensor([5.0], dtype=F64))


def test_energy_score_matches_crps_in_one_dimension() -> None:
    """In 1-D the energy score is the CRPS: for N(0, 1), y(2Φ(y) − 1) + 2φ(y) − 1/√π."""
    n = 4000
    y = torch.tensor([0.0, 0.7, -2.0], dtype=F64)
    samples = torch.randn(n, 3, 1, generator=torch.Generator().manual_seed(11), dtype=F64)
    es = energy_score(samples, y.unsqueeze(-1))
    normal = torch.distributions.Normal(0.0, 1.0)
    cdf, pdf = normal.cdf(y), normal.log_prob(y).exp()
    crps = y * (2 * cdf - 1) + 2 * pdf - 1 / math.sqrt(math.pi)
    # the estimate's sd is about sd(|X − y|)/√n + sd(|X − X'|)/√n <= 2·1.5/√n: allow 5 of those
    tol = 5 * 3.0 / math.sqrt(n)
    assert (es - crps).abs().max().item() < tol


def test_energy_score_prefers_the_true_distribution() -> None:
    dist = make("lrpd", (500,), 10, 3, seed=12)
    g = torch.Generator().manual_seed(13)
    target = dist.sample(1, g)[0]
    shifted = LRPDGauss(dist.mean + 1.0, dist.diag, dist.factor, dist.kappa)
    metric_true, metric_shifted = EnergyScore(), EnergyScore()
    metric_true.update(dist.sample(64, g), target)
    metric_shifted.update(shifted.sample(64, g), target)
    assert metric_true.compute()["energy_score"] < metric_shifted.compute()["energy_score"]


def test_energy_score_input_errors() -> None:
    with pytest.raises(ConfigError, match=r"samples must be \(n >= 2"):
        energy_score(torch.zeros(1, 3, 4), torch.zeros(3, 4))
    with pytest.raises(ConfigError, match=r"target must be \(\.\.\., 4\)"):
        energy_score(torch.zeros(2, 3, 4), torch.zeros(3, 5))


def test_metrics_work_in_float32() -> None:
    dist: PolylineDistribution = make("lrpd", (50,), 10, 3, seed=14)
    d32 = LRPDGauss(dist.mean.float(), dist.diag.float(), dist.factor.float(), 0.8)
    target = d32.sample(1, torch.Generator().manual_seed(0))[0]
    for metric, args in (
        (NLL(), (d32, target)),
        (Coverage(), (d32, target)),
        (EnergyScore(), (d32.sample(8, torch.Generator().manual_seed(1)), target)),
    ):
        metric.update(*args)
        assert all(math.isfinite(v) for v in metric.compute().values())
    kl = gaussian_kl(d32, d32.mean, true_cov=d32.covariance().double().float())
    assert kl.abs().max().item() < 1e-2
