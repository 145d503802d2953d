"""A predictor that reads the map's uncertainty, checked against known answers: the precision
gate (exact at Σ = 0, the no-map path as Σ → ∞), the sample-based encoding, the per-scene noise
rescaling, and a trained gated predictor whose forecasts move toward the no-map ones as Σ grows
and toward the GT-map ones as Σ shrinks."""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from simbench.data import open_dataset
from simbench.data.exactness import whiten_frame
from simbench.data.generate import generate_dataset
from simbench.data.rescale import RESCALE_KEY, log_uniform_amplitudes, rescale_dataset
from simbench.errors import ConfigError, DataError
from simbench.models.predictor import HiVTPredictor, PredictorConfig, PredictorInput
from simbench.models.predictor.data import gaussian_estimate
from simbench.models.predictor.gate import PARAM_STEP, PrecisionGate, tangent_normal_variances
from simbench.models.predictor.map_features import invariant_features, principal_factor
from simbench.models.predictor.run import PredictorRunConfig, PredictorTrainConfig
from simbench.models.predictor.segments import draw_offsets
from simbench.models.predictor.uncertainty_response import (
    drop_elements,
    forecast_agents,
    mode_matched_distance,
    scale_uncertainty,
    uncertainty_response,
)
from simbench.scenario import resolve_scenario_path, scenario_from_dict
from simbench.train.predictor import predictor_dataset, train_predictor
from tests.test_predictor_model import _scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(**kw) -> PredictorConfig:
    base = dict(embed_dim=16, num_heads=2, temporal_layers=1, global_layers=1, map_rank=4,
                map_embed_dim=16, map_encoder="segments", map_uncertainty="invariant",
                lane_anchor=True, map_gate="precision")  # fmt: skip
    return PredictorConfig(**{**base, **kw})


def _with(inp: PredictorInput, **changes) -> PredictorInput:
    return dataclasses.replace(inp, **changes)


def _anchored(inp: PredictorInput) -> PredictorInput:
    """`inp` with element 0 a centerline every agent's anchor follows (with element 1)."""
    b, a = inp.agent_mask.shape
    anchor = inp.history[:, :, -1:] + torch.linspace(1, 30, 30)[:, None] * torch.tensor([1.0, 0.3])
    lines = torch.full((b, a, 5), -1, dtype=torch.long)
    lines[..., 0], lines[..., 1] = 0, 1
    classes = inp.map_class.clone()
    classes[:, :2] = 3
    return _with(inp, map_class=classes, lane_anchor=anchor,
                 lane_anchor_valid=torch.ones(b, a, dtype=torch.bool),
                 lane_anchor_elements=lines)  # fmt: skip


def _scaled(inp: PredictorInput, s: float, rows=slice(None)) -> PredictorInput:
    cov = inp.map_cov.clone()
    cov[:, rows] *= s
    return _with(inp, map_cov=cov)


@pytest.mark.parametrize("gate", ["precision", "precision-tail"])
def test_gate_is_exact_for_a_certain_map_and_the_no_map_path_for_an_infinitely_unsure_one(gate):
    torch.manual_seed(0)
    gated = HiVTPredictor(_cfg(map_gate=gate)).eval()
    plain = HiVTPredictor(_cfg(map_gate="none")).eval()
    plain.load_state_dict(
        {k: v for k, v in gated.state_dict().items() if not k.startswith("gate.")}
    )
    inp, _ = _scene()
    inp = _anchored(inp)
    certain = _scaled(inp, 0.0)
    no_map = _with(inp, map_mask=torch.zeros_like(inp.map_mask),
                   lane_anchor_valid=torch.zeros_like(inp.lane_anchor_valid))  # fmt: skip
    with torch.no_grad():
        # Σ = 0: the gate is the identity, the network is the ungated one of the same weights
        assert torch.equal(gated(certain).loc, plain(certain).loc)
        # Σ → ∞: the attention returns the no-map token, the anchor fades out
        far = gated(_scaled(inp, 1e10)).loc
        np.testing.assert_allclose(far, gated(no_map).loc, atol=1e-4)
        assert (gated(inp).loc - gated(no_map).loc).abs().max() > 0.1  # the map does matter


