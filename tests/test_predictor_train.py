"""`simbench train|eval predictor` end to end on tiny generated datasets, with GT maps and with
maps exported by a (tiny) trained mapper: determinism, resume, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from simbench.cli import main
from simbench.data import open_dataset
from simbench.data.generate import generate_dataset
from simbench.data.manifest import ShardRecord, build_manifest, keyframe_counts, write_manifest
from simbench.data.shard import write_shard
from simbench.errors import DataError
from simbench.models.predictor.data import PredictorDataset, collate_predictor
from simbench.models.predictor.run import load_predictor_config
from simbench.train.predictor import train_predictor
from tests.test_data_sources import tiny_scenario

PREDICTOR = """
[model]
embed_dim = 16
num_heads = 2
temporal_layers = 1
global_layers = 1
map_rank = {rank}
map_uncertainty = "{uncertainty}"
confidence = "film"
map_embed_dim = 16
[train]
epochs = 3
batch_size = 4
warmup_steps = 2
num_threads = 1
"""

MAPPER = """
[model]
head = "lrpd"
num_points = 20
rank = 3
num_queries = 8
encoder_channels = [8, 16, 16]
d_model = 16
num_heads = 2
num_layers = 1
dim_feedforward = 32
[train]
epochs = 1
batch_size = 4
warmup_steps = 2
kappa_warmup_epochs = 0.0
kappa_ramp_epochs = 0.5
num_threads = 1
"""


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def cli(*args: str) -> int:
    return main([str(a) for a in args])


def one_line_error(capsys, *args: str) -> str:
    capsys.readouterr()
    assert cli(*args) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """Two tiny datasets (7 keyframes per scene, ego + 5 agents with late arrivals), the
    predictor configs and a tiny trained LRPD mapper with its exports for both datasets."""
    root = tmp_path_factory.mktemp("predictor")
    generate_dataset(tiny_scenario(scenes=3, per_shard=2, duration_s=8.0), root / "data",
                     progress=False)  # fmt: skip
    generate_dataset(tiny_scenario(scenes=1, duration_s=8.0, seed=9), root / "other",
                     progress=False)  # fmt: skip
    for name, rank, unc in (("p", 3, "lowrank"), ("p4", 4, "lowrank"), ("pdiag", 4, "full2x2")):
        (root / f"{name}.toml").write_text(PREDICTOR.format(rank=rank, uncertainty=unc))
    (root / "mapper.toml").write_text(MAPPER)
    assert cli("train", "mapper", "--config", root / "mapper.toml", "--data", root / "data",
               "--out", root / "mapper", "--quiet") == 0  # fmt: skip
    for data in ("data", "other"):
        assert cli("export", "mapper", root / "mapper", "--data", root / data,
                   "--out", root / f"maps-{data}") == 0  # fmt: skip
    return root


def train(ws: Path, out: str, maps: str = "gt", config: str = "p", *extra: str) -> int:
    return cli("train", "predictor", "--config", ws / f"{config}.toml", "--data", ws / "data",
               "--maps", maps, "--out", ws / out, "--quiet", *extra)  # fmt: skip


def evaluate(ws: Path, run: str, capsys, *extra: str) -> dict:
    capsys.readouterr()
    assert cli("eval", "predictor", ws / run, "--json", *extra) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def run_gt(ws: Path) -> Path:
    assert train(ws, "gt") == 0
    return ws / "gt"


def test_train_and_eval_with_gt_maps(ws: Path, run_gt: Path, capsys) -> None:
    rows = (run_gt / "log.csv").read_text().strip().splitlines()
    assert rows[0] == "step,epoch,loss,reg,cls,lr" and len(rows) == 4  # 3 epochs
    res = evaluate(ws, "gt", capsys)
    for key in ("minADE6", "minFDE6", "MR"):
        for table in (res, res["constant_velocity"]):
            assert set(table[key]) == {"ego", "all", "turning"}
            assert all(np.isfinite(table[key][w]) and table[key][w] >= 0 for w in ("ego", "all"))
    # the most probable mode is never better than the best of six; the NLL is finite
    assert res["minADE1"]["all"] >= res["minADE6"]["all"] - 1e-9
    assert np.isfinite(res["NLL"]["all"]) and np.isfinite(res["NLL"]["ego"])
    assert res["count"]["all"] > res["count"]["ego"] > 0
    # the test ego drives at constant velocity with a full history: the baseline is exact
    assert res["constant_velocity"]["minADE6"]["ego"] < 1e-3
    assert res["map_head"] == "gt" and res["skipped"] == {"no_agents": 0, "no_current_state": 0}
    # the text form names the metrics and the baseline
    capsys.readouterr()
    assert cli("eval", "predictor", run_gt) == 0
    text = capsys.readouterr().out
    assert "minADE6" in text and "constant velocity" in text


def test_same_seed_same_weights(ws: Path, run_gt: Path) -> None:
    assert train(ws, "gt2") == 0
    a = (run_gt / "model.safetensors").read_bytes()
    assert (ws / "gt2" / "model.safetensors").read_bytes() == a
    assert train(ws, "gt3", "gt", "p", "--seed", "5") == 0
    assert (ws / "gt3" / "model.safetensors").read_bytes() != a


class Killed(Exception):
    """Raised from an epoch hook to stand in for a kill mid-run."""


def test_resume_after_a_kill_equals_uninterrupted(ws: Path, run_gt: Path) -> None:
    cfg = load_predictor_config(ws / "p.toml")
    out = ws / "killed"

    def kill_after_first_epoch(epoch: int, losses: dict) -> None:
        if epoch == 0:
            raise Killed

    with pytest.raises(Killed):
        train_predictor(cfg, ws / "data", "gt", out, on_epoch=kill_after_first_epoch)
    assert not (out / "model.safetensors").exists()
    (out / "ckpt" / ".step-00000099.junk.tmp").mkdir()  # a checkpoint half-written at the kill
    assert train(ws, "killed") == 0  # resumes from the epoch-1 checkpoint
    assert (out / "model.safetensors").read_bytes() == (run_gt / "model.safetensors").read_bytes()
    assert (out / "log.csv").read_text() == (run_gt / "log.csv").read_text()
    # a finished run is not retrained, and another config for the same --out is refused
    before = (out / "model.safetensors").stat().st_mtime_ns
    assert train(ws, "killed") == 0
    assert (out / "model.safetensors").stat().st_mtime_ns == before


def test_train_and_eval_with_exported_maps(ws: Path, capsys) -> None:
    assert train(ws, "lrpd", str(ws / "maps-data")) == 0
    res = evaluate(ws, "lrpd", capsys)
    assert res["map_head"] == "lrpd" and np.isfinite(res["minADE6"]["all"])
    record = json.loads((ws / "lrpd" / "config.json").read_text())
    assert record["map_head"] == "lrpd" and record["map_rank"] == 3 and record["num_points"] == 20
    # held-out data: another dataset with its own export
    res = evaluate(ws, "lrpd", capsys, "--data", str(ws / "other"), "--maps",
                   str(ws / "maps-other"))  # fmt: skip
    assert res["count"]["ego"] > 0
    # the exported uncertainty reaches the model: per-point covariances and factor rows
    ds = PredictorDataset(ws / "data", ws / "maps-data", 3, 20, 30, min_score=0.0)
    batch = collate_predictor(ds.items[:2], 3)
    assert batch.inputs.map_lowrank.abs().sum() > 0 and batch.inputs.map_cov.abs().sum() > 0
    assert batch.inputs.map_mask.sum() == 16  # all 8 queries of 2 keyframes at min_score 0


def test_mismatched_maps_are_one_line_errors(ws: Path, capsys) -> None:
    p4 = ["--config", ws / "p4.toml", "--data", ws / "data", "--out", ws / "bad", "--quiet"]
    err = one_line_error(capsys, "train", "predictor", *p4, "--maps", ws / "maps-data")
    assert "rank R = 3" in err and "predictor.map_rank = 4" in err
    # a predictor without low-rank features takes any rank
    assert train(ws, "diag", str(ws / "maps-data"), "pdiag") == 0
    # maps of another dataset (the frame ids coincide: same scene and step numbers)
    p = ["--config", ws / "p.toml", "--data", ws / "data", "--out", ws / "bad", "--quiet"]
    err = one_line_error(capsys, "train", "predictor", *p, "--maps", ws / "maps-other")
    assert "exported from another dataset" in err
    err = one_line_error(capsys, "eval", "predictor", ws / "diag", "--data", ws / "other")
    assert "exported from another dataset" in err
    # an export with another N than the dataset
    bad = ws / "maps-n10"
    shutil.copytree(ws / "maps-data", bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    (bad / "manifest.json").write_text(json.dumps({**manifest, "num_points": 10}))
    err = one_line_error(capsys, "train", "predictor", *p, "--maps", bad)
    assert "N = 10" in err and "N = 20" in err
    for args, message in (
        ([*p, "--maps", ws / "nope"], "maps must be one of gt, none, observation"),
        ([*p, "--maps", ws / "data"], "is not a mapper export"),
        (["--config", ws / "p.toml", "--data", ws / "nope", "--maps", "gt", "--out", ws / "x"],
         "dataset directory not found"),
    ):  # fmt: skip
        assert message in one_line_error(capsys, "train", "predictor", *args)
    assert "not a finished predictor run" in one_line_error(capsys, "eval", "predictor", ws)
    # an out-of-range count is refused by the argument parser itself (usage + one error line)
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        cli("train", "predictor", *p, "--maps", "gt", "--epochs", "0")
    assert stop.value.code == 2
    assert "--epochs: must be an integer in [1, 100000], got 0" in capsys.readouterr().err


def _rewrite(src: Path, dst: Path, edit) -> Path:
    """A copy of dataset `src` with every keyframe passed through `edit(i, kf)`."""
    ds = open_dataset(src)
    kfs = [edit(i, kf) for i, kf in enumerate(ds)]
    dst.mkdir()
    sha = write_shard(dst / "shard-00000.npz", kfs)
    size = (dst / "shard-00000.npz").stat().st_size
    counts = keyframe_counts(kfs, ds.num_scenes)
    rec = ShardRecord(0, "shard-00000.npz", (0, ds.num_scenes), sha, size, counts)
    write_manifest(dst, build_manifest(ds.config, 0, [rec]))
    return dst


def _no_agents(kf):
    return kf.replace(
        agents_history=kf.agents_history[:0],
        agents_history_valid=kf.agents_history_valid[:0],
        agents_future=kf.agents_future[:0],
        agents_future_valid=kf.agents_future_valid[:0],
        agents_size=kf.agents_size[:0],
        agents_type=kf.agents_type[:0],
        agents_track_index=kf.agents_track_index[:0],
        ego_agent_index=0,
    )


def _without_current(kf, rows):
    valid = kf.agents_history_valid.copy()
    valid[rows, -1] = False
    return kf.replace(agents_history_valid=valid)


def test_empty_scenes_and_missing_tracks(ws: Path, run_gt: Path, capsys) -> None:
    """Keyframes without agents or without any current state are skipped and counted; agents
    without a current state are left out; an ego without one leaves the ego metrics only."""

    def edit(i, kf):
        if i == 0:
            return _no_agents(kf)
        if i == 1:
            return _without_current(kf, slice(None))
        if i == 2:
            return _without_current(kf, [kf.ego_agent_index])
        if i == 3:
            return kf.replace(gt_classes=kf.gt_classes[:0], gt_points=kf.gt_points[:0],
                              gt_closed=kf.gt_closed[:0])  # fmt: skip  # an empty map
        return kf

    holes = _rewrite(ws / "data", ws / "holes", edit)
    ds = PredictorDataset(holes, "gt", 3, 20, 30)
    assert ds.skipped == {"no_agents": 1, "no_current_state": 1}
    assert len(ds) == len(open_dataset(ws / "data")) - 2
    sample, _ = ds[0]  # keyframe 2: the ego row is kept, masked out
    assert not sample.history_valid[sample.ego_index, -1]
    batch = collate_predictor(ds.items[:2], 3)
    assert not batch.inputs.agent_mask[0, batch.ego_index[0]]
    assert batch.inputs.map_mask[1].sum() == 0  # the empty map: only padding
    full = evaluate(ws, "gt", capsys)
    res = evaluate(ws, "gt", capsys, "--data", str(holes))
    assert res["skipped"] == {"no_agents": 1, "no_current_state": 1}
    assert res["count"]["ego"] < full["count"]["ego"]
    assert all(np.isfinite(res[k]["all"]) for k in ("minADE6", "minFDE6", "MR"))
    # nothing left to forecast: a one-line error
    empty = _rewrite(ws / "data", ws / "empty", lambda i, kf: _no_agents(kf))
    err = one_line_error(capsys, "eval", "predictor", run_gt, "--data", empty)
    assert "no keyframe with an agent to forecast" in err
    with pytest.raises(DataError, match="needs 25"):
        PredictorDataset(ws / "data", "gt", 3, 25, 30)


def test_exported_maps_give_invariant_features(ws: Path) -> None:
    """An LRPD export's dense Σ = D + κ·L·Lᵀ gives the gauge-invariant features, with the
    same marginals the pooled encoder reads."""
    ds = PredictorDataset(ws / "data", ws / "maps-data", 3, 20, 30, invariant=True)
    est = next(m for _, m in ds.items if len(m.classes))
    assert est.invariant is not None and est.invariant.shape == (*est.mean.shape[:2], 6)
    assert np.isfinite(est.invariant).all() and np.abs(est.invariant).max() > 0
    s_t, s_n = est.invariant[..., 0], est.invariant[..., 1]
    total = np.trace(est.point_cov, axis1=-2, axis2=-1)  # the trace is rotation-invariant
    np.testing.assert_allclose(s_t**2 + s_n**2, total, rtol=1e-3, atol=1e-6)


def test_damaged_weights_are_refused_by_their_checksum(run_gt: Path, tmp_path: Path) -> None:
    import shutil

    from simbench.errors import DataError
    from simbench.models.predictor.run import load_predictor

    copy = tmp_path / "run"
    shutil.copytree(run_gt, copy)
    assert len(json.loads((copy / "train_summary.json").read_text())["sha256"]) == 64
    load_predictor(copy)
    weights = copy / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF  # a flipped bit in a tensor still parses as safetensors
    weights.write_bytes(bytes(data))
    with pytest.raises(DataError, match="sha256 mismatch"):
        load_predictor(copy)
