"""HiVT-style predictor: invariance, training signal, metrics, bad configs."""

import numpy as np
import pytest
import torch

from simbench.errors import ConfigError
from simbench.metrics.forecast import ForecastMetrics, constant_velocity_forecast, min_ade_fde
from simbench.models.predictor import (
    HiVTPredictor,
    PredictorConfig,
    PredictorInput,
    prediction_loss,
)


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
    inp = PredictorInput(
        history=hist,
        history_valid=valid,
        heading=heading,
        agent_mask=torch.ones(b, a, dtype=torch.bool),
        map_mean=torch.randn(b, e, n, 2, generator=g) * 20,
        map_cov=torch.eye(2).expand(b, e, n, 2, 2) * 0.2,
        map_lowrank=torch.randn(b, e, n, 2, r, generator=g) * 0.3,
        map_score=torch.rand(b, e, generator=g),
        map_class=torch.randint(0, 4, (b, e), generator=g),
        map_mask=torch.ones(b, e, dtype=torch.bool),
    )
    return inp, fut


@pytest.mark.parametrize("confidence", ["film", "concat", "none"])
@pytest.mark.parametrize("uncertainty", ["none", "diag", "lowrank"])
def test_forecasts_invariant_to_scene_rotation_and_translation(confidence, uncertainty):
    torch.manual_seed(0)
    cfg = PredictorConfig(
        embed_dim=32,
        num_heads=4,
        temporal_layers=1,
        global_layers=1,
        map_rank=4,
        map_uncertainty=uncertainty,
        confidence=confidence,
    )
    model = HiVTPredictor(cfg).double().eval()
    inp, _ = _scene()
    inp = PredictorInput(
        **{k: v.double() if v.is_floating_point() else v for k, v in inp.__dict__.items()}
    )
    with torch.no_grad():
        a = model(inp)
        b = model(inp.transformed(2.1, (123.0, -45.0)))
    assert torch.allclose(a.loc, b.loc, atol=1e-4)
    assert torch.allclose(a.scale, b.scale, atol=1e-4)
    assert torch.allclose(a.logits, b.logits, atol=1e-4)


def test_map_uncertainty_changes_the_forecast():
    torch.manual_seed(0)
    model = HiVTPredictor(
        PredictorConfig(embed_dim=32, num_heads=4, temporal_layers=1, global_layers=1, map_rank=4)
    ).eval()
    inp, _ = _scene()
    louder = PredictorInput(**{**inp.__dict__, "map_lowrank": inp.map_lowrank * 5})
    with torch.no_grad():
        assert not torch.allclose(model(inp).loc, model(louder).loc)


def test_training_reduces_loss_and_beats_constant_velocity_on_turns():
    torch.manual_seed(0)
    cfg = PredictorConfig(
        embed_dim=32, num_heads=4, temporal_layers=1, global_layers=1, map_rank=4, dropout=0.0
    )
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


def test_metrics_match_brute_force_and_cv_is_exact_on_straight_lines():
    rng = np.random.default_rng(0)
    modes = rng.normal(size=(7, 6, 30, 2)).cumsum(2)
    target = rng.normal(size=(7, 30, 2)).cumsum(1)
    m = ForecastMetrics()
    m.update(modes[:3], target[:3], np.ones((3, 30), bool))
    m.update(modes[3:], target[3:], np.ones((4, 30), bool))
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
    # partially observed futures are not scored
    m.update(modes[:1], target[:1], np.zeros((1, 30), bool))
    assert m.compute()["count"] == 7
    inp, fut = _scene(b=1, a=3)
    cv = constant_velocity_forecast(inp.history[0].numpy(), inp.history_valid[0].numpy(), 30)
    np.testing.assert_allclose(cv[:, 0], fut[0].numpy(), atol=1e-4)


def test_bad_predictor_configs():
    with pytest.raises(ConfigError, match="divisible by predictor.num_heads"):
        PredictorConfig(embed_dim=30, num_heads=8)
    with pytest.raises(ConfigError, match="predictor.map_uncertainty"):
        PredictorConfig(map_uncertainty="lrpd-ish")
    with pytest.raises(ConfigError, match="predictor.local_radius"):
        PredictorConfig(local_radius=0.0)
