"""Varied sensor conditions ([noise.vary]) and the sensor's cue channel ([noise.cue]): config
errors, the drawn laws, exactness per element under the drawn law, the cue, determinism and
the dataset round trip, and the mapper's raster channels following the data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

from simbench.cli import main
from simbench.config import from_dict, to_dict
from simbench.data import open_dataset
from simbench.data.generate import generate_dataset
from simbench.data.torch_dataset import collate_keyframes
from simbench.errors import ConfigError, DataError
from simbench.models.mapper.config import ModelConfig, follow_raster_channels, load_mapper_config
from simbench.models.mapper.model import Mapper
from simbench.perception import Corruptor, NoiseConfig, rasterize
from simbench.perception.law import AMPLITUDE, LENGTH_SCALE, MISS_PROB0, WHITE_SIGMA, draw_laws
from simbench.perception.raster import CUE_CHANNEL, NUM_CHANNELS
from simbench.scenario import load_scenario
from tests.test_corruptor import BEV, PATCHES, ROAD, N, assert_standard_normal, merged_patch, whiten
from tests.test_corruptor import config as noise_config
from tests.test_data_sources import PLUGIN, tiny_scenario
from tests.test_generate import assert_one_line_error, dataset_bytes
from tests.test_mapper_synth import write_synthetic_dataset
from tests.test_mapper_train import CONFIG

ALONG = {"length_scale": 10.0, "sigma_normal1": 0.008, "sigma_tangent1": 0.004}
VARY = {
    "enabled": True,
    "per": "element",
    "amplitude_log_sigma": 0.6,
    "length_scale": [1.0, 30.0],
    "length_scale_law": "log-uniform",
    "length_scale_zero": 0.2,
    "white_sigma": [0.03, 0.06],
}


def varied(per: str = "element", **tables: dict) -> NoiseConfig:
    return noise_config(
        white={"sigma": 0.03}, along_line=ALONG, vary={**VARY, "per": per}, **tables
    )


# --- configuration --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("tables", "message"),
    [
        ({"vary": {"per": "frame"}}, r"noise\.vary\.per = 'frame' is not one of"),
        ({"vary": {"amplitude_log_sigma": -1.0}}, r"noise\.vary\.amplitude_log_sigma = -1\.0"),
        ({"vary": {"amplitude_min": 2.0}}, r"noise\.vary\.amplitude_median = 1 must lie in"),
        ({"vary": {"amplitude_max": 0.0}}, r"noise\.vary\.amplitude_max = 0\.0 is out of range"),
        ({"vary": {"length_scale": [30.0, 0.0]}}, r"noise\.vary\.length_scale = \[30, 0\]"),
        ({"vary": {"length_scale": [-1.0, 3.0]}}, r"noise\.vary\.length_scale\[0\] = -1\.0"),
        ({"vary": {"length_scale": [0.0, 3.0, 5.0]}}, r"noise\.vary\.length_scale must have 2"),
        ({"vary": {"length_scale": ["a", 3.0]}}, r"noise\.vary\.length_scale\[0\] must be a"),
        (
            {"vary": {"length_scale": [0.0, 30.0], "length_scale_law": "log-uniform"}},
            r"noise\.vary\.length_scale = \[0, 30\] needs low > 0",
        ),
        ({"vary": {"length_scale_law": "normal"}}, r"noise\.vary\.length_scale_law = 'normal'"),
        ({"vary": {"length_scale_zero": 1.5}}, r"noise\.vary\.length_scale_zero = 1\.5"),
        ({"vary": {"white_sigma": [0.1, 0.05]}}, r"noise\.vary\.white_sigma = \[0\.1, 0\.05\]"),
        ({"vary": {"miss_prob0": [0.0, 2.0]}}, r"noise\.vary\.miss_prob0\[1\] = 2\.0"),
        ({"vary": {"lengthscale": [0.0, 3.0]}}, r"unknown key 'lengthscale' in \[noise\.vary\]"),
        (
            {"vary": {"enabled": True, "white_sigma": [0.0, 0.1]}, "white": {"enabled": False}},
            r"noise\.vary\.white_sigma varies the white noise, which is off",
        ),
        (
            {"vary": {"enabled": True}, "along_line": {"enabled": False}},
            r"noise\.vary\.amplitude_\* scales the along-line noise",
        ),
        (
            {
                "vary": {"enabled": True, "amplitude_log_sigma": 0.0, "length_scale_zero": 0.5},
                "along_line": {"enabled": False},
            },
            r"noise\.vary\.length_scale varies ℓ of the along-line noise",
        ),
        ({"cue": {"reference_sigma": 0.0}}, r"noise\.cue\.reference_sigma = 0\.0"),
        ({"cue": {"enable": True}}, r"unknown key 'enable' in \[noise\.cue\]"),
    ],
)
def test_bad_vary_and_cue_config_names_the_key(tables: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        from_dict(NoiseConfig, tables, "noise")


def test_disabled_tables_stay_out_of_the_resolved_config() -> None:
    """Datasets made before [noise.vary] / [noise.cue] keep their fingerprint."""
    plain = to_dict(NoiseConfig())
    assert "vary" not in plain and "cue" not in plain
    cfg = from_dict(NoiseConfig, load_scenario("varied").noise, "noise")
    resolved = to_dict(cfg)
    assert resolved["vary"]["enabled"] and resolved["cue"]["enabled"]
    assert resolved["vary"]["length_scale"] == [1.0, 30.0]
    assert from_dict(NoiseConfig, resolved, "noise") == cfg


def test_drawn_laws_follow_their_distributions() -> None:
    cfg = varied()
    law = draw_laws(cfg, np.random.default_rng(0).random((40_000, 5)))
    amp, ell, white = law[:, AMPLITUDE], law[:, LENGTH_SCALE], law[:, WHITE_SIGMA]
    # log(amplitude): N(log 1, 0.6²) truncated to [ln ½, ln 3].
    law_of_log = stats.truncnorm(np.log(0.5) / 0.6, np.log(3.0) / 0.6, scale=0.6)
    assert amp.min() >= 0.5 and amp.max() <= 3.0
    assert stats.kstest(np.log(amp), law_of_log.cdf).pvalue > 0.01
    assert abs((ell == 0.0).mean() - 0.2) < 0.01
    pos = np.log(ell[ell > 0])
    assert pos.min() >= 0.0 and pos.max() <= np.log(30.0)
    assert abs(np.median(pos) - 0.5 * np.log(30.0)) < 0.05  # log-uniform over [1, 30] m
    assert white.min() >= 0.03 and white.max() <= 0.06
    assert (law[:, MISS_PROB0] == 0.0).all()  # not varied: the scenario's


# --- exactness under the drawn law ----------------------------------------------------------
def test_whitened_residuals_are_standard_normal_per_element_law() -> None:
    """A fresh scene every frame (new laws), ~350 elements of different laws each: the
    residuals whitened by each element's Σ_true are N(0, I)."""
    patch = merged_patch(PATCHES)
    corruptor = Corruptor(varied(), N, BEV)
    rng = np.random.default_rng(21)
    w, laws = [], []
    while sum(len(x) for x in w) < 12_000:
        corruptor.reset(rng)
        obs = corruptor.corrupt(patch, rng)
        w.append(whiten(obs, patch))
        laws.append(obs.law)
    laws = np.concatenate(laws)
    assert (laws[:, LENGTH_SCALE] == 0.0).any() and np.ptp(laws[:, AMPLITUDE]) > 1.5
    w = np.concatenate(w)
    assert_standard_normal(w, mean_tol=4 / np.sqrt(len(w)), cov_tol=0.05)


