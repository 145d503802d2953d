"""Tests of the uncertainty heads (simbench.uncertainty).

Reference values come from torch.distributions; statistical tests use seeded generators and
tolerances derived from the sample size (family-wise error rate fixed a priori, Bonferroni over
the number of checked entries), not tuned to pass.
"""

from __future__ import annotations

import itertools
import math
from decimal import Decimal, getcontext

import pytest
import torch
from scipy.stats import norm
from torch.distributions import (
    Laplace,
    LowRankMultivariateNormal,
    MultivariateNormal,
    Normal,
)

from simbench.errors import ConfigError, SimbenchError
from simbench.uncertainty import (
    HEADS,
    VAR_FLOOR,
    BlockDiagGauss,
    Deterministic,
    FullGauss,
    IIDGauss,
    IIDLaplace,
    LRPDGauss,
    PolylineDistribution,
    UnsupportedByHeadError,
)

ALL_HEADS = ["det", "iid-laplace", "iid-gauss", "blockdiag", "lrpd", "full"]
STOCHASTIC_HEADS = ALL_HEADS[1:]
DTYPE_TOL = {torch.float64: 1e-6, torch.float32: 1e-3}


def make(
    name: str,
    batch: tuple[int, ...],
    dim: int,
    rank: int,
    dtype: torch.dtype,
    seed: int = 0,
    kappa: float | torch.Tensor = 1.0,
) -> PolylineDistribution:
    """A head with random parameters from random raw outputs (exercises `from_raw`)."""
    g = torch.Generator().manual_seed(seed)
    head = HEADS.get(name)
    raw = torch.randn(*batch, head.num_params(dim, rank), generator=g, dtype=dtype)
    return head.from_raw(raw, dim, rank=rank, kappa=kappa)


def reference(dist: PolylineDistribution) -> torch.distributions.Distribution:
    """The torch.distributions counterpart with event shape (2N,) (or (N, 2) for blockdiag)."""
    if isinstance(dist, IIDLaplace):
        return torch.distributions.Independent(Laplace(dist.mean, dist.scale), 1)
    if isinstance(dist, IIDGauss):
        return torch.distributions.Independent(Normal(dist.mean, dist.var.sqrt()), 1)
    if isinstance(dist, BlockDiagGauss):
        mu = dist.mean.reshape(*dist.batch_shape, dist.num_points, 2)
        return torch.distributions.Independent(
            MultivariateNormal(mu, scale_tril=dist.scale_tril), 1
        )
    if isinstance(dist, LRPDGauss):
        k = dist.kappa_t.reshape(*dist.kappa_t.shape, 1, 1)
        return LowRankMultivariateNormal(dist.mean, k.sqrt() * dist.factor, dist.diag)
    if isinstance(dist, FullGauss):
        return MultivariateNormal(dist.mean, scale_tril=dist.scale_tril)
    raise AssertionError(type(dist))


def reference_log_prob(dist: PolylineDistribution, x: torch.Tensor) -> torch.Tensor:
    if isinstance(dist, Deterministic):  # −L1 = unit Laplace log density + 2N log 2
        lap = Laplace(dist.mean, torch.ones_like(dist.mean))
        return lap.log_prob(x).sum(-1) + dist.dim * math.log(2.0)
    ref = reference(dist)
    if isinstance(dist, BlockDiagGauss):
        x = x.reshape(*x.shape[:-1], dist.num_points, 2)
    return ref.log_prob(x)


def assert_rel_close(a: torch.Tensor, b: torch.Tensor, rel: float) -> None:
    assert a.shape == b.shape and a.dtype == b.dtype
    err = ((a - b).abs() / b.abs().clamp_min(1.0)).max().item()
    assert err <= rel, f"relative error {err:.3g} > {rel:g}"


# ---------------------------------------------------------------------------- registry
def test_registry_has_six_heads() -> None:
    assert sorted(HEADS.names()) == sorted(ALL_HEADS)
    for name in ALL_HEADS:
        assert HEADS.get(name).name == name


