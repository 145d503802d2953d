"""`simbench train|eval|export|plot mapper` end to end on a tiny synthetic dataset: determinism,
resume, corrupted checkpoints, one-line user errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from simbench.cli import main
from simbench.models.checkpoint import list_checkpoints, load_checkpoint
from tests.test_mapper_synth import write_synthetic_dataset

CONFIG = """
[model]
head = "{head}"
num_points = 20
rank = 3
num_queries = 8
encoder_channels = [8, 16, 16]
d_model = 16
num_heads = 2
num_layers = 2
dim_feedforward = 32

[train]
epochs = 2
batch_size = 3
warmup_steps = 2
kappa_warmup_epochs = 1.0
kappa_ramp_epochs = 1.0
keep_checkpoints = 3
num_threads = 1
"""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("mapper-train")
    write_synthetic_dataset(root / "data", frames=6, seed=1, per_shard=4)
    write_synthetic_dataset(root / "data2", frames=3, seed=2, per_shard=4)
    for head in ("lrpd", "iid-laplace", "det"):
        (root / f"{head}.toml").write_text(CONFIG.format(head=head))
    return root


def train(ws: Path, out: str, *extra: str, head: str = "lrpd") -> int:
    threads = torch.get_num_threads()
    try:
        return main(
            ["train", "mapper", "--config", str(ws / f"{head}.toml"), "--data", str(ws / "data"),
             "--out", str(ws / out), "--seed", "3", "--quiet", *extra]
        )  # fmt: skip
    finally:
        torch.set_num_threads(threads)


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def run_a(workspace: Path) -> Path:
    assert train(workspace, "a") == 0
    return workspace / "a"


def test_run_layout_and_log(run_a: Path) -> None:
    assert (run_a / "model.safetensors").is_file() and (run_a / "model.json").is_file()
    rows = (run_a / "log.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,epoch,lr,kappa,loss")
    assert len(rows) == 1 + 4  # 6 frames / batch 3 = 2 steps per epoch, 2 epochs
    kappas = [float(r.split(",")[3]) for r in rows[1:]]
    assert kappas[0] == 0.0 and kappas[-1] > 0.0  # the curriculum ramps up after epoch 1
    ckpts = list_checkpoints(run_a / "checkpoints")
    assert [c.name for c in ckpts] == ["step-00000002", "step-00000004"]
    ck = load_checkpoint(ckpts[-1])
    assert ck.step == 4 and "rng/torch" in ck.extra
    assert set(ck.optimizer["state"][0]) >= {"exp_avg", "exp_avg_sq", "step"}


def test_same_seed_same_bytes(workspace: Path, run_a: Path) -> None:
    assert train(workspace, "a2") == 0
    a, b = tree_bytes(run_a), tree_bytes(workspace / "a2")
    keys = [k for k in a if k.endswith((".safetensors", "state.json", "model.json"))]
    assert keys and all(a[k] == b[k] for k in keys)


def test_resume_equals_uninterrupted(workspace: Path, run_a: Path) -> None:
    b = workspace / "b"
    shutil.copytree(run_a, b)
    # Pretend the run died after its first epoch.
    shutil.rmtree(b / "checkpoints" / "step-00000004")
    (b / "model.safetensors").unlink()
    (b / "model.json").unlink()
    assert train(workspace, "b", "--resume") == 0
    assert (b / "model.safetensors").read_bytes() == (run_a / "model.safetensors").read_bytes()
    ca = (run_a / "checkpoints" / "step-00000004" / "optimizer.safetensors").read_bytes()
    cb = (b / "checkpoints" / "step-00000004" / "optimizer.safetensors").read_bytes()
    assert ca == cb
    assert len((b / "log.csv").read_text().strip().splitlines()) == 5


def test_corrupted_checkpoint_is_a_clear_error(workspace: Path, run_a: Path, capsys) -> None:
    c = workspace / "c"
    shutil.copytree(run_a, c)
    weights = c / "checkpoints" / "step-00000004" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    before = tree_bytes(c)
    capsys.readouterr()
    assert train(workspace, "c", "--resume") == 2
    err = capsys.readouterr().err.strip()
    assert "corrupted or truncated" in err and "step-00000004" in err and "\n" not in err
    assert tree_bytes(c) == before  # nothing overwritten
    # A truncated final model is reported when evaluating, too.
    (c / "model.safetensors").write_bytes(b"\0" * 10)
    assert main(["eval", "mapper", str(c), "--data", str(workspace / "data")]) == 2
    assert "model.safetensors" in capsys.readouterr().err


def test_user_errors_are_one_line(workspace: Path, run_a: Path, capsys) -> None:
    bad = workspace / "bad.toml"
    cases = {
        "dataset directory not found": ["--data", str(workspace / "nope")],
        "not empty": [],  # run_a already holds a run
    }
    for message, extra in cases.items():
        capsys.readouterr()
        argv = ["train", "mapper", "--config", str(workspace / "lrpd.toml"),
                "--data", str(workspace / "data"), "--out", str(run_a), "--quiet"]  # fmt: skip
        assert main(argv + extra) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and err.count("\n") == 0
    for text, message in (
        ('[model]\nhead = "lrpdd"\n', "unknown uncertainty head 'lrpdd'"),
        ("[train]\nbatch = 3\n", "unknown key 'batch' in [train]"),
    ):
        bad.write_text(text)
        argv = ["train", "mapper", "--config", str(bad), "--data", str(workspace / "data"),
                "--out", str(workspace / "never"), "--quiet"]  # fmt: skip
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and err.count("\n") == 0
        assert not (workspace / "never").exists()
    assert main(["eval", "mapper", str(workspace / "missing"), "--data", "x"]) == 2
    assert "run directory not found" in capsys.readouterr().err


def test_mixed_datasets_train(workspace: Path) -> None:
    data = f"{workspace / 'data'},{workspace / 'data2'}"
    config = str(workspace / "iid-laplace.toml")
    argv = ["train", "mapper", "--config", config, "--data", data, "--mix", "1,3",
            "--out", str(workspace / "mix"), "--epochs", "1", "--quiet"]  # fmt: skip
    assert main(argv) == 0
    run = json.loads((workspace / "mix" / "run.json").read_text())
    assert run["mix"] == [1.0, 3.0] and run["epochs"] == 1
    assert main([*argv[:-5], "--mix", "1", "--out", str(workspace / "mix2")]) == 2


def test_eval_export_plot(workspace: Path, run_a: Path, capsys) -> None:
    data = str(workspace / "data")
    capsys.readouterr()
    assert main(["eval", "mapper", str(run_a), "--data", data, "--json", "--samples", "4"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("mAP", "AP", "nll", "cov_only_nll", "ks", "coverage", "energy_score", "floors"):
        assert key in report
    assert 0.0 <= report["mAP"] <= 1.0
    assert set(report["AP"]["divider"]) == {"0.5", "1", "1.5"}
    assert set(report["coverage"]) == {"50", "90", "99"}
    assert all(0.0 <= v <= 1.0 for v in report["coverage"].values())
    assert 0.0 <= report["ks"] <= 1.0
    # The truth is N(obs, 0.2² I): the full, diagonal and rank-3 floors coincide, and a
    # trained-for-4-steps mapper's covariance at the observation's mean is worse than it.
    floors = report["floors"]
    assert floors["full"] == pytest.approx(floors["diagonal"], abs=1e-6)
    assert floors["lrpd_rank3"] == pytest.approx(floors["full"], abs=1e-3)
    assert report["cov_only_nll"] > floors["full"]
    assert report["kl_to_observation_law"] > 0
    # The observation's reference rows: every element observed with score 1.
    obs = report["observation"]
    assert obs["mAP"] > 0.5 and obs["num_elements"] > 0
    assert obs["densities"]["true"]["nll"] == pytest.approx(floors["full"], rel=0.05)

    pred = workspace / "pred"
    assert main(["export", "mapper", str(run_a), "--data", data, "--out", str(pred)]) == 0
    manifest = json.loads((pred / "manifest.json").read_text())
    assert manifest["head"] == "lrpd" and manifest["totals"]["keyframes"] == 6
    assert [s["keyframes"] for s in manifest["shards"]] == [4, 2]
    with np.load(pred / manifest["shards"][0]["file"], allow_pickle=False) as z:
        assert z["scores"].shape == (4, 8, 4)
        assert z["mean"].shape == (4, 8, 20, 2)
        assert z["features"].shape == (4, 8, 20, 4 + 2 * 3)
        assert z["raw"].shape[:2] == (4, 8)
        # Features are [μ, σ², l]: the means agree and variances are positive.
        assert np.allclose(z["features"][..., :2], z["mean"], atol=1e-5)
        assert (z["features"][..., 2:4] > 0).all()
    assert main(["export", "mapper", str(run_a), "--data", data, "--out", str(pred)]) == 2

    det_run = workspace / "det"
    assert train(workspace, "det", "--epochs", "1", head="det") == 0
    fig = workspace / "fig.png"
    plot_cmd = "plot-mapper" if _plot_is_flat() else "plot mapper"
    argv = [*plot_cmd.split(), str(det_run), str(run_a), "--data", data, "--frame", "1",
            "--out", str(fig), "--threshold", "0.0", "--samples", "3"]  # fmt: skip
    assert main(argv) == 0
    assert fig.stat().st_size > 10_000 and fig.read_bytes()[:4] == b"\x89PNG"
    assert main([*argv[:-6], "--frame", "99", "--out", str(fig)]) == 2


def _plot_is_flat() -> bool:
    from simbench.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return "plot-mapper" in sub.choices
