"""The mapper that reads its sensor: observation proposals, the faithful NLL, the physical
floor and bound of the covariance, and the yardsticks with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simbench.metrics.calibration import MahalanobisKS
from simbench.metrics.family_floors import diagonal_floor, factor_analysis
from simbench.models.mapper.config import LossConfig, ModelConfig
from simbench.models.mapper.losses import match_batch, matched_nll
from simbench.models.mapper.observation_reference import evaluate_observation
from simbench.models.mapper.run import build_mapper
from simbench.train.mapper import clip_gradients
from simbench.uncertainty import FullGauss, IIDGauss
from tests.test_mapper_synth import synthetic_batch, synthetic_keyframe

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _config(head: str, **kw) -> ModelConfig:
    base = dict(head=head, rank=3, num_queries=12, encoder_channels=(8, 16), d_model=16,
                num_heads=2, dim_feedforward=32)  # fmt: skip
    return ModelConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def batch() -> dict:
    return synthetic_batch(np.random.default_rng(3), 3)


def test_an_untrained_mapper_starts_as_its_observation(batch: dict) -> None:
    model = build_mapper(_config("det"), 0).eval()
    with torch.no_grad():
        out = model.forward_batch(batch)[-1]
    mask = batch["obs_mask"]
    m = mask.shape[1]
    lo, hi = model.to_metres(torch.full((2,), 1e-3)), model.to_metres(torch.full((2,), 1 - 1e-3))
    want = batch["obs_points"].clamp(lo, hi)
    # Zero-initialised refinement: the seeded slots predict the observed points ...
    assert torch.allclose(out.points[:, :m][mask], want[mask], atol=1e-3)
    # ... and score the observed class highest, far above the unseeded slots.
    scores = out.logits.sigmoid()
    assert (scores[:, :m].argmax(-1)[mask] == batch["obs_classes"][mask]).all()
    assert scores[:, :m][mask].amax(-1).min() > 5 * scores[:, m:].amax(-1).max()


def test_without_proposals_the_raster_is_the_only_input(batch: dict) -> None:
    model = build_mapper(_config("det", proposals="none"), 0).eval()
    with torch.no_grad():
        a = model.forward_batch(batch)[-1].points
        moved = dict(batch, obs_points=batch["obs_points"] + 5.0)
        b = model.forward_batch(moved)[-1].points
    assert torch.equal(a, b)


@pytest.mark.parametrize("routing", ["faithful", "detach_mean", "full"])
def test_the_nll_gradient_goes_where_the_recipe_says(batch: dict, routing: str) -> None:
    model = build_mapper(_config("lrpd"), 0)
    out = model.forward_batch(batch)[-1]
    cfg = LossConfig(nll_gradient=routing)
    mt, _ = match_batch(model, out, batch, cfg)
    out.points.retain_grad()
    matched_nll(model, out, mt, cfg, kappa=1.0).backward()
    head = {id(p) for p in model.uncertainty_parameters()}
    trunk = [p for p in model.parameters() if id(p) not in head]
    head_grad = sum(float(p.grad.abs().sum()) for p in model.uncertainty_parameters())
    trunk_grad = sum(float(p.grad.abs().sum()) for p in trunk if p.grad is not None)
    mean_grad = 0.0 if out.points.grad is None else float(out.points.grad.abs().sum())
    assert head_grad > 0
    assert (trunk_grad > 0) == (routing != "faithful")
    assert (mean_grad > 0) == (routing == "full")


def test_the_covariance_has_a_physical_floor_and_a_bounded_factor(batch: dict) -> None:
    model = build_mapper(_config("lrpd", min_std=0.05, factor_bound=0.5), 0)
    with torch.no_grad():
        out = model.forward_batch(batch)[-1]
    huge = torch.cat([torch.full_like(out.extra[..., :40], -50.0), out.extra[..., 40:] * 1e4], -1)
    dist = model.density(out.mean, huge)
    assert float(dist.diag.min()) >= 0.05**2 * (1 - 1e-6)
    assert float(dist.factor.abs().max()) <= 0.5
    laplace = build_mapper(_config("iid-laplace", min_std=0.05), 0)
    with torch.no_grad():
        o = laplace.forward_batch(batch)[-1]
    assert float(laplace.density(o.mean, torch.full_like(o.extra, -50.0)).scale.min()) >= 0.05


def test_separate_clipping_bounds_each_part_on_its_own(batch: dict) -> None:
    model = build_mapper(_config("lrpd"), 0)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    clip_gradients(model, clip=1.0, clip_uncertainty=0.5)
    head = model.uncertainty_parameters()
    ids = {id(p) for p in head}
    rest = [p for p in model.parameters() if id(p) not in ids]
    norm = lambda ps: float(torch.sqrt(sum((p.grad**2).sum() for p in ps)))  # noqa: E731
    assert norm(rest) == pytest.approx(1.0, rel=1e-4)
    assert norm(head) == pytest.approx(0.5, rel=1e-4)


def test_factor_analysis_recovers_a_low_rank_plus_diagonal_truth() -> None:
    g = torch.Generator().manual_seed(0)
    factor = torch.randn(6, 16, 2, generator=g, dtype=torch.float64)
    diag = torch.rand(6, 16, generator=g, dtype=torch.float64) + 0.5
    cov = torch.diag_embed(diag) + factor @ factor.mT
    d, f = factor_analysis(cov, 2, iters=2000)
    assert torch.allclose(torch.diag_embed(d) + f @ f.mT, cov, atol=1e-3)
    assert torch.equal(diagonal_floor(cov), cov.diagonal(dim1=-2, dim2=-1))


def test_ks_is_small_for_the_truth_and_large_for_a_wrong_covariance() -> None:
    g = torch.Generator().manual_seed(1)
    a = torch.randn(2000, 8, 8, generator=g, dtype=torch.float64)
    cov = a @ a.mT / 8 + 0.1 * torch.eye(8, dtype=torch.float64)
    mean = torch.zeros(2000, 8, dtype=torch.float64)
    truth = FullGauss.from_covariance(mean, cov)
    x = truth.sample(1, g)[0]
    good, bad = MahalanobisKS(), MahalanobisKS()
    good.update(truth, x)
    bad.update(IIDGauss(mean=mean, var=diagonal_floor(cov)), x)
    assert good.compute()["ks"] < 0.05 < bad.compute()["ks"]


def test_the_observation_rows_have_known_answers() -> None:
    rng = np.random.default_rng(5)
    frames = [synthetic_keyframe(rng, i, 0) for i in range(24)]
    rows = evaluate_observation(frames, rank=3, samples=4)
    dens = rows["densities"]
    # Σ_true = 0.2² I: every family holds it exactly, and the GT's Mahalanobis² is χ²(2N).
    assert dens["true"]["nll"] == pytest.approx(dens["diagonal"]["nll"], abs=1e-6)
    assert dens["lrpd_rank3"]["nll"] == pytest.approx(dens["true"]["nll"], abs=1e-3)
    assert dens["true"]["ks"] < 0.15
    assert abs(dens["true"]["coverage"]["90"] - 0.9) < 0.1
    # A perfect mean with the same Σ scores better than the observation's own mean.
    assert rows["gt_mean_nll"] < dens["true"]["nll"]
    assert 0.0 < rows["mAP"] <= 1.0 and rows["num_elements"] > 0
