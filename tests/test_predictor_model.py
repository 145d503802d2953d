"""HiVT-style predictor: invariance, exactness of the fast forms, training signal, metrics."""

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from simbench.errors import ConfigError
from simbench.metrics.forecast import ForecastMetrics, constant_velocity_forecast, min_ade_fde
from simbench.models.predictor import (
    HiVTPredictor,
    PredictorConfig,
    PredictorInput,
    prediction_loss,
)
from simbench.models.predictor.model import MapPointEncoder, _FeatureAttention, _MaxOfMixture

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _scene(b=2, a=6, e=5, n=10, r=4, seed=0) -> tuple[PredictorInput, torch.Tensor]:
    """Agents driving straight at random speeds and headings, plus random map elements."""
    g = torch.Generator().manual_seed(seed)
    heading = torch.rand(b, a, generator=g) * 6.28
    speed = 2 + 10 * torch.rand(b, a, generator=g)
    start = torch.randn(b, a, 2, generator=g) * 15
    t = torch.arange(-20, 31, dtype=torch.float32) * 0.1
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], -1)
    traj = start[:, :, None] + (speed[..., None, None] * t[:, None]) * direction[:, :, None]
    hist, fut = traj[:, :, :21], traj[:, :, 21:]
    valid = torch.ones(b, a, 21, dtype=torch.bool)
    valid[:, 0, :5] = False
    root = torch.randn(b, e, n, 2, 2, generator=g) * 0.4
    inp = PredictorInput(
        history=hist,
        history_valid=valid,
        heading=heading,
        agent_mask=torch.ones(b, a, dtype=torch.bool),
        map_mean=torch.randn(b, e, n, 2, generator=g) * 20,
        map_cov=root @ root.transpose(-1, -2) + 0.01 * torch.eye(2),
        map_lowrank=torch.randn(b, e, n, 2, r, generator=g) * 0.3,
        map_score=torch.rand(b, e, generator=g),
        map_class=torch.randint(0, 4, (b, e), generator=g),
        map_mask=torch.ones(b, e, dtype=torch.bool),
    )
    return inp, fut


def _double(inp: PredictorInput) -> PredictorInput:
    return PredictorInput(
        **{
            k: v.double() if v is not None and v.is_floating_point() else v
            for k, v in inp.__dict__.items()
        }
    )


def _small(**kw) -> PredictorConfig:
    base = dict(embed_dim=32, num_heads=4, temporal_layers=2, global_layers=1, map_rank=4)
    return PredictorConfig(**{**base, **kw})


@pytest.mark.parametrize("confidence", ["film", "concat", "none"])
@pytest.mark.parametrize("uncertainty", ["none", "diag", "full2x2", "lowrank"])
def test_forecasts_invariant_to_scene_rotation_and_translation(confidence, uncertainty):
    torch.manual_seed(0)
    model = HiVTPredictor(_small(map_uncertainty=uncertainty, confidence=confidence))
    model = model.double().eval()
    inp, _ = _scene()
    inp = _double(inp)
    with torch.no_grad():
        a = model(inp)
        b = model(inp.transformed(2.1, (123.0, -45.0)))
    assert torch.allclose(a.loc, b.loc, atol=1e-4)
    assert torch.allclose(a.scale, b.scale, atol=1e-4)
    assert torch.allclose(a.logits, b.logits, atol=1e-4)
    # and the scene-frame forecasts move with the scene
    rot = torch.tensor([[np.cos(2.1), -np.sin(2.1)], [np.sin(2.1), np.cos(2.1)]]).double()
    moved = a.loc_scene() @ rot.T + torch.tensor([123.0, -45.0]).double()
    assert torch.allclose(moved, b.loc_scene(), atol=1e-4)