@pytest.mark.parametrize("tail", [False, True])
def test_gate_falls_with_every_variance_and_ignores_the_scene_rotation(tail):
    gate = PrecisionGate(tail)
    with torch.no_grad():
        gate.raw_scale.copy_(torch.randn(4, 2) / PARAM_STEP)
    inp, _ = _scene(e=6)
    logs = [gate(inp.map_mean, s * inp.map_cov, inp.map_class) for s in (0.0, 0.5, 1, 10, 1e6)]
    assert torch.equal(logs[0], torch.zeros_like(logs[0]))
    assert all(torch.all(b < a) for a, b in itertools.pairwise(logs))
    assert torch.all(logs[-1] < -5)
    if not tail:  # log g is linear in the scale of Σ
        torch.testing.assert_close(logs[3], 10 * logs[2])
    moved = inp.transformed(0.7, (3.0, -2.0))
    torch.testing.assert_close(gate(moved.map_mean, moved.map_cov, moved.map_class), logs[2])
    # the tangent and normal variances split the trace of each marginal
    v_t, v_n = tangent_normal_variances(inp.map_mean, inp.map_cov)
    trace = inp.map_cov.diagonal(dim1=-2, dim2=-1).sum(-1)
    torch.testing.assert_close(v_t + v_n, trace)


@pytest.mark.parametrize("kw", [{}, {"map_samples": 3}, {"map_gate": "none", "map_samples": 3}])
def test_gated_and_sampled_forecasts_are_invariant_to_scene_motion(kw):
    torch.manual_seed(1)
    model = HiVTPredictor(_cfg(**kw)).eval()
    inp, _ = _scene()
    inp = _anchored(inp)
    moved = inp.transformed(1.1, (20.0, -7.0))
    with torch.no_grad():
        a, b = model(inp), model(moved)
    # the draws rotate with the scene (their law does): the same local forecasts
    torch.testing.assert_close(a.loc, b.loc, atol=2e-3, rtol=1e-3)


def test_draws_have_the_law_of_the_map_and_evaluation_is_deterministic():
    inp, _ = _scene(b=1, e=2, n=4, r=2)
    g = torch.Generator().manual_seed(0)
    low = inp.map_lowrank
    cov = inp.map_cov + torch.einsum("benxr,benyr->benxy", low, low)  # marginals ⪰ L·Lᵀ
    inp = _with(inp, map_cov=cov)
    d = draw_offsets(inp, 20000, g).double()  # (1, E, K, N, 2)
    flat = d[0, 0].reshape(20000, -1)
    emp = flat.T @ flat / len(flat)
    rows = low[0, 0].reshape(-1, 2).double()
    want = rows @ rows.T  # the low-rank part couples the points ...
    blocks = cov[0, 0].double()  # ... and the marginals hold on each point
    for i in range(4):
        want[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] = blocks[i]
    assert (emp - want).abs().max() < 0.06 * want.abs().max()
    torch.manual_seed(3)
    model = HiVTPredictor(_cfg(map_samples=4, map_gate="none")).eval()
    inp, _ = _scene()
    with torch.no_grad():
        assert torch.equal(model(inp).loc, model(inp).loc)
        # with Σ = 0 every draw is the mean: the means-only encoding
        zero = _with(inp, map_cov=torch.zeros_like(inp.map_cov),
                     map_lowrank=torch.zeros_like(inp.map_lowrank))  # fmt: skip
        means = HiVTPredictor(_cfg(map_gate="none")).eval()
        means.load_state_dict(model.state_dict())
        torch.testing.assert_close(model(zero).loc, means(zero).loc, atol=1e-5, rtol=1e-5)


def test_map_dropout_trains_the_no_map_path():
    """In training, whole maps are dropped (elements and anchors) with the configured
    probability: the network's own no-map path, where the gate leads, gets trained too."""
    torch.manual_seed(0)
    model = HiVTPredictor(_cfg(map_dropout=0.5, dropout=0.0)).train()
    inp, _ = _scene(b=64)
    inp = _anchored(inp)
    seen = []
    model.al.register_forward_hook(lambda m, args, out: seen.append(args[2]))
    with torch.no_grad():
        model(inp)
        dropped = ~seen[0][:, 0, 1:].any(-1)  # (B,): no element left to attend to
        assert 16 < int(dropped.sum()) < 48
        model.eval()
        model(inp)
    assert seen[1][:, 0, 1:].any(-1).all()  # never in evaluation


def test_scale_free_features_leave_the_response_to_sigma_to_the_gate():
    """With map_uncertainty = "correlations" the tokens read only the scale-free invariant
    features: without a gate, Σ × s changes nothing; with one, the forecasts move."""
    inp, _ = _scene()
    cov = inp.map_cov
    inv = torch.rand(*inp.map_mean.shape[:3], 6)
    inp = _with(inp, map_invariant=inv)
    louder = _with(inp, map_cov=100 * cov, map_invariant=inv * torch.tensor([10.0] * 2 + [1.0] * 4))
    torch.manual_seed(0)
    plain = HiVTPredictor(_cfg(map_gate="none", map_uncertainty="correlations")).eval()
    gated = HiVTPredictor(_cfg(map_uncertainty="correlations")).eval()
    with torch.no_grad():
        assert torch.equal(plain(inp).loc, plain(louder).loc)
        assert (gated(inp).loc - gated(louder).loc).abs().max() > 1e-2
    with pytest.raises(ConfigError, match="does not work with"):
        PredictorConfig(map_uncertainty="correlations")


