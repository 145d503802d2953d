"""Mapper model, matching and loss: shapes per head, ordering invariance, overfitting, configs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from simbench.errors import ConfigError, RegistryError
from simbench.models.mapper.config import (
    LossConfig,
    ModelConfig,
    load_mapper_config,
    mapper_config_from_dict,
)
from simbench.models.mapper.losses import mapper_loss, match_batch
from simbench.models.mapper.matching import gt_orderings, hungarian_match
from simbench.models.mapper.run import build_mapper
from simbench.roads.patch import equivalent_orderings
from tests.test_mapper_synth import synthetic_batch

HEADS = ("det", "iid-laplace", "iid-gauss", "blockdiag", "lrpd", "full")
MODELS_DIR = Path(__file__).resolve().parent.parent / "models"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small_config(head: str, **kw) -> ModelConfig:
    base = dict(
        head=head,
        num_points=20,
        rank=3,
        num_queries=10,
        encoder_channels=(16, 32, 32),
        d_model=32,
        num_heads=4,
        dim_feedforward=64,
    )
    base.update(kw)
    return ModelConfig(**base)


@pytest.fixture(scope="module")
def batch() -> dict:
    return synthetic_batch(np.random.default_rng(0), 2)


def test_orderings_agree_with_patch_definition() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(20, 2))
    ring = pts.copy()
    ring[-1] = ring[0]
    for points, closed in ((pts, False), (ring, True)):
        ours = gt_orderings(torch.from_numpy(points), torch.tensor(closed)).numpy()
        ref = equivalent_orderings(points, closed)
        # Same set of orderings (open lines repeat their two to fill the table).
        for r in ref:
            assert np.isclose(ours, r).all(axis=(1, 2)).any()
        for o in ours:
            assert np.isclose(ref, o).all(axis=(1, 2)).any()


def test_matching_is_ordering_invariant() -> None:
    gen = torch.Generator().manual_seed(0)
    q, n, k = 8, 20, 4
    logits = torch.randn(q, 4, generator=gen)
    pred = torch.rand(q, n, 2, generator=gen)
    gt = torch.rand(k, n, 2, generator=gen)
    closed = torch.tensor([False, True, False, True])
    gt[closed, -1] = gt[closed, 0]
    classes = torch.tensor([0, 1, 2, 1])
    base = hungarian_match(logits, pred, classes, gt, closed, 2.0, 5.0)
    # Reverse the open lines, shift-and-reverse the closed ones.
    other = gt.clone()
    other[~closed] = gt[~closed].flip(1)
    ring = gt[closed][:, :-1]
    shifted = torch.roll(ring, 5, dims=1).flip(1)
    other[closed] = torch.cat([shifted, shifted[:, :1]], dim=1)
    moved = hungarian_match(logits, pred, classes, other, closed, 2.0, 5.0)
    assert moved.cost == pytest.approx(base.cost, rel=1e-6)
    assert torch.equal(moved.query, base.query) and torch.equal(moved.gt, base.gt)
    # The matched orderings put the GT points onto the same positions.
    a = gt_orderings(gt, closed)[base.gt, base.ordering]
    b = gt_orderings(other, closed)[moved.gt, moved.ordering]
    assert torch.allclose(a, b)


@pytest.mark.parametrize("head", HEADS)
def test_forward_shapes_and_loss_for_every_head(head: str, batch: dict) -> None:
    cfg = small_config(head)
    model = build_mapper(cfg, 0)
    outputs = model.forward_batch(batch)
    assert len(outputs) == cfg.num_layers
    out = outputs[-1]
    (last,) = model.forward_batch(batch, every_layer=False)  # inference: the last layer alone
    for name in ("logits", "points", "extra"):
        assert torch.equal(getattr(last, name), getattr(out, name))
    assert out.logits.shape == (2, 10, 4)
    assert out.points.shape == (2, 10, 20, 2)
    bev = cfg.bev
    assert (out.points[..., 0] >= bev.x_min).all() and (out.points[..., 0] <= bev.x_max).all()
    dist = model.distribution(out)
    assert dist.mean.shape == (2, 10, 40)
    assert dist.features(cfg.rank).shape == (2, 10, 20, 4 + 2 * cfg.rank)
    terms = mapper_loss(model, outputs, batch, LossConfig(), kappa=0.5)
    assert torch.isfinite(terms["total"])
    terms["total"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_overfitting_two_frames(batch: dict) -> None:
    torch.manual_seed(0)
    model = build_mapper(small_config("iid-gauss"), 0)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    loss_cfg = LossConfig()
    losses = []
    for _ in range(60):
        outputs = model.forward_batch(batch)
        terms = mapper_loss(model, outputs, batch, loss_cfg, kappa=0.0)
        opt.zero_grad()
        terms["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        opt.step()
        losses.append(float(terms["total"].detach()))
    assert losses[-1] < 0.2 * losses[0]
    with torch.no_grad():
        out = model.forward_batch(batch)[-1]
    mt, _ = match_batch(model, out, batch, loss_cfg)
    err = (out.points[mt.batch, mt.query] - mt.target).norm(dim=-1).mean()
    assert float(err) < 2.5  # metres; an untrained model is ~10 m off
    # Matched queries are confident, the rest are not.
    scores = out.logits.sigmoid().amax(-1)
    matched = torch.zeros_like(scores, dtype=torch.bool)
    matched[mt.batch, mt.query] = True
    assert scores[matched].mean() > 2 * scores[~matched].mean()


def test_shipped_configs_load() -> None:
    files = sorted(MODELS_DIR.glob("mapper-*.toml"))
    heads = {load_mapper_config(f).model.head for f in files}
    assert heads == set(HEADS)
    assert load_mapper_config(MODELS_DIR / "mapper-lrpd-gpu.toml").model.d_model >= 128


def test_config_errors_are_one_line() -> None:
    with pytest.raises(ConfigError, match="unknown key 'lerning_rate'") as e:
        mapper_config_from_dict({"train": {"lerning_rate": 1e-3}})
    assert "\n" not in str(e.value)
    with pytest.raises(RegistryError, match="unknown uncertainty head 'lrpdd'.*lrpd"):
        mapper_config_from_dict({"model": {"head": "lrpdd"}})
    with pytest.raises(ConfigError, match="model.d_model"):
        mapper_config_from_dict({"model": {"d_model": 30, "num_heads": 4}})
    with pytest.raises(ConfigError, match="train.lr"):
        mapper_config_from_dict({"train": {"lr": -1.0}})
    with pytest.raises(ConfigError, match="model.rank = 11 exceeds 2 \\* model.num_points = 10"):
        mapper_config_from_dict({"model": {"head": "lrpd", "num_points": 5, "rank": 11}})


def test_point_count_mismatch_is_a_data_error(batch: dict) -> None:
    from simbench.errors import DataError

    model = build_mapper(small_config("det", num_points=10), 0)
    with pytest.raises(DataError, match="num_points"):
        model.forward_batch(batch)
    raster_only = build_mapper(small_config("det", num_points=10, proposals="none"), 0)
    out = raster_only.forward_batch(batch)[-1]
    with pytest.raises(DataError, match="num_points"):
        match_batch(raster_only, out, batch, LossConfig())
