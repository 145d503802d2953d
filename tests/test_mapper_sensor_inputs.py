"""The uncertainty head's sensor inputs (``model.uncertainty_inputs = "sensor"``): what it reads
per point, that it is off by default (the shipped references load unchanged), and that a tiny
mapper trains with it on data with the cue channel."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch

from simbench.cli import main
from simbench.config import to_dict
from simbench.errors import ConfigError
from simbench.models.mapper.config import ModelConfig, mapper_config_from_dict
from simbench.models.mapper.model import Mapper
from simbench.models.mapper.sensor_inputs import evidence_maps
from simbench.roads.patch import BevRange
from simbench.train.mapper import load_mapper_run
from tests.test_mapper_train import CONFIG
from tests.test_varied import varied_data  # noqa: F401  (the module fixture)

REPO = Path(__file__).resolve().parent.parent
TINY = {
    "num_queries": 8,
    "encoder_channels": [8, 16],
    "d_model": 16,
    "num_heads": 2,
    "num_layers": 1,
    "dim_feedforward": 16,
    "rank": 2,
}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_off_by_default_and_validated() -> None:
    assert "uncertainty_inputs" not in to_dict(ModelConfig())
    assert to_dict(ModelConfig(uncertainty_inputs="sensor"))["uncertainty_inputs"] == "sensor"
    with pytest.raises(ConfigError, match=r"model\.uncertainty_inputs = 'raster' is not one of"):
        mapper_config_from_dict({"model": {"uncertainty_inputs": "raster"}})
    model, config, _ = load_mapper_run(REPO / "models" / "reference" / "quick" / "mapper-lrpd")
    assert config.model.uncertainty_inputs == "trunk" and model.n_sensor == 0


def test_sensor_features_read_range_visibility_cue_and_class() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(in_channels=6, uncertainty_inputs="sensor", **TINY)
    model = Mapper(cfg).eval()
    bev = BevRange()
    raster = torch.zeros(1, 6, 200, 100)
    raster[:, 4] = 1.0  # everything visible
    raster[:, 4, :, :50] = 0.0  # ... but the left half (y > 0)
    raster[:, 5, 99:101, 60:80] = 0.4  # a cue line across x ≈ 0, y from -3 to -9 m
    # Points: on the cue line (x = 0, y = -6), 3 pixels off it, and far on the left (no cue).
    metres = torch.tensor([[0.0, -6.0], [0.9, -6.0], [20.0, 10.0]])
    norm = model.to_normalised(metres).reshape(1, 1, 3, 2)
    logits = torch.tensor([[[3.0, -3.0, 0.0, -9.0]]])
    seen = torch.tensor([[[1.0, 0.0, 1.0]]])
    evidence = evidence_maps(raster)
    feats = model.sensor_features(norm, logits, evidence, seen)[0, 0]
    assert feats.shape == (3, 4 + 4)
    expect_range = metres.norm(dim=-1) / bev.radius
    torch.testing.assert_close(feats[:, 0], expect_range)
    assert feats[0, 1] == 1.0 and feats[2, 1] == 0.0  # visibility mask (pooled)
    assert math.isclose(float(feats[0, 2]), 0.4, rel_tol=1e-6)
    assert math.isclose(float(feats[1, 2]), 0.4, rel_tol=1e-6)  # pooled: near the line reads it
    assert feats[2, 2] == 0.0
    torch.testing.assert_close(feats[:, 3], seen[0, 0])
    torch.testing.assert_close(feats[0, 4:], logits[0, 0].sigmoid())
    # Without the cue channel the cue reads 0; the features never carry gradient.
    assert (evidence_maps(raster[:, :5])[:, 1] == 0).all()
    out = model(raster.requires_grad_(), None if not model.uses_proposals else _no_props())[-1]
    assert out.sensor is not None and not out.sensor.requires_grad
    assert out.extra.shape[-1] == model.n_extra


def _no_props():
    from simbench.models.mapper.model import Proposals

    return Proposals(
        torch.zeros(1, 0, dtype=torch.int64),
        torch.zeros(1, 0, 20, 2),
        torch.zeros(1, 0, 20, dtype=torch.bool),
        torch.zeros(1, 0, dtype=torch.bool),
    )


def test_a_tiny_mapper_trains_with_sensor_inputs(varied_data, tmp_path, capsys) -> None:  # noqa: F811
    config = tmp_path / "sensor.toml"
    text = CONFIG.format(head="lrpd").replace("epochs = 2", "epochs = 2\nframes_per_epoch = 6")
    config.write_text(
        text.replace("dim_feedforward = 32", 'dim_feedforward = 32\nin_channels = 0\n'
                     'uncertainty_inputs = "sensor"')
    )  # fmt: skip
    run = tmp_path / "run"
    args = ["train", "mapper", "--config", str(config), "--data", str(varied_data)]
    assert main([*args, "--out", str(run), "--quiet", "--seed", "1"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["steps"] == 4 and math.isfinite(summary["last"]["nll"])
    model, cfg, _ = load_mapper_run(run)
    assert cfg.model.uncertainty_inputs == "sensor" and cfg.model.in_channels == 6
    assert model.unc_point.in_features == cfg.model.d_model + 2 + 4 + cfg.model.num_classes
    assert main(["eval", "mapper", str(run), "--data", str(varied_data), "--json",
                 "--samples", "4", "--no-reference"]) == 0  # fmt: skip
    report = json.loads(capsys.readouterr().out)
    assert report["nll"] is not None and math.isfinite(report["nll"])
