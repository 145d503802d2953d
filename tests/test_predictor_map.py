"""The map side of the predictor: invariant covariance features, the lane-segment encoder,
oracle and perturbed maps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simbench.data.map_estimate import MapEstimate
from simbench.errors import ConfigError
from simbench.models.predictor import HiVTPredictor, PredictorConfig, PredictorInput
from simbench.models.predictor.data import AgentSample, PredictorDataset
from simbench.models.predictor.map_features import (
    INVARIANT_DIM,
    diagonal_only,
    invariant_features,
    invariant_features_lowrank,
)
from simbench.models.predictor.perturb import perturb_maps
from tests.test_predictor_model import _double, _scene

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _line(n: int = 12, angle: float = 0.4) -> np.ndarray:
    s = np.linspace(0.0, 30.0, n)
    return np.stack([s * np.cos(angle) + 3.0, s * np.sin(angle) - 2.0], -1)[None]


def _rot(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def test_invariant_features_ignore_the_factor_gauge_and_scene_rotation():
    rng = np.random.default_rng(0)
    n, r = 12, 4
    mean = _line(n)
    factor = rng.normal(size=(2 * n, r)) * 0.3
    q, _ = np.linalg.qr(rng.normal(size=(r, r)))
    d = np.diag(rng.uniform(0.01, 0.05, 2 * n))
    a = invariant_features(mean, (d + factor @ factor.T)[None])
    b = invariant_features(mean, (d + (factor @ q) @ (factor @ q).T)[None])
    np.testing.assert_allclose(a, b, atol=1e-5)
    # rotating the scene rotates means and covariance; the features do not move
    rot = np.kron(np.eye(n), _rot(1.3))
    moved = mean @ _rot(1.3).T + np.array([50.0, -7.0])
    c = invariant_features(moved, (rot @ (d + factor @ factor.T) @ rot.T)[None])
    np.testing.assert_allclose(a, c, atol=1e-5)
    assert a.shape == (1, n, INVARIANT_DIM) and np.abs(a).max() > 0.05


def test_invariant_features_of_known_structures():
    n = 10
    mean = _line(n, angle=0.0)  # along x: tangent x, normal y
    assert not invariant_features(mean, np.zeros((1, 2 * n, 2 * n))).any()  # a certain map
    iid = invariant_features(mean, 0.04 * np.eye(2 * n)[None])[0]
    np.testing.assert_allclose(iid[:, :2], 0.2, atol=1e-6)  # s_t, s_n
    np.testing.assert_allclose(iid[:, 2:], 0.0, atol=1e-6)  # no correlation anywhere
    rigid = np.zeros((2 * n, 1))
    rigid[1::2] = 0.5  # every point moved together along the normal (y)
    feats = invariant_features(mean, (rigid @ rigid.T + 1e-6 * np.eye(2 * n))[None])[0]
    np.testing.assert_allclose(feats[:, 3], 1.0, atol=1e-3)  # ρ_nn(1)
    np.testing.assert_allclose(feats[:, 5], 1.0, atol=1e-3)  # ρ_nn(5)
    np.testing.assert_allclose(feats[:, 4], 0.0, atol=1e-6)  # no tangent correlation
    full = rigid @ rigid.T + 0.01 * np.eye(2 * n)
    assert np.allclose(np.diag(diagonal_only(full[None])[0]), np.diag(full))
    assert not invariant_features(mean, diagonal_only(full[None]))[0][:, 3:].any()


@pytest.mark.parametrize(("e", "n", "r"), [(6, 20, 16), (3, 1, 2), (4, 6, 3), (0, 20, 4)])
def test_invariant_features_from_factor_rows_equal_the_dense_ones(e, n, r):
    """The env's path (2 × 2 blocks from the rows of L, no 2N × 2N matrix) against the dense
    Σ = diag(D) + L·Lᵀ, including polylines shorter than the lag of 5 (partners wrap back)."""
    rng = np.random.default_rng(n)
    mean = np.cumsum(rng.normal(size=(e, n, 2)), 1)
    rows = rng.normal(size=(e, n, 2, r)) * 0.3
    d = rng.uniform(0.0, 0.1, size=(e, n, 2))
    flat = rows.reshape(e, 2 * n, r)
    dense = flat @ flat.transpose(0, 2, 1) + d.reshape(e, 2 * n)[:, :, None] * np.eye(2 * n)
    expected = invariant_features(mean, dense)
    got = invariant_features_lowrank(mean, rows, d)
    assert got.shape == expected.shape == (e, n, INVARIANT_DIM)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)


def _segments(**kw) -> PredictorConfig:
    base = dict(embed_dim=32, num_heads=4, temporal_layers=2, global_layers=1, map_rank=4)
    return PredictorConfig(**{**base, "map_encoder": "segments", **kw})


def _with_invariant(inp: PredictorInput, seed: int = 1) -> PredictorInput:
    g = torch.Generator().manual_seed(seed)
    inv = torch.rand(*inp.map_mean.shape[:3], INVARIANT_DIM, generator=g, dtype=inp.map_mean.dtype)
    return PredictorInput(**{**inp.__dict__, "map_invariant": inv})


@pytest.mark.parametrize("uncertainty", ["none", "invariant"])
def test_segment_encoder_forecasts_invariant_to_scene_motion(uncertainty):
    torch.manual_seed(0)
    model = HiVTPredictor(_segments(map_uncertainty=uncertainty)).double().eval()
    inp = _with_invariant(_double(_scene()[0]))
    with torch.no_grad():
        a = model(inp)
        b = model(inp.transformed(2.1, (123.0, -45.0)))
    assert torch.allclose(a.loc, b.loc, atol=1e-4)
    assert torch.allclose(a.logits, b.logits, atol=1e-4)


def test_segment_encoder_reads_direction_and_uncertainty_features():
    torch.manual_seed(0)
    model = HiVTPredictor(_segments(map_uncertainty="invariant")).eval()
    inp = _with_invariant(_scene()[0])
    reversed_map = PredictorInput(**{**inp.__dict__, "map_mean": inp.map_mean.flip(2)})
    quiet = PredictorInput(**{**inp.__dict__, "map_invariant": None})
    with torch.no_grad():
        base = model(inp).loc
        assert not torch.allclose(base, model(reversed_map).loc, atol=1e-5)  # order matters
        assert not torch.allclose(base, model(quiet).loc, atol=1e-5)
    blind = HiVTPredictor(_segments(map_uncertainty="none")).eval()
    with torch.no_grad():  # without invariant features the features are not read at all
        assert torch.equal(blind(inp).loc, blind(quiet).loc)


def test_segment_encoder_rejects_frame_dependent_uncertainty():
    with pytest.raises(ConfigError, match="map_encoder"):
        _segments(map_uncertainty="lowrank")
    with pytest.raises(ConfigError, match="map_encoder"):
        PredictorConfig(map_uncertainty="invariant")  # the pooled encoder cannot read it
    with pytest.raises(ConfigError, match="map_encoder"):
        PredictorConfig(map_encoder="graph")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from simbench.data.generate import generate_dataset
    from tests.test_data_sources import tiny_scenario

    root = tmp_path_factory.mktemp("predmap")
    generate_dataset(tiny_scenario(scenes=2, duration_s=8.0), root / "data", progress=False)
    return root / "data"


def _items(data, maps: str) -> PredictorDataset:
    return PredictorDataset(data, maps, 4, 20, 30, invariant=True)


def test_builtin_maps_and_perturbations(dataset):
    from simbench.data import open_dataset

    ds = open_dataset(dataset)
    kf = ds[0]
    none, gt = _items(dataset, "none"), _items(dataset, "gt")
    obs, diag = _items(dataset, "observation"), _items(dataset, "observation-diag")
    assert all(len(m.classes) == 0 for _, m in none.items)
    est = obs.items[0][1]
    np.testing.assert_allclose(est.mean, kf.obs_points, atol=1e-5)
    first = kf.obs_cov[0]
    np.testing.assert_allclose(est.point_cov[0, 3], first[6:8, 6:8], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(diag.items[0][1].mean, est.mean)
    assert np.abs(est.invariant[..., 3]).max() > 0.1  # Σ_true is correlated along the line
    assert not diag.items[0][1].invariant[..., 3:].any()  # diag Σ_true: no correlation
    assert isinstance(gt.items[0][0], AgentSample) and gt.items[0][0].turn is not None

    before = [m.mean.copy() for _, m in gt.items]
    perturb_maps(gt, shift=3.5)
    np.testing.assert_allclose(gt.items[0][1].mean[..., 1], before[0][..., 1] + 3.5, atol=1e-5)
    np.testing.assert_allclose(gt.items[0][1].mean[..., 0], before[0][..., 0])
    wrong = _items(dataset, "gt")
    scenes = [s.frame_id.split("-")[0] for s, _ in wrong.items]
    perturb_maps(wrong, wrong=True)
    for i, (_, m) in enumerate(wrong.items):
        j = next(
            k for k, b in enumerate(before) if b.shape == m.mean.shape and np.array_equal(b, m.mean)
        )
        assert scenes[j] != scenes[i]


def test_empty_map_estimate():
    est = MapEstimate.empty(20)
    assert est.mean.shape == (0, 20, 2) and est.invariant is None


def test_lane_anchor_follows_the_lane_at_the_agent_speed():
    from simbench.models.predictor.anchors import lane_anchor

    s = np.linspace(0.0, 40.0, 20)
    straight = np.stack([s, np.full_like(s, 0.5)], -1)  # a centerline 0.5 m to the left
    u = np.linspace(0.0, 30.0, 20)  # then a lane bearing 30° to the left
    bend = np.stack([40.0 + u * np.cos(0.52), 0.5 + u * np.sin(0.52)], -1)
    lines = np.stack([straight, bend])
    classes = np.array([3, 3])
    path = lane_anchor(lines, classes, np.array([1.0, 0.0]), 0.0, 10.0, 30)
    assert path is not None and path.shape == (30, 2)
    np.testing.assert_allclose(path[9], [11.0, 0.5], atol=1e-6)  # 1 s at 10 m/s along it
    far = lane_anchor(lines, classes, np.array([1.0, 0.0]), 0.0, 20.0, 30)
    assert far is not None and far[-1, 1] > 5.0  # 60 m along: past the straight, into the bend
    # the lane reversed gives the same anchor (lines are undirected); no lane, no anchor
    rev = lane_anchor(lines[:, ::-1], classes, np.array([1.0, 0.0]), 0.0, 10.0, 30)
    np.testing.assert_allclose(path, rev, atol=1e-6)
    assert (
        lane_anchor(lines + np.array([0.0, 6.0]), classes, np.array([1.0, 0.0]), 0.0, 10.0, 30)
        is None
    )
    assert lane_anchor(lines, np.array([0, 2]), np.array([1.0, 0.0]), 0.0, 10.0, 30) is None


def test_lane_anchor_takes_the_aligned_branch_and_batches_agree():
    from simbench.models.predictor.anchors import batch_anchors, lane_anchor

    s = np.linspace(0.0, 20.0, 11)
    u = np.linspace(0.0, 20.0, 11)
    lines = np.stack(
        [
            np.stack([s, np.zeros_like(s)], -1),  # the lane, ending at x = 20
            np.stack([20.0 + u * np.cos(1.2), u * np.sin(1.2)], -1),  # a branch turning 69°
            np.stack([20.0 + u * np.cos(-0.2), u * np.sin(-0.2)], -1),  # one bearing 11° right
            np.stack([20.0 + u, 3.0 + 0 * u], -1)[::-1],  # a reversed line 3 m off the end
        ]
    )
    classes = np.full(4, 3)
    path = lane_anchor(lines, classes, np.array([2.0, 0.2]), 0.0, 10.0, 30)
    assert path is not None
    # 3 s at 10 m/s: 18 m on the lane, then 12 m on the branch bearing right (within 45°)
    np.testing.assert_allclose(
        path[-1], [20.0 + 12.0 * np.cos(-0.2), 12.0 * np.sin(-0.2)], atol=1e-6
    )
    # a repeated point changes nothing
    dup = lines.copy()
    dup[0, 5] = dup[0, 4]
    np.testing.assert_allclose(
        lane_anchor(dup, classes, np.array([2.0, 0.2]), 0.0, 10.0, 30), path, atol=1e-9
    )
    # the batch of agents gives each agent its own anchor; an invalid agent gets none
    history = np.zeros((3, 10, 2), np.float32)
    history[:, :, 0] = np.arange(10) * 0.5 - 2.5 + np.array([[2.0], [5.0], [0.0]])
    history[2, :, 1] = 30.0  # far from every lane
    valid = np.ones((3, 10), bool)
    heading = np.zeros(3, np.float32)
    out, ok = batch_anchors(history, valid, heading, lines, classes, 30)
    np.testing.assert_array_equal(ok, [True, True, False])
    for i in range(2):
        want = lane_anchor(lines, classes, history[i, -1], 0.0, 5.0, 30)
        np.testing.assert_array_equal(out[i], want.astype(np.float32))
    valid[1, -1] = False
    assert not batch_anchors(history, valid, heading, lines, classes, 30)[1][1]


def test_anchored_model_is_invariant_and_follows_its_anchor():
    torch.manual_seed(0)
    model = HiVTPredictor(_segments(lane_anchor=True, map_uncertainty="none")).double().eval()
    inp, fut = _scene()
    inp = _double(inp)
    anchor = fut.double()[..., :30, :] + 0.0
    inp = PredictorInput(
        **{
            **inp.__dict__,
            "lane_anchor": anchor,
            "lane_anchor_valid": torch.ones(anchor.shape[:2], dtype=torch.bool),
        }
    )
    with torch.no_grad():
        a = model(inp)
        b = model(inp.transformed(0.7, (-30.0, 12.0)))
        without = model(PredictorInput(**{**inp.__dict__, "lane_anchor": None}))
    assert torch.allclose(a.loc, b.loc, atol=1e-4)
    assert not torch.allclose(a.loc, without.loc, atol=1e-3)


def test_env_forecaster_feeds_anchors_and_invariant_features(tmp_path, monkeypatch):
    """A segment predictor with anchors and invariant features drives the env's forecaster on
    the observation with its LRPD covariance, and reads both."""
    import gymnasium as gym

    import simbench.env  # noqa: F401
    from simbench.env.perception.forecasters import PredictorForecaster
    from simbench.models.predictor.run import PredictorRunConfig, write_untrained_run
    from tests.test_env_models import SMALL

    model_cfg = _segments(map_uncertainty="invariant", lane_anchor=True, num_modes=2)
    cfg = PredictorRunConfig(model=model_cfg)
    write_untrained_run(cfg, tmp_path)
    seen: dict[str, object] = {}
    original = PredictorForecaster._extras

    def spy(self, *args):
        out = original(self, *args)
        seen.update(out)
        return out

    monkeypatch.setattr(PredictorForecaster, "_extras", spy)
    env = gym.make(
        "simbench/ClosedLoop-v0",
        config={
            **SMALL,
            "map_estimator": "observation",
            "map_uncertainty": "full",
            "forecaster": "predictor",
            "predictor_run": str(tmp_path),
        },
    )
    obs, _ = env.reset(seed=0)
    for _ in range(2):
        obs, *_ = env.step(np.zeros(2))
    env.close()
    assert {"map_invariant", "lane_anchor", "lane_anchor_valid"} <= set(seen)
    assert torch.isfinite(seen["map_invariant"]).all() and seen["map_invariant"].abs().max() > 0
    a = obs["agent_mask"] > 0
    assert np.isfinite(obs["forecast_loc"][a]).all()


def test_current_speeds_use_the_last_valid_steps():
    from simbench.models.predictor.anchors import current_speeds

    history = np.zeros((3, 10, 2))
    history[:, :, 0] = np.arange(10) * 0.5  # 5 m/s along x
    history[1, 7:, 0] = 100.0  # agent 1's last three steps are invalid below
    valid = np.ones((3, 10), bool)
    valid[1, 7:] = False
    valid[1, 2] = False  # a gap further back
    valid[2, :9] = False  # agent 2: one valid step only
    speeds = current_speeds(history, valid, np.array([0, 1, 2]), 0.1, 5)
    # agent 0: steps 4..9; agent 1: its last six valid steps 0, 1, 3, 4, 5, 6 — 0 to 6
    np.testing.assert_allclose(speeds, [5.0, 5.0, 0.0])
    history[1, 0, 0] = -1.0  # the oldest step the window reaches: (3.0 + 1.0) m over 0.6 s
    assert current_speeds(history, valid, np.array([1]), 0.1, 5)[0] == pytest.approx(4.0 / 0.6)
    assert current_speeds(history, valid, np.array([1]), 0.1, 2)[0] == pytest.approx(5.0)