def _reference_map_tokens(enc: MapPointEncoder, inp: PredictorInput, origin, heading):
    """The map encoder written out directly: every point's features in every agent's frame,
    the linear embedding, max over points, FiLM, class embedding, projection."""
    cfg = enc.cfg
    c = torch.cos(heading)[:, :, None, None]
    s = torch.sin(heading)[:, :, None, None]
    rel = inp.map_mean[:, None] - origin[:, :, None, None]  # (B, A, E, N, 2)
    feats = [c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]]
    zeros = torch.zeros_like(feats[0])
    rot = torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)  # scene -> agent
    if cfg.map_uncertainty == "none":
        feats += [zeros] * 3
    else:
        cov = rot @ inp.map_cov[:, None] @ rot.transpose(-1, -2)
        xy = cov[..., 0, 1] if cfg.map_uncertainty != "diag" else zeros
        feats += [cov[..., 0, 0], cov[..., 1, 1], xy]
    out = torch.stack(feats, -1)
    r = cfg.map_rank
    if cfg.map_uncertainty == "lowrank":
        lr = rot @ F.pad(inp.map_lowrank, (0, r - inp.map_lowrank.shape[-1]))[:, None]
        out = torch.cat([out, lr[..., 0, :], lr[..., 1, :]], -1)
    else:
        out = F.pad(out, (0, 2 * r))
    score = inp.map_score[:, None, :, None, None]
    if cfg.confidence == "concat":
        out = torch.cat([out, score.expand(*out.shape[:-1], 1)], -1)
    emb = enc.point(out).amax(-2)
    if cfg.confidence == "film":
        emb = F.relu(enc.gamma(score[..., 0, :])) * emb + enc.beta(score[..., 0, :])
    return enc.proj(emb + enc.class_embed(inp.map_class)[:, None])


@pytest.mark.parametrize("confidence", ["film", "concat"])
@pytest.mark.parametrize("uncertainty", ["none", "diag", "full2x2", "lowrank"])
def test_factored_map_encoder_equals_the_direct_form(confidence, uncertainty):
    torch.manual_seed(1)
    enc = MapPointEncoder(_small(map_uncertainty=uncertainty, confidence=confidence)).double()
    inp, _ = _scene(r=3)  # fewer factor columns than map_rank: zero-padded
    inp = _double(inp)
    origin, heading = inp.history[:, :, -1], inp.heading
    fast = enc(inp, origin, heading)
    slow = _reference_map_tokens(enc, inp, origin, heading)
    assert torch.allclose(fast, slow, atol=1e-9)


def test_feature_attention_equals_standard_attention():
    torch.manual_seed(2)
    att = _FeatureAttention(16, 4, 0.0, key_dim=8).double().eval()
    query = torch.randn(3, 5, 16, dtype=torch.double)
    feats = torch.randn(3, 5, 7, 8, dtype=torch.double)
    mask = torch.rand(3, 5, 7) > 0.4
    mask[..., 0] = True
    fast = att(query, feats, mask)
    q = att.q(att.norm_q(query)).reshape(3, 5, 4, 4)
    k = att.k(feats).reshape(3, 5, 7, 4, 4)
    v = att.v(feats).reshape(3, 5, 7, 4, 4)
    scores = torch.einsum("...hc,...khc->...hk", q, k) / 2.0
    w = scores.masked_fill(~mask[..., None, :], float("-inf")).softmax(-1)
    x = query + att.out(torch.einsum("...hk,...khc->...hc", w, v).reshape(3, 5, 16))
    assert torch.allclose(fast, x + att.ff(x), atol=1e-10)


def test_max_of_mixture_gradients():
    g = torch.Generator().manual_seed(3)
    coef = torch.randn(2, 3, 4, dtype=torch.double, generator=g, requires_grad=True)
    basis = torch.randn(2, 4, 5, 6, dtype=torch.double, generator=g)
    basis[:, :, 4] = basis[:, :, 0]  # tied points (a closed polyline repeats its first point)
    basis.requires_grad_(True)
    out = _MaxOfMixture.apply(coef, basis)
    ref = torch.einsum("bam,bmnx->banx", coef, basis).amax(2)
    assert torch.allclose(out, ref)
    w = torch.randn(out.shape, dtype=torch.double, generator=g)
    ga = torch.autograd.grad((out * w).sum(), (coef, basis))
    gb = torch.autograd.grad((ref * w).sum(), (coef, basis))
    for a, b in zip(ga, gb):
        assert torch.allclose(a, b, atol=1e-10)


def test_map_uncertainty_and_confidence_change_the_forecast():
    torch.manual_seed(0)
    model = HiVTPredictor(_small()).eval()
    inp, _ = _scene()
    louder = PredictorInput(**{**inp.__dict__, "map_lowrank": inp.map_lowrank * 5})
    unsure = PredictorInput(**{**inp.__dict__, "map_score": inp.map_score * 0.1})
    with torch.no_grad():
        base = model(inp).loc
        assert not torch.allclose(base, model(louder).loc)
        assert not torch.allclose(base, model(unsure).loc)