@pytest.mark.parametrize("per", ["scene", "element"])
def test_sigma_true_is_the_covariance_of_the_drawn_law(per: str) -> None:
    """Σ_true of each element equals that of a fixed noise model with its drawn parameters."""
    corruptor = Corruptor(varied(per), N, BEV)
    rng = np.random.default_rng(22)
    corruptor.reset(rng, ROAD)
    patch = PATCHES[1]
    obs = corruptor.corrupt(patch, rng)
    assert np.array_equal(obs.law, corruptor.laws(patch)[obs.gt_index])
    if per == "scene":
        assert (obs.law == obs.law[0]).all()
    for k in (0, len(obs) - 1):
        a, ell, white, _ = obs.law[k]
        along = {key: v * a for key, v in ALONG.items() if key != "length_scale"}
        along |= {"sigma_normal0": 0.1 * a, "sigma_tangent0": 0.05 * a, "length_scale": ell}
        fixed = Corruptor(noise_config(white={"sigma": white}, along_line=along), N, BEV)
        fixed.reset(np.random.default_rng(0), ROAD)
        expect = fixed.corrupt(patch, np.random.default_rng(0)).cov[k]
        np.testing.assert_allclose(obs.cov[k], expect, rtol=1e-12, atol=1e-15)


def test_temporal_marginals_stay_exact_with_element_laws() -> None:
    """AR(1) across frames with a length scale per element (stored with its state)."""
    cfg = varied(temporal={"rho": 0.7})
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(23)
    w = []
    while sum(len(x) for x in w) < 5_000:
        corruptor.reset(rng, ROAD)
        for t in range(3):
            patch = _moving_patch(t)
            obs = corruptor.corrupt(patch, rng)
        w.append(whiten(obs, patch))
    w = np.concatenate(w)
    assert_standard_normal(w, mean_tol=4 / np.sqrt(len(w)), cov_tol=8 / np.sqrt(len(w)))