def test_num_params() -> None:
    dim, rank = 40, 8
    assert HEADS.get("det").num_params(dim, rank) == 40
    assert HEADS.get("iid-laplace").num_params(dim) == 80
    assert HEADS.get("iid-gauss").num_params(dim) == 80
    assert HEADS.get("blockdiag").num_params(dim) == 40 + 60
    assert HEADS.get("lrpd").num_params(dim, rank) == 80 + 320
    assert HEADS.get("full").num_params(dim) == 40 + 820


# ---------------------------------------------------------------------------- log_prob
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", ALL_HEADS)
@pytest.mark.parametrize(
    ("batch", "x_lead", "dim", "rank"),
    [((3,), (3,), 6, 2), ((2, 3), (4, 2, 3), 10, 3), ((), (5,), 8, 8), ((4, 1), (4, 2), 4, 1)],
)
def test_log_prob_matches_torch(
    name: str,
    dtype: torch.dtype,
    batch: tuple[int, ...],
    x_lead: tuple[int, ...],
    dim: int,
    rank: int,
) -> None:
    dist = make(name, batch, dim, rank, dtype, seed=len(batch) + dim)
    g = torch.Generator().manual_seed(7)
    x = dist.mean + 2.0 * torch.randn(*x_lead, dim, generator=g, dtype=dtype)
    out = dist.log_prob(x)
    assert out.shape == torch.broadcast_shapes(x_lead, batch)
    assert_rel_close(out, reference_log_prob(dist, x), DTYPE_TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_lrpd_general_kappa_matches_lowrank(dtype: torch.dtype) -> None:
    batch, dim, rank = (5, 4), 12, 3
    g = torch.Generator().manual_seed(3)
    kappa = torch.rand(batch, generator=g, dtype=dtype) * 2.0  # one κ per element
    for k in (kappa, kappa[0], 0.37, 0.0):
        dist = make("lrpd", batch, dim, rank, dtype, seed=1, kappa=k)
        x = dist.mean + torch.randn(3, *batch, dim, generator=g, dtype=dtype)
        kk = dist.kappa_t.reshape(*dist.kappa_t.shape, 1, 1)
        ref = LowRankMultivariateNormal(dist.mean, kk.sqrt() * dist.factor, dist.diag)
        assert_rel_close(dist.log_prob(x), ref.log_prob(x), DTYPE_TOL[dtype])


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_lrpd_kappa_zero_is_exactly_iid_gauss(dtype: torch.dtype) -> None:
    dist = make("lrpd", (6, 2), 20, 4, dtype, seed=5, kappa=0.0)
    iid = IIDGauss(dist.mean, dist.diag)
    g = torch.Generator().manual_seed(1)
    x = dist.mean + torch.randn(6, 2, 20, generator=g, dtype=dtype)
    assert torch.equal(dist.log_prob(x), iid.log_prob(x))
    assert torch.equal(dist.mahalanobis_sq(x), iid.mahalanobis_sq(x))
    assert torch.equal(dist.log_det(), iid.log_det())


def test_lrpd_gradients_match_lowrank_autograd() -> None:
    g = torch.Generator().manual_seed(11)
    batch, dim, rank = (3, 2), 10, 3
    dt = torch.float64
    mean = torch.randn(*batch, dim, generator=g, dtype=dt, requires_grad=True)
    diag = (torch.rand(*batch, dim, generator=g, dtype=dt) + 0.2).requires_grad_()
    factor = torch.randn(*batch, dim, rank, generator=g, dtype=dt, requires_grad=True)
    kappa = (torch.rand(batch, generator=g, dtype=dt) + 0.1).requires_grad_()
    x = torch.randn(4, *batch, dim, generator=g, dtype=dt)
    ours = LRPDGauss(mean, diag, factor, kappa).log_prob(x)
    ref = LowRankMultivariateNormal(mean, kappa.sqrt()[..., None, None] * factor, diag)
    params = [mean, diag, factor, kappa]
    weights = torch.randn(ours.shape, generator=g, dtype=dt)
    g_ours = torch.autograd.grad((ours * weights).sum(), params)
    g_ref = torch.autograd.grad((ref.log_prob(x) * weights).sum(), params)
    for a, b in zip(g_ours, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


def test_lrpd_gradcheck() -> None:
    g = torch.Generator().manual_seed(2)
    dt = torch.float64
    mean = torch.randn(2, 6, generator=g, dtype=dt, requires_grad=True)
    diag = (torch.rand(2, 6, generator=g, dtype=dt) + 0.3).requires_grad_()
    factor = torch.randn(2, 6, 2, generator=g, dtype=dt, requires_grad=True)
    kappa = torch.tensor(0.6, dtype=dt, requires_grad=True)
    x = torch.randn(3, 2, 6, generator=g, dtype=dt)

    def f(m: torch.Tensor, d: torch.Tensor, f_: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        dist = LRPDGauss(m, d, f_, k)
        return torch.cat([dist.log_prob(x).reshape(-1), dist.mahalanobis_sq(x[0]).reshape(-1)])

    assert torch.autograd.gradcheck(f, (mean, diag, factor, kappa))


@pytest.mark.parametrize("name", STOCHASTIC_HEADS)
def test_gradients_flow_through_from_raw(name: str) -> None:
    head = HEADS.get(name)
    g = torch.Generator().manual_seed(0)
    raw = torch.randn(3, head.num_params(8, 2), generator=g, dtype=torch.float64)
    raw.requires_grad_()
    dist = head.from_raw(raw, 8, rank=2)
    x = torch.randn(3, 8, generator=g, dtype=torch.float64)
    (grad,) = torch.autograd.grad(dist.log_prob(x).sum(), [raw])
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0


# ---------------------------------------------------------------------------- sampling
def _standardized_moment_errors(
    samples: torch.Tensor, mean: torch.Tensor, cov: torch.Tensor
) -> torch.Tensor:
    """CLT z-scores of the sample mean and of the sample covariance about the true mean.

    samples (n, ..., d); for each entry, z = (mean_k p_k − E p) / (sd_k(p_k) / √n) with
    p_k = x_k − μ (means) or (x_k − μ)_i (x_k − μ)_j (covariances, i <= j); ~N(0, 1) under H0.
    """
    n = samples.shape[0]
    c = samples - mean
    iu = torch.triu_indices(c.shape[-1], c.shape[-1])
    prods = (c.unsqueeze(-1) * c.unsqueeze(-2))[..., iu[0], iu[1]]  # (n, ..., d(d+1)/2)
    target = cov[..., iu[0], iu[1]]
    z_cov = (prods.mean(0) - target) / (prods.std(0) / math.sqrt(n))
    z_mean = c.mean(0) / (c.std(0) / math.sqrt(n))
    return torch.cat([z_mean.reshape(-1), z_cov.reshape(-1)])


@pytest.mark.parametrize("name", STOCHASTIC_HEADS)
def test_sample_moments(name: str) -> None:
    dist = make(name, (2,), 6, 2, torch.float64, seed=4, kappa=0.8)
    n = 20_000
    samples = dist.sample(n, torch.Generator().manual_seed(123))
    assert samples.shape == (n, 2, 6) and samples.dtype == torch.float64
    z = _standardized_moment_errors(samples, dist.mean, dist.covariance())
    # family-wise false-alarm rate 1e-3, Bonferroni over the z.numel() entries checked
    threshold = norm.ppf(1.0 - 1e-3 / (2 * z.numel()))
    assert z.abs().max().item() < threshold


def test_det_samples_are_the_mean() -> None:
    dist = make("det", (3,), 6, 0, torch.float32)
    s = dist.sample(4, torch.Generator().manual_seed(0))
    assert s.shape == (4, 3, 6) and torch.equal(s, dist.mean.expand(4, 3, 6))


@pytest.mark.parametrize("name", STOCHASTIC_HEADS)
def test_sampling_is_reproducible_and_uses_only_the_generator(name: str) -> None:
    dist = make(name, (2,), 6, 2, torch.float32)
    global_state = torch.random.get_rng_state()
    a = dist.sample(5, torch.Generator().manual_seed(9))
    b = dist.sample(5, torch.Generator().manual_seed(9))
    assert torch.equal(a, b)
    assert torch.equal(torch.random.get_rng_state(), global_state)  # global RNG untouched


# ---------------------------------------------------------------------------- summaries
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", ALL_HEADS)
def test_marginals_are_covariance_blocks(name: str, dtype: torch.dtype) -> None:
    dist = make(name, (2, 3), 8, 3, dtype, kappa=0.5)
    cov = dist.covariance()
    assert cov.shape == (2, 3, 8, 8) and cov.dtype == dtype
    blocks = torch.stack([cov[..., 2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(4)], -3)
    torch.testing.assert_close(dist.marginals(), blocks)
    if name != "det":
        ref = reference(dist)
        if isinstance(dist, BlockDiagGauss):
            torch.testing.assert_close(dist.marginals(), ref.base_dist.covariance_matrix)
        elif isinstance(dist, (IIDLaplace, IIDGauss)):
            torch.testing.assert_close(cov, torch.diag_embed(ref.variance))
        else:
            torch.testing.assert_close(cov, ref.covariance_matrix)


@pytest.mark.parametrize("name", ALL_HEADS)
def test_features_layout(name: str) -> None:
    dim, rank, feat_rank = 8, 2, 3
    dist = make(name, (5,), dim, rank, torch.float64, kappa=0.25)
    feats = dist.features(feat_rank)
    assert feats.shape == (5, 4, 4 + 2 * feat_rank)
    torch.testing.assert_close(feats[..., :2], dist.mean.reshape(5, 4, 2))
    lx, ly = feats[..., 4 : 4 + feat_rank], feats[..., 4 + feat_rank :]
    if isinstance(dist, LRPDGauss):
        torch.testing.assert_close(feats[..., 2:4], dist.diag.reshape(5, 4, 2))
        rows = 0.5 * dist.factor.reshape(5, 4, 2, rank)  # √κ·L, κ = 0.25
        torch.testing.assert_close(lx[..., :rank], rows[..., 0, :])
        torch.testing.assert_close(ly[..., :rank], rows[..., 1, :])
        assert (lx[..., rank:] == 0).all() and (ly[..., rank:] == 0).all()
        assert dist.features().shape == (5, 4, 4 + 2 * rank)
    else:
        var = torch.diagonal(dist.marginals(), dim1=-2, dim2=-1)
        torch.testing.assert_close(feats[..., 2:4], var)
        assert (feats[..., 4:] == 0).all()
        assert dist.features().shape == (5, 4, 4)
    if isinstance(dist, Deterministic):
        assert (feats[..., 2:] == 0).all()


def test_features_rank_below_head_rank_is_rejected() -> None:
    dist = make("lrpd", (2,), 8, 3, torch.float32)
    with pytest.raises(ConfigError, match="features rank"):
        dist.features(2)


def test_det_log_prob_is_negative_l1_and_gaussian_pieces_raise() -> None:
    dist = make("det", (4,), 6, 0, torch.float64)
    x = torch.randn(4, 6, dtype=torch.float64)
    torch.testing.assert_close(dist.log_prob(x), -(x - dist.mean).abs().sum(-1))
    for call in (lambda: dist.mahalanobis_sq(x), dist.log_det, lambda: dist.inv_quad(x)):
        with pytest.raises(UnsupportedByHeadError, match="no covariance"):
            call()


def test_laplace_gaussian_pieces_use_moment_matched_covariance() -> None:
    dist = make("iid-laplace", (3,), 6, 0, torch.float64)
    x = torch.randn(3, 6, dtype=torch.float64)
    var = 2.0 * dist.scale.square()
    torch.testing.assert_close(dist.mahalanobis_sq(x), ((x - dist.mean) ** 2 / var).sum(-1))
    torch.testing.assert_close(dist.log_det(), var.log().sum(-1))


@pytest.mark.parametrize("name", ["iid-gauss", "blockdiag", "lrpd", "full"])
def test_gaussian_pieces_are_consistent(name: str) -> None:
    dist = make(name, (3,), 8, 2, torch.float64, kappa=0.7)
    x = dist.mean + torch.randn(2, 3, 8, dtype=torch.float64)
    cov = dist.covariance()
    r = x - dist.mean
    quad = torch.einsum("...i,...ij,...j->...", r, torch.linalg.inv(cov), r)
    torch.testing.assert_close(dist.mahalanobis_sq(x), quad)
    torch.testing.assert_close(dist.log_det(), torch.logdet(cov))


def test_from_raw_positivity_and_floor() -> None:
    raw = torch.full((2, HEADS.get("lrpd").num_params(4, 1)), -1e4)
    dist = LRPDGauss.from_raw(raw, 4, rank=1)
    assert (dist.diag >= VAR_FLOOR * 0.999).all()
    dist = IIDLaplace.from_raw(torch.full((2, 8), -1e4), 4, floor=0.01)
    torch.testing.assert_close(dist.scale, torch.full((2, 4), 0.01))


def test_float32_and_float64_preserved() -> None:
    for dtype in (torch.float32, torch.float64):
        for name in ALL_HEADS:
            dist = make(name, (2,), 4, 1, dtype)
            assert dist.log_prob(dist.mean).dtype == dtype
            assert dist.features(1).dtype == dtype
            assert dist.sample(2, torch.Generator().manual_seed(0)).dtype == dtype


def test_validate_false_skips_checks_but_still_works() -> None:
    dist = make("lrpd", (2,), 6, 2, torch.float32)
    fast = LRPDGauss(dist.mean, dist.diag, dist.factor, 0.5, validate=False)
    assert isinstance(fast.kappa, torch.Tensor)
    ref = LRPDGauss(dist.mean, dist.diag, dist.factor, 0.5)
    torch.testing.assert_close(fast.log_prob(dist.mean), ref.log_prob(dist.mean))


# ---------------------------------------------------------------------------- stability
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("kappa", [0.0, 1e-6, 1.0])
@pytest.mark.parametrize("structure", ["random", "rank-deficient"])
def test_lrpd_adversarial_forward_backward_finite(
    dtype: torch.dtype, kappa: float, structure: str
) -> None:
    batch, dim, rank = (4,), 40, 8
    g = torch.Generator().manual_seed(0)
    signs = torch.randn(*batch, dim, rank, generator=g, dtype=dtype).sign()
    if structure == "rank-deficient":  # all columns equal: Lᵀ D⁻¹ L has rank 1
        signs = signs[..., :1].expand(*batch, dim, rank)
    factor = (1e3 * signs).requires_grad_()
    diag = torch.full((*batch, dim), VAR_FLOOR, dtype=dtype, requires_grad=True)
    mean = torch.zeros(*batch, dim, dtype=dtype, requires_grad=True)
    k = torch.tensor(kappa, dtype=dtype, requires_grad=True)
    dist = LRPDGauss(mean, diag, factor, k)
    x_sample = dist.sample(2, torch.Generator().manual_seed(1)).detach()
    x_far = torch.full((*batch, dim), 1e3, dtype=dtype)
    for x in (x_sample, x_far, torch.zeros(*batch, dim, dtype=dtype)):
        lp = dist.log_prob(x)
        assert torch.isfinite(lp).all()
        assert (dist.mahalanobis_sq(x) >= 0).all()
        grads = torch.autograd.grad(lp.sum(), [mean, diag, factor, k])
        assert all(torch.isfinite(gr).all() for gr in grads)
    feats = dist.features()
    (gk,) = torch.autograd.grad(feats.sum() + dist.sample(2, g).sum(), [k])
    assert torch.isfinite(feats).all() and torch.isfinite(gk)


def test_lrpd_rank_deficient_float32_is_close_to_float64() -> None:
    """The float32 Cholesky fails here; the float64 fallback keeps log|Σ| accurate."""
    dim, rank = 40, 8
    col = torch.randn(3, dim, 1, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    factor = (1e3 * col.sign()).expand(3, dim, rank)
    diag = torch.full((3, dim), VAR_FLOOR, dtype=torch.float64)
    d64 = LRPDGauss(torch.zeros(3, dim, dtype=torch.float64), diag, factor)
    d32 = LRPDGauss(torch.zeros(3, dim), diag.float(), factor.float())
    torch.testing.assert_close(d32.log_det().double(), d64.log_det(), rtol=1e-4, atol=1e-2)
    x = d32.sample(2, torch.Generator().manual_seed(6))
    lp32, lp64 = d32.log_prob(x).double(), d64.log_prob(x.double())
    torch.testing.assert_close(lp32, lp64, rtol=1e-3, atol=1e-1)
    # float64 can do no better than cond(C)·eps on the O(1) terms, cond(C) = 1 + R·‖l‖²/D
    cond = 1.0 + rank * dim * 1e6 / VAR_FLOOR
    exact = _rank_one_log_prob_exact(x.double(), col.sign(), rank)
    torch.testing.assert_close(lp64, exact, rtol=0.0, atol=cond * torch.finfo(torch.float64).eps)


def _rank_one_log_prob_exact(
    x: torch.Tensor, signs: torch.Tensor, rank: int, scale: float = 1e3
) -> torch.Tensor:
    """log N(x; 0, D·I + R·l lᵀ) for l = scale·signs (all R columns of L equal), D = VAR_FLOOR,
    in 60-digit decimal arithmetic (Sherman–Morrison and the determinant lemma, exact inputs).
    """
    getcontext().prec = 60
    d = Decimal(VAR_FLOOR)
    out = torch.empty(x.shape[:-1], dtype=torch.float64)
    for idx in itertools.product(*(range(n) for n in x.shape[:-1])):
        r = [Decimal(v) for v in x[idx].tolist()]
        lvec = [Decimal(scale) * Decimal(v) for v in signs[idx[1:]].reshape(-1).tolist()]
        ll = sum(v * v for v in lvec)
        lr = sum(a * b for a, b in zip(lvec, r, strict=True))
        rr = sum(v * v for v in r)
        c = rank / (d + rank * ll)
        quad = (rr - c * lr * lr) / d
        log_det = len(r) * d.ln() + (1 + rank * ll / d).ln()
        out[idx] = float(-(len(r) * Decimal(math.log(2 * math.pi)) + log_det + quad) / 2)
    return out


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("name", ["iid-gauss", "iid-laplace", "blockdiag"])
def test_diagonal_heads_adversarial_finite(dtype: torch.dtype, name: str) -> None:
    """Variances / scales at the floor, strong x–y coupling and residuals of 1 km."""
    dim = 20
    mean = torch.zeros(3, dim, dtype=dtype, requires_grad=True)
    floor = torch.full((3, dim), VAR_FLOOR, dtype=dtype)
    if name == "iid-gauss":
        param = floor.requires_grad_()
        dist: PolylineDistribution = IIDGauss(mean, param)
    elif name == "iid-laplace":
        param = floor.sqrt().requires_grad_()
        dist = IIDLaplace(mean, param)
    else:
        tril = torch.zeros(3, dim // 2, 2, 2, dtype=dtype)
        tril[..., 0, 0] = tril[..., 1, 1] = VAR_FLOOR**0.5
        tril[..., 1, 0] = 1e3
        param = tril.requires_grad_()
        dist = BlockDiagGauss(mean, param)
    for x in (torch.full((3, dim), 1e3, dtype=dtype), torch.zeros(3, dim, dtype=dtype)):
        lp = dist.log_prob(x)
        grads = torch.autograd.grad(lp.sum(), [mean, param])
        assert torch.isfinite(lp).all() and all(torch.isfinite(gr).all() for gr in grads)


# ---------------------------------------------------------------------------- bad input
def _lrpd_args(dim: int = 6, rank: int = 2) -> dict[str, torch.Tensor]:
    return {
        "mean": torch.zeros(3, dim),
        "diag": torch.ones(3, dim),
        "factor": torch.ones(3, dim, rank),
    }


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"factor": torch.ones(3, 6, 7)}, r"rank = 7 is out of range; allowed \[1, dim\]"),
        ({"diag": torch.ones(3, 5)}, r"diag has shape \(3, 5\), expected mean.shape"),
        ({"factor": torch.ones(2, 6, 2)}, r"factor has shape \(2, 6, 2\), expected \(\.\.\., 2N"),
        ({"mean": torch.zeros(3, 5), "diag": torch.ones(3, 5)}, "dim must be even"),
        ({"kappa": -0.5}, "kappa must be >= 0"),
        ({"kappa": torch.tensor([1.0, -1.0, 0.0])}, "kappa must be >= 0"),
        ({"kappa": torch.ones(4)}, r"kappa with shape \(4,\) does not broadcast"),
        ({"kappa": float("nan")}, "kappa has 1 non-finite"),
        ({"mean": torch.full((3, 6), float("nan"))}, "mean has 18 non-finite"),
        ({"factor": torch.full((3, 6, 2), float("inf"))}, "factor has 36 non-finite"),
        ({"diag": torch.zeros(3, 6)}, r"diag must be > 0 everywhere"),
        ({"diag": torch.ones(3, 6, dtype=torch.float64)}, "diag has dtype torch.float64"),
        ({"mean": torch.zeros(3, 6, dtype=torch.int64)}, "mean must be float32 or float64"),
        ({"factor": [[1.0]]}, "factor must be a torch.Tensor"),
    ],
)
def test_lrpd_bad_input(changes: dict[str, object], match: str) -> None:
    args: dict[str, object] = {**_lrpd_args(), **changes}
    with pytest.raises(ConfigError, match=match) as info:
        LRPDGauss(**args)  # type: ignore[arg-type]
    assert str(info.value).startswith("lrpd: ")


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: HEADS.get("lrpd").num_params(6, 7), "rank = 7 is out of range"),
        (lambda: HEADS.get("lrpd").num_params(6, 0), "rank = 0 is out of range"),
        (lambda: HEADS.get("full").num_params(7), "dim must be even"),
        (lambda: HEADS.get("iid-gauss").num_params(0), "dim must be even and >= 2"),
        (lambda: LRPDGauss.from_raw(torch.zeros(2, 30), 6, rank=2), "raw has last dimension 30"),
        (lambda: IIDGauss.from_raw(torch.full((2, 12), float("nan")), 6), "raw has 24 non-finite"),
        (lambda: LRPDGauss.from_raw(torch.zeros(2, 24), 6, rank=2, kappa=-1.0), "kappa must be"),
        (lambda: IIDGauss(torch.zeros(2, 6), torch.ones(2, 4)), r"var has shape \(2, 4\)"),
        (lambda: IIDLaplace(torch.zeros(2, 6), -torch.ones(2, 6)), "scale must be > 0"),
        (
            lambda: BlockDiagGauss(torch.zeros(2, 6), torch.eye(2).expand(2, 2, 2, 2)),
            r"scale_tril has shape \(2, 2, 2, 2\), expected \(\.\.\., N, 2, 2\)",
        ),
        (
            lambda: BlockDiagGauss(torch.zeros(1, 2), torch.ones(1, 1, 2, 2)),
            "scale_tril must be lower triangular",
        ),
        (lambda: FullGauss(torch.zeros(2), torch.ones(2, 2)), "scale_tril must be lower"),
        (lambda: FullGauss(torch.zeros(2), -torch.eye(2)), "scale_tril diagonal must be > 0"),
        (lambda: FullGauss.from_covariance(torch.zeros(2), -torch.eye(2)), "not positive definite"),
        (lambda: Deterministic(torch.zeros(3)), "dim must be even"),
    ],
)
def test_bad_input_messages(call, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        call()


@pytest.mark.parametrize("name", ALL_HEADS)
def test_bad_x_and_sample_args(name: str) -> None:
    dist = make(name, (3,), 6, 2, torch.float32)
    with pytest.raises(ConfigError, match=r"x has last dimension 4, expected dim = 2N = 6"):
        dist.log_prob(torch.zeros(3, 4))
    with pytest.raises(ConfigError, match="does not broadcast"):
        dist.log_prob(torch.zeros(2, 6))
    with pytest.raises(ConfigError, match="x has dtype torch.float64"):
        dist.log_prob(torch.zeros(3, 6, dtype=torch.float64))
    with pytest.raises(ConfigError, match="sample n must be a positive integer"):
        dist.sample(0, torch.Generator())
    with pytest.raises(ConfigError, match="sample generator must be a torch.Generator"):
        dist.sample(2, 0)  # type: ignore[arg-type]


def test_errors_are_simbench_errors() -> None:
    assert issubclass(UnsupportedByHeadError, SimbenchError)
    assert issubclass(ConfigError, SimbenchError)