def test_masked_map_elements_and_agents_do_not_matter():
    torch.manual_seed(0)
    model = HiVTPredictor(_small()).eval()
    inp, _ = _scene()
    mask = inp.map_mask.clone()
    mask[:, -2:] = False
    agents = inp.agent_mask.clone()
    agents[:, -1] = False
    a = PredictorInput(**{**inp.__dict__, "map_mask": mask, "agent_mask": agents})
    moved_map = inp.map_mean.clone()
    moved_map[:, -2:] += 7.0
    moved_hist = inp.history.clone()
    moved_hist[:, -1] += 3.0
    b = PredictorInput(
        **{**a.__dict__, "map_mean": moved_map, "history": moved_hist, "heading": a.heading}
    )
    with torch.no_grad():
        assert torch.allclose(model(a).loc[:, :-1], model(b).loc[:, :-1], atol=1e-5)


def test_training_reduces_loss_and_learns_straight_motion():
    torch.manual_seed(0)
    cfg = _small(temporal_layers=1, dropout=0.0)
    model = HiVTPredictor(cfg)
    inp, fut = _scene(b=4, a=4)
    valid = torch.ones(fut.shape[:-1], dtype=torch.bool)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        out = prediction_loss(model(inp), fut, valid, inp.agent_mask)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    assert np.isfinite(losses).all()
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    model.eval()
    with torch.no_grad():
        modes = model(inp).loc_scene().reshape(-1, cfg.num_modes, 30, 2).numpy()
    ade, _ = min_ade_fde(modes, fut.reshape(-1, 30, 2).numpy())
    assert ade.mean() < 1.5  # straight-line motion is learned in a few steps on these scenes


def test_metrics_match_brute_force_and_merge():
    rng = np.random.default_rng(0)
    modes = rng.normal(size=(7, 6, 30, 2)).cumsum(2)
    target = rng.normal(size=(7, 30, 2)).cumsum(1)
    m = ForecastMetrics()
    m.update(modes[:3], target[:3], np.ones((3, 30), bool))
    other = ForecastMetrics()
    other.update(torch.from_numpy(modes[3:]), torch.from_numpy(target[3:]), np.ones((4, 30), bool))
    m.merge(other)
    out = m.compute()
    ade, fde = [], []
    for i in range(7):
        f = [np.linalg.norm(modes[i, k, -1] - target[i, -1]) for k in range(6)]
        k = int(np.argmin(f))
        fde.append(f[k])
        ade.append(np.mean([np.linalg.norm(modes[i, k, t] - target[i, t]) for t in range(30)]))
    assert out["minADE"] == pytest.approx(np.mean(ade))
    assert out["minFDE"] == pytest.approx(np.mean(fde))
    assert out["MR"] == pytest.approx(np.mean(np.array(fde) > 2.0))
    # the newest scored batch, for per-step readouts: the merged-in agents
    np.testing.assert_array_equal(m.latest()[0], m.values()[0][3:])
    # partially observed futures are not scored
    m.update(modes[:1], target[:1], np.zeros((1, 30), bool))
    assert m.compute()["count"] == 7 and m.count == 7
    np.testing.assert_array_equal(m.latest()[1], m.values()[1][3:])
    m.reset()
    assert m.count == 0 and np.isnan(m.compute()["minADE"])


def test_constant_velocity_is_exact_on_straight_lines_and_handles_gaps():
    inp, fut = _scene(b=1, a=3)
    cv = constant_velocity_forecast(inp.history[0].numpy(), inp.history_valid[0].numpy(), 30)
    np.testing.assert_allclose(cv[:, 0], fut[0].numpy(), atol=1e-4)
    hist = np.cumsum(np.ones((4, 21, 2)), 1)  # 1 m per step in x and y: 10 m/s each
    valid = np.ones((4, 21), bool)
    valid[1, 17:20] = False  # a gap before the current step: velocity over the gap
    valid[2, :20] = False  # only the current step: zero velocity
    valid[3, -1] = False  # no current state: zero velocity
    cv = constant_velocity_forecast(hist, valid, 3)
    step = np.array([1.0, 1.0])
    np.testing.assert_allclose(cv[0, 0], hist[0, -1] + step * np.arange(1, 4)[:, None])
    np.testing.assert_allclose(cv[1, 0], cv[0, 0])
    np.testing.assert_allclose(cv[2, 0], np.tile(hist[2, -1], (3, 1)))
    np.testing.assert_allclose(cv[3, 0], np.tile(hist[3, -1], (3, 1)))


def test_bad_predictor_configs():
    with pytest.raises(ConfigError, match="divisible by predictor.num_heads"):
        PredictorConfig(embed_dim=30, num_heads=8)
    with pytest.raises(ConfigError, match="predictor.map_uncertainty"):
        PredictorConfig(map_uncertainty="lrpd-ish")
    with pytest.raises(ConfigError, match="predictor.local_radius"):
        PredictorConfig(local_radius=0.0)