def _moving_patch(t: int):
    from tests.test_corruptor import EXTRACTOR

    return EXTRACTOR.extract(np.array([20.0 + 1.5 * t, -1.75, 0.02 * t]))


def test_misses_follow_the_drawn_miss_probability() -> None:
    cfg = noise_config(
        white={"sigma": 0.03},
        vary={"per": "element", "amplitude_log_sigma": 0.0, "miss_prob0": [0.0, 1.0]},
    )
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(24)
    patch = merged_patch(PATCHES)
    p, seen = [], []
    for _ in range(20):
        corruptor.reset(rng)
        obs = corruptor.corrupt(patch, rng)
        law = corruptor.laws(patch)
        kept = np.zeros(len(patch), bool)
        kept[obs.gt_index] = True
        p.append(law[:, MISS_PROB0])
        seen.append(kept)
    p, seen = np.concatenate(p), np.concatenate(seen)
    for lo, hi in ((0.0, 0.2), (0.8, 1.0)):
        sel = (p >= lo) & (p < hi)
        assert abs((1.0 - seen[sel].mean()) - p[sel].mean()) < 0.04


def test_reset_starts_a_varied_scene() -> None:
    with pytest.raises(DataError, match="Corruptor.reset must start the scene"):
        Corruptor(varied(), N, BEV).corrupt(PATCHES[0], np.random.default_rng(0))


# --- the cue ------------------------------------------------------------------------------
def _cue_stats(obs, patch) -> tuple[float, float, float]:
    """Mean cue over the line pixels of the whole raster, of the near and of the far rows."""
    img = rasterize(obs, BEV)
    lines = img[: NUM_CHANNELS - 1].max(0) > 0
    cue = img[CUE_CHANNEL].astype(float)
    assert (cue[~lines] == 0).all() and (cue[lines] > 0).all()
    near, far = lines.copy(), lines.copy()
    near[:80], near[120:] = False, False  # |x| <= 6 m
    far[20:180] = False  # |x| >= 24 m
    return cue[lines].mean(), cue[near].mean(), cue[far].mean()


def test_cue_falls_with_the_drawn_amplitude_and_with_range() -> None:
    cfg = noise_config(
        white={"sigma": 0.03},
        along_line=ALONG,
        vary={"enabled": True, "amplitude_log_sigma": 1.0, "amplitude_max": 4.0},
        cue={"enabled": True},
    )
    corruptor = Corruptor(cfg, N, BEV)
    rng = np.random.default_rng(25)
    patch = PATCHES[0]
    rows = []
    for _ in range(12):
        corruptor.reset(rng, ROAD)
        obs = corruptor.corrupt(patch, rng)
        assert obs.strength.shape == obs.visible.shape and (obs.strength <= 1.0).all()
        whole, near, far = _cue_stats(obs, patch)
        assert far < near
        rows.append((obs.law[0, AMPLITUDE], whole))
    amp, cue = np.array(rows).T
    order = np.argsort(amp)
    assert np.ptp(amp) > 1.0
    assert (np.diff(cue[order]) < 0).all()  # strictly decreasing in the amplitude factor
    # Off: the 5-channel raster and no law, as before.
    plain = Corruptor(noise_config(white={"sigma": 0.03}, along_line=ALONG), N, BEV)
    obs = plain.corrupt(patch, rng)
    assert obs.law is None and obs.strength is None
    assert rasterize(obs, BEV).shape == (NUM_CHANNELS, 200, 100)


# --- datasets -----------------------------------------------------------------------------
TINY_VARIED = {
    "white": {"sigma": 0.03},
    "along_line": {"length_scale": 10.0},
    "rigid": {"enabled": True},
    "temporal": {"enabled": True},
    "vary": VARY,
    "cue": {"enabled": True},
}