def test_config_switches_are_validated():
    with pytest.raises(ConfigError, match="predictor.map_gate"):
        _cfg(map_gate="soft")
    with pytest.raises(ConfigError, match="predictor.map_dropout"):
        _cfg(map_dropout=1.0)
    with pytest.raises(ConfigError, match="predictor.map_samples"):
        _cfg(map_samples=-1)
    with pytest.raises(ConfigError, match="map_samples = 2 needs predictor.map_encoder"):
        PredictorConfig(map_samples=2)
    assert not any(k.startswith("gate.") for k in HiVTPredictor(PredictorConfig()).state_dict())


def test_principal_factor_and_exact_scaling_of_the_features():
    rng = np.random.default_rng(0)
    root = rng.normal(size=(3, 12, 12))
    cov = root @ root.transpose(0, 2, 1) + 0.1 * np.eye(12)
    f = principal_factor(cov, 4).reshape(3, 12, 4).astype(np.float64)
    resid = cov - f @ f.transpose(0, 2, 1)
    assert np.linalg.eigvalsh(resid).min() > -1e-4  # Σ − F·Fᵀ ⪰ 0
    low_rank = root[:, :, :3] @ root[:, :, :3].transpose(0, 2, 1)
    g = principal_factor(low_rank, 3).reshape(3, 12, 3).astype(np.float64)
    np.testing.assert_allclose(g @ g.transpose(0, 2, 1), low_rank, atol=1e-4)
    mean = np.cumsum(rng.normal(size=(3, 6, 2)), 1)
    est = gaussian_estimate(np.zeros(3, np.int64), mean, cov, np.ones(3))
    for s in (0.01, 7.0):
        got = scale_uncertainty(est, s)
        want = gaussian_estimate(np.zeros(3, np.int64), mean, s * cov, np.ones(3))
        np.testing.assert_allclose(got.point_cov, want.point_cov, rtol=1e-5)
        np.testing.assert_allclose(got.invariant, want.invariant, rtol=1e-4, atol=1e-5)
    one = scale_uncertainty(est, 100.0, [1])
    np.testing.assert_allclose(one.point_cov[[0, 2]], est.point_cov[[0, 2]])
    assert len(drop_elements(est, [1]).classes) == 2
    np.testing.assert_allclose(invariant_features(mean, cov), est.invariant)


def test_mode_matched_distance():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 6, 30, 2))
    q = p[:, rng.permutation(6)]
    np.testing.assert_allclose(mode_matched_distance(p, q), 0.0, atol=1e-12)
    shifted = q + np.array([3.0, 4.0])
    np.testing.assert_allclose(mode_matched_distance(p, shifted), 5.0)
    swap = p.copy()
    swap[:, 0, :, 0] += 10.0  # one mode off by 10 m: 10/6 m on average, whatever the order
    np.testing.assert_allclose(mode_matched_distance(p, swap[:, ::-1]), 10.0 / 6)
    with pytest.raises(DataError):
        mode_matched_distance(p, p[:, :5])


# --- per-scene noise ------------------------------------------------------------------------
def _varied_scenario():
    """The built-in `varied` scenario (its noise law drawn per scene), small: two road blocks,
    10 short scenes, on a patch that covers the 3 s future (as Table II(a)'s)."""
    data = tomllib.loads(Path(resolve_scenario_path("varied")).read_text())
    data.update(name="tiny-varied", seed=3)
    data["road"]["procedural"] = {"num_blocks": 2}
    data["traffic"]["sumo"] = {"duration_s": 16.0, "warmup_s": 10.0, "insertion_rate": 2.0}
    data["patch"]["bev"] = {"x_min": -30.0, "x_max": 70.0, "y_min": -35.0, "y_max": 35.0}
    data["dataset"].update(scenes=10, scenes_per_shard=5)
    return scenario_from_dict(data)


@pytest.fixture(scope="module")
def varied(tmp_path_factory) -> dict[str, Path]:
    """A small `varied` dataset, and a copy whose observation noise is further scaled per
    scene by a log-uniform amplitude in [0.3, 4] (`rescale`)."""
    root = tmp_path_factory.mktemp("varied")
    generate_dataset(_varied_scenario(), root / "data", progress=False)
    amps = log_uniform_amplitudes(10, 0.3, 4.0, np.random.default_rng(0))
    rescale_dataset(root / "data", root / "rescaled", amps)
    return {"data": root / "data", "rescaled": root / "rescaled", "amps": amps}


