"""Tests of the fast LRPD kernel (simbench.uncertainty.woodbury): both layouts, chunking, float32.

The kernel switches between two layouts of its (b, 2N, R) temporaries by rank and splits the
batch into cache-sized chunks; every test here runs both layouts (forced through the module
constants) and chunks much smaller than the batch, so ragged last chunks are covered. The
reference is torch's `LowRankMultivariateNormal` (autograd through its own solves): in float64
as the truth, and in float32 as the library the benchmark compares against.
"""

from __future__ import annotations

import pytest
import torch
from torch.distributions import LowRankMultivariateNormal

from simbench.uncertainty import VAR_FLOOR, LRPDGauss, woodbury

LAYOUTS = {"transposed": 10**9, "direct": 0}  # values of _TRANSPOSED_BELOW_RANK


@pytest.fixture(params=sorted(LAYOUTS))
def layout(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Force one layout and chunks of about 7 elements at the shapes used below."""
    monkeypatch.setattr(woodbury, "_TRANSPOSED_BELOW_RANK", LAYOUTS[request.param])
    monkeypatch.setattr(woodbury, "_CHUNK_FLOATS", 7 * 40 * 9)
    return str(request.param)


def _inputs(
    batch: int, dim: int, rank: int, dtype: torch.dtype, seed: int
) -> tuple[torch.Tensor, ...]:
    """Mapper-like leaves (as in benchmarks/uncertainty.py): μ, D, L and x = μ + noise."""
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(batch, dim, generator=g, dtype=dtype)
    diag = torch.nn.functional.softplus(torch.randn(batch, dim, generator=g, dtype=dtype)) + 0.01
    factor = 0.3 * torch.randn(batch, dim, rank, generator=g, dtype=dtype)
    x = mean + torch.randn(batch, dim, generator=g, dtype=dtype)
    return mean, diag, factor, x


def _ours(
    mean: torch.Tensor, diag: torch.Tensor, factor: torch.Tensor, x: torch.Tensor
) -> list[torch.Tensor]:
    leaves = [t.clone().requires_grad_() for t in (mean, diag, factor)]
    lp = LRPDGauss(*leaves, kappa=1.0).log_prob(x)
    return [lp.detach(), *torch.autograd.grad(lp.sum(), leaves)]


def _torch_lowrank(
    mean: torch.Tensor, diag: torch.Tensor, factor: torch.Tensor, x: torch.Tensor
) -> list[torch.Tensor]:
    m, d, f = (t.clone().requires_grad_() for t in (mean, diag, factor))
    lp = LowRankMultivariateNormal(m, cov_factor=f, cov_diag=d).log_prob(x)
    return [lp.detach(), *torch.autograd.grad(lp.sum(), [m, d, f])]


@pytest.mark.parametrize(("dim", "rank"), [(40, 8), (100, 24)])
def test_float32_values_and_gradients_match_lowrank(layout: str, dim: int, rank: int) -> None:
    """log_prob and ∂/∂(μ, D, L) of log_prob(x).sum() in float32 agree to 1e-3, elementwise
    relative (absolute below 1), with torch's float32 and with the float64 truth."""
    inputs = _inputs(45, dim, rank, torch.float32, seed=dim + rank)
    ours = _ours(*inputs)
    ref32 = _torch_lowrank(*inputs)
    ref64 = _torch_lowrank(*(t.double() for t in inputs))
    for name, a, b32, b64 in zip(["log_prob", "mean", "diag", "factor"], ours, ref32, ref64):
        for b, what in ((b64, "float64 truth"), (b32, "torch float32")):
            b = b.double()
            err = ((a.double() - b).abs() / b.abs().clamp_min(1.0)).max().item()
            assert err <= 1e-3, f"{layout} {name}: error {err:.2e} vs {what}"


def test_float64_gradients_with_several_residuals_and_kappa(layout: str) -> None:
    """S = 3 residuals per element and a per-element κ: all four gradients, float64."""
    g = torch.Generator().manual_seed(4)
    dt, batch, dim, rank = torch.float64, 23, 40, 8
    mean = torch.randn(batch, dim, generator=g, dtype=dt, requires_grad=True)
    diag = (torch.rand(batch, dim, generator=g, dtype=dt) + 0.1).requires_grad_()
    factor = torch.randn(batch, dim, rank, generator=g, dtype=dt, requires_grad=True)
    kappa = (torch.rand(batch, generator=g, dtype=dt) + 0.05).requires_grad_()
    x = mean.detach() + torch.randn(3, batch, dim, generator=g, dtype=dt)
    weights = torch.randn(3, batch, generator=g, dtype=dt)
    params = [mean, diag, factor, kappa]
    ours = LRPDGauss(mean, diag, factor, kappa).log_prob(x)
    ref = LowRankMultivariateNormal(mean, kappa.sqrt()[:, None, None] * factor, diag).log_prob(x)
    torch.testing.assert_close(ours, ref, rtol=1e-10, atol=1e-10)
    g_ours = torch.autograd.grad((ours * weights).sum(), params)
    g_ref = torch.autograd.grad((ref * weights).sum(), params)
    for a, b in zip(g_ours, g_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


def test_partial_requires_grad_matches_full(layout: str) -> None:
    """Asking for ∂/∂L only, or ∂/∂D only, gives the same numbers as asking for all."""
    mean, diag, factor, x = _inputs(19, 40, 8, torch.float64, seed=3)
    full = _ours(mean, diag, factor, x)
    for which in (1, 2):  # diag, factor
        leaves = [mean, diag, factor]
        leaves[which] = leaves[which].clone().requires_grad_()
        lp = LRPDGauss(*leaves).log_prob(x)
        (grad,) = torch.autograd.grad(lp.sum(), [leaves[which]])
        torch.testing.assert_close(grad, full[1 + which], rtol=1e-12, atol=1e-12)


def test_chunking_changes_nothing_but_rounding(monkeypatch: pytest.MonkeyPatch) -> None:
    """One chunk or chunks of 1–7 elements: equal to float64 rounding."""
    mean, diag, factor, x = _inputs(29, 40, 8, torch.float64, seed=8)
    for threshold in LAYOUTS.values():
        monkeypatch.setattr(woodbury, "_TRANSPOSED_BELOW_RANK", threshold)
        monkeypatch.setattr(woodbury, "_CHUNK_FLOATS", 1 << 30)
        whole = _ours(mean, diag, factor, x)
        for floats in (1, 7 * 40 * 9):
            monkeypatch.setattr(woodbury, "_CHUNK_FLOATS", floats)
            for a, b in zip(_ours(mean, diag, factor, x), whole, strict=True):
                torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


def test_float32_fallback_gradients_are_close_to_float64(layout: str) -> None:
    """A rank-deficient L at the D floor makes the float32 Cholesky fail for some elements;
    their forward and backward are redone in float64, so values and gradients match float64
    on the same (float32-representable) inputs to float32 accuracy, elementwise relative to
    each element's largest entry. (Against inputs not rounded to float32 no float32 code can
    do this well: cond(C) ≈ 3e14 amplifies the rounding of D.)
    """
    g = torch.Generator().manual_seed(5)
    dim, rank = 40, 8
    col = torch.randn(3, dim, 1, generator=g).sign()
    factor = torch.cat([(1e3 * col).expand(3, dim, rank), torch.randn(3, dim, rank, generator=g)])
    diag = torch.full((6, dim), VAR_FLOOR)
    diag[3:] = torch.rand(3, dim, generator=g) + 0.1
    mean = torch.zeros(6, dim)
    x = torch.randn(6, dim, generator=g) * 1e-3
    cap = torch.eye(rank) + factor.mT @ (factor / diag[..., None])
    failed = torch.linalg.cholesky_ex(cap).info != 0
    assert bool(failed[:3].all()) and not bool(failed[3:].any()), "fallback not exercised"
    ours = _ours(mean, diag, factor, x)
    ref = _ours(*(t.double() for t in (mean, diag, factor, x)))
    for name, a, b in zip(["log_prob", "mean", "diag", "factor"], ours, ref, strict=True):
        assert torch.isfinite(a).all()
        a, b = a.double().reshape(6, -1), b.reshape(6, -1)
        err = (a - b).abs().amax(-1) / b.abs().amax(-1)
        assert err.max() <= 1e-5, f"{layout} {name}: relative errors {err.tolist()}"