@pytest.fixture(scope="module")
def varied_data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("varied") / "data"
    generate_dataset(tiny_scenario(scenes=3, per_shard=1, noise=TINY_VARIED), root, progress=False)
    return root


def test_varied_dataset_is_deterministic_and_records_the_law(varied_data, tmp_path) -> None:
    again = tmp_path / "w2"
    scenario = tiny_scenario(scenes=3, per_shard=1, noise=TINY_VARIED)
    generate_dataset(scenario, again, workers=2, plugins=[PLUGIN], progress=False)
    assert dataset_bytes(again) == dataset_bytes(varied_data)
    ds = open_dataset(varied_data)
    assert ds.raster_channels == 6
    kf = ds[0]
    assert kf.raster.shape[0] == 6 and kf.gt_law.shape == (len(kf.gt_classes), 4)
    real = ~kf.obs_false_positive
    np.testing.assert_array_equal(kf.obs_law[real], kf.gt_law[kf.obs_gt_index[real]])
    batch = collate_keyframes([ds[0], ds[1]])
    assert batch["raster"].shape[1] == 6 and batch["gt_law"].shape[-1] == 4
    assert torch.isnan(batch["gt_law"]).any() == (len(ds[0].gt_classes) != len(ds[1].gt_classes))


def test_inspect_passes_the_exactness_check_on_varied_data(varied_data, capsys) -> None:
    assert main(["inspect", str(varied_data), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["exactness"]["status"] == "pass"
    assert report["exactness"]["elements"] > 0
    assert report["laws"]["amplitude"][0] < report["laws"]["amplitude"][2]


def test_varied_scenario_generates_and_inspects(tmp_path, capsys) -> None:
    """The built-in scenario from the CLI (one SUMO scene), then `inspect`'s exactness check."""
    out = tmp_path / "v"
    assert main(["generate", "--scenario", "varied", "--out", str(out), "--scenes", "1"]) == 0
    assert main(["inspect", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out.splitlines()[-1])
    assert report["exactness"]["status"] == "pass" and report["scenario"] == "varied"
    assert open_dataset(out)[0].raster.shape[0] == 6


# --- the mapper follows the data's raster channels ------------------------------------------
def test_follow_raster_channels() -> None:
    cfg = load_mapper_config(Path(__file__).parent.parent / "models" / "mapper-lrpd.toml")
    assert cfg.model.in_channels == 5
    auto = cfg.__class__(model=ModelConfig(in_channels=0), loss=cfg.loss, train=cfg.train)
    assert follow_raster_channels(auto, [6, 6], ["a", "b"]).model.in_channels == 6
    with pytest.raises(ConfigError, match="a has 5-channel rasters and b 6-channel"):
        follow_raster_channels(auto, [5, 6], ["a", "b"])
    with pytest.raises(ConfigError, match=r"b has 6-channel \(with the sensor cue\) rasters"):
        follow_raster_channels(cfg, [5, 6], ["a", "b"])
    with pytest.raises(ConfigError, match="model.in_channels = 0 .follow the data."):
        Mapper(ModelConfig(in_channels=0))


@pytest.mark.usefixtures("one_torch_thread")
def test_mapper_trains_on_the_data_channels_and_refuses_others(
    varied_data, tmp_path, capsys
) -> None:
    config = tmp_path / "auto.toml"
    config.write_text(
        CONFIG.format(head="lrpd").replace("dim_feedforward = 32", "dim_feedforward = 32\n"
        "in_channels = 0").replace("epochs = 2", "epochs = 1")
    )  # fmt: skip
    run = tmp_path / "run"
    args = ["train", "mapper", "--config", str(config), "--data", str(varied_data)]
    assert main([*args, "--out", str(run), "--quiet"]) == 0
    capsys.readouterr()
    assert json.loads((run / "model.json").read_text())["config"]["model"]["in_channels"] == 6
    plain = write_synthetic_dataset(tmp_path / "plain", frames=2)
    code = main(["eval", "mapper", str(run), "--data", str(plain)])
    assert_one_line_error(code, capsys.readouterr().err, "has 5-channel rasters but the mapper")
    five = tmp_path / "five.toml"
    five.write_text(CONFIG.format(head="lrpd"))
    code = main(["train", "mapper", "--config", str(five), "--data", str(varied_data),
                 "--out", str(tmp_path / "r5"), "--quiet"])  # fmt: skip
    assert_one_line_error(code, capsys.readouterr().err, "(model.in_channels = 5)")