def test_rescaled_noise_is_exact_per_scene(varied):
    src, dst = open_dataset(varied["data"]), open_dataset(varied["rescaled"])
    assert dst.config[RESCALE_KEY]["amplitudes"] == pytest.approx(list(varied["amps"]))
    assert len(src) == len(dst)
    for i in range(0, len(src), 7):
        a, b = src[i], dst[i]
        amp = varied["amps"][a.scene_index]
        gt = a.gt_points[a.obs_gt_index]
        np.testing.assert_allclose(b.obs_points - gt, amp * (a.obs_points - gt), atol=1e-9)
        np.testing.assert_allclose(b.obs_cov, amp**2 * a.obs_cov, rtol=1e-12)
        np.testing.assert_allclose(b.obs_law[:, 0], amp * a.obs_law[:, 0])  # the drawn law
        # the whitened residuals are unchanged: the exactness contract holds on the copy
        np.testing.assert_allclose(whiten_frame(b)[0], whiten_frame(a)[0], atol=1e-6)
    root = varied["rescaled"].parent
    with pytest.raises(DataError, match="already rescaled"):
        rescale_dataset(varied["rescaled"], root / "again", varied["amps"])
    with pytest.raises(ConfigError, match="need 10 positive amplitudes"):
        rescale_dataset(varied["data"], root / "bad", [1.0])


@pytest.fixture(scope="module")
def trained(varied, tmp_path_factory):
    """A tiny gated predictor (scale-free features, map dropout) trained for a few epochs on
    the `varied` observation with its Σ_true."""
    model = _cfg(embed_dim=32, num_heads=4, map_embed_dim=32, map_rank=6,
                 map_uncertainty="correlations", map_dropout=0.1)  # fmt: skip
    cfg = PredictorRunConfig(
        model=model,
        train=PredictorTrainConfig(epochs=4, batch_size=8, warmup_steps=10, num_threads=1),
    )
    out = tmp_path_factory.mktemp("gate-run")
    train_predictor(cfg, varied["data"], "observation", out)
    from simbench.models.predictor.run import load_predictor

    model, cfg, _ = load_predictor(out)
    obs = predictor_dataset(cfg, varied["data"], "observation").items
    gt = predictor_dataset(cfg, varied["data"], "gt").items
    return model, cfg, obs, gt


def test_trained_gate_moves_toward_no_map_as_sigma_grows_and_toward_gt_as_it_shrinks(trained):
    model, cfg, obs, gt = trained
    res = uncertainty_response(model, cfg.model, obs, gt)
    rows = res["per_scale"]
    to_none = [rows[s]["to_no_map"] for s in ("1", "10", "100")]
    to_gt = [rows[s]["to_gt_map"] for s in ("0.01", "0.1", "1")]
    table = {s: (round(r["to_no_map"], 4), round(r["to_gt_map"], 4)) for s, r in rows.items()}
    assert to_none[0] > to_none[1] > to_none[2], table
    assert to_none[2] < 0.5 * to_none[0], table  # ×100 goes most of the way to no map
    # toward the GT map as Σ shrinks; below ×0.1 the gates are ≈ 1 and the response saturates
    assert to_gt[1] < to_gt[2] and to_gt[0] <= to_gt[1] + 1e-3 * to_gt[2], table
    assert res["agents"] > 100 and res["references"]["no_map"] == "self"


def test_an_element_made_very_uncertain_loses_its_influence(trained):
    """Σ of one element × 1e4 gives the forecasts without that element (a non-centerline
    element: removing a centerline also reroutes the lane anchor, gating it fades it out)."""
    model, cfg, obs, _ = trained
    picks = []
    for i in range(0, len(obs), 5):
        sample, est = obs[i]
        rows = np.flatnonzero(est.classes != 3)
        if len(rows):
            near = np.linalg.norm(est.mean[rows] - sample.history[sample.ego_index, -1], axis=-1)
            picks.append((i, int(rows[near.min(1).argmin()])))  # the element nearest the ego
    base = [obs[i] for i, _ in picks]
    unsure = [(s, scale_uncertainty(m, 1e4, [e])) for (s, m), (_, e) in zip(base, picks)]
    dropped = [(s, drop_elements(m, [e])) for (s, m), (_, e) in zip(base, picks)]
    f_base, f_unsure, f_drop = (
        forecast_agents(model, cfg.model, x) for x in (base, unsure, dropped)
    )
    influence = np.abs(f_base.modes - f_drop.modes).max()
    residual = np.abs(f_unsure.modes - f_drop.modes).max()
    assert influence > 1e-3, influence  # the element did matter
    assert residual < 0.05 * influence, (residual, influence)
