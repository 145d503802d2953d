"""Data-parallel training with torchrun (2 gloo processes on CPU) against one process.

Two launches: ``torchrun -m simbench train mapper`` (the real CLI path, which initialises and
destroys the process group itself), and this module as a torchrun script (`_worker`), which
initialises the group once and, inside it, measures DDP gradients against full-batch ones,
trains the predictor and resumes runs.

What "the same results" means here, as measured: the DDP gradient of a global batch equals the
full-batch gradient to float rounding; the trained models' outputs agree to 1e-5; their weights
agree to 1e-5 in every coordinate whose gradient RMS (from Adam's state) is at least 1e-5.
Adam divides each coordinate's gradient by its RMS, so where the gradient is zero in exact
arithmetic (attention key biases, the mode-logit bias under softmax, a conv weight on a
constant input channel before GroupNorm) or nearly so, rounding noise becomes steps of up to
the learning rate: those coordinates differ by up to a few steps' lr, and change no output.
"""

from __future__ import annotations

import contextlib
import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from simbench.cli import main
from simbench.data import MapDataset
from simbench.data.generate import generate_dataset
from simbench.errors import ConfigError
from simbench.models.checkpoint import Checkpoint, latest_checkpoint, list_checkpoints
from simbench.models.mapper.config import load_mapper_config
from simbench.models.mapper.losses import mapper_loss
from simbench.models.mapper.run import build_mapper, load_mapper_run
from simbench.models.predictor.data import collate_predictor
from simbench.models.predictor.loss import prediction_loss
from simbench.models.predictor.model import HiVTPredictor
from simbench.models.predictor.run import load_predictor, load_predictor_config
from simbench.train.distributed import (
    DistContext,
    Launch,
    current_launch,
    distributed,
    rank_slice,
)
from simbench.train.mapper import collate, mapper_proposals, parameter_groups, train_mapper
from simbench.train.predictor import predictor_dataset, train_predictor
from tests.test_data_sources import tiny_scenario
from tests.test_mapper_synth import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[1]
# 5 frames in global batches of 4: every epoch ends with a 1-frame batch, so rank 0 gets an
# empty slice there; 21 predictor keyframes likewise end each epoch with a 1-keyframe batch.
MAPPER = """
[model]
head = "lrpd"
num_points = 20
rank = 3
num_queries = 8
encoder_channels = [8, 16, 16]
d_model = 16
num_heads = 2
num_layers = 2
dim_feedforward = 32
{model_extra}
[train]
epochs = 2
batch_size = {batch}
warmup_steps = 2
kappa_warmup_epochs = 1.0
kappa_ramp_epochs = 1.0
keep_checkpoints = 3
num_threads = 1
"""
PREDICTOR = """
[model]
embed_dim = 16
num_heads = 2
temporal_layers = 1
global_layers = 1
map_rank = 3
map_embed_dim = 16
dropout = {dropout}
[train]
epochs = 3
batch_size = {batch}
warmup_steps = 2
num_threads = 1
"""
SEED = "3"
GRAD_RTOL = 1e-5  # DDP vs full-batch gradient, relative to the largest gradient entry
OUT_ATOL = 1e-5  # outputs of the trained models (relative to their magnitude, at least 1)
WEIGHT_ATOL = 1e-5  # weights, where Adam's gradient RMS shows a real gradient
RMS_FLOOR = 1e-5  # below this gradient RMS, Adam amplifies rounding noise (see the docstring)
ADAM_STEP = 3.2  # Adam's step bound in units of lr: (1 - beta1) / sqrt(1 - beta2)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def torchrun(*args: str | Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # set: torchrun prints no banner about it
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(name, None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node",
           "2", *map(str, args)]  # fmt: skip
    res = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def mapper_cli(ws: Path, out: str, *extra: str) -> list[str]:
    return ["train", "mapper", "--config", str(ws / "m.toml"), "--data", str(ws / "mdata"),
            "--out", str(ws / out), "--seed", SEED, "--quiet", *extra]  # fmt: skip


def predictor_cli(ws: Path, config: str, out: str) -> list[str]:
    return ["train", "predictor", "--config", str(ws / config), "--data", str(ws / "pdata"),
            "--maps", "gt", "--out", str(ws / out), "--quiet"]  # fmt: skip


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ddp")
    write_synthetic_dataset(root / "mdata", frames=5, seed=1, per_shard=4)
    generate_dataset(tiny_scenario(scenes=3, per_shard=2, duration_s=8.5), root / "pdata",
                     progress=False)  # fmt: skip
    # Trained-weight comparisons use the raster-only mapper with the plain NLL: seeded from the
    # observation, and with the faithful NLL kept out of the trunk, the tiny trunk's gradients
    # are so weak that Adam turns float rounding into weight differences above WEIGHT_ATOL.
    # The gradient test runs the shipped defaults (proposals, faithful NLL recomputed outside
    # the DDP forward), where the gradients themselves are compared.
    plain = 'proposals = "none"\n[loss]\nnll_gradient = "full"'
    (root / "m.toml").write_text(MAPPER.format(batch=4, model_extra=plain))
    (root / "m3.toml").write_text(MAPPER.format(batch=3, model_extra=plain))
    (root / "mf.toml").write_text(MAPPER.format(batch=4, model_extra=""))
    (root / "p.toml").write_text(PREDICTOR.format(dropout=0.0, batch=4))
    (root / "pdrop.toml").write_text(PREDICTOR.format(dropout=0.1, batch=4))
    (root / "p3.toml").write_text(PREDICTOR.format(dropout=0.0, batch=3))
    return root


@pytest.fixture(scope="module")
def single(ws: Path) -> Path:
    """The one-process runs: mapper ``m-single`` and predictor ``p-single``."""
    assert main(mapper_cli(ws, "m-single")) == 0
    assert main(predictor_cli(ws, "p.toml", "p-single")) == 0
    return ws


@pytest.fixture(scope="module")
def ddp(ws: Path) -> Path:
    """Both torchrun launches: ``m-ddp`` through the CLI, then `_worker` (gradients, predictor
    runs ``p-ddp``, ``pdrop-ddp``, ``pdrop-killed``, and ``m-resume``: ``m-ddp`` cut back to
    its first checkpoint and resumed)."""
    res = torchrun("-m", "simbench", *mapper_cli(ws, "m-ddp"))
    assert res.stdout.count('"steps": 4') == 1  # rank 0 alone prints the CLI's summary
    resumed = ws / "m-resume"
    shutil.copytree(ws / "m-ddp", resumed)
    shutil.rmtree(resumed / "checkpoints" / "step-00000004")
    (resumed / "model.safetensors").unlink()
    (resumed / "model.json").unlink()
    torchrun("-m", "tests.test_distributed", ws)
    return ws


# --- the torchrun worker ---------------------------------------------------------------------


class Killed(Exception):
    """Raised from an epoch hook to stand in for a kill mid-run."""


def _kill_after_first_epoch(epoch: int, losses: dict) -> None:
    if epoch == 0:
        raise Killed


def _local(batch: dict, idx: list[int]) -> dict:
    return {k: v[idx] if isinstance(v, torch.Tensor) else [v[i] for i in idx]
            for k, v in batch.items()}  # fmt: skip


def _grads(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {n: p.grad.clone() for n, p in model.named_parameters()}


def _gradients(ws: Path, ctx: DistContext) -> dict[str, torch.Tensor]:
    """DDP and full-batch gradients of the same global batches, keyed "<case>/<ddp|one>/<p>".

    mapper: frames 0-3 with no GT element in frames 2-3 (rank 1 matches nothing, so only the
    weight-0 tie keeps its head parameters in DDP's graph), and frame 4 alone (rank 0 gets a
    stand-in); predictor: keyframes 0-3.
    """
    found: dict[str, torch.Tensor] = {}
    cfg = load_mapper_config(ws / "mf.toml")
    ds = MapDataset(ws / "mdata")
    for case, idx, no_gt in (("mapper-nogt", [0, 1, 2, 3], [2, 3]), ("mapper-one", [4], [])):
        full = collate([ds[i] for i in idx])
        full["gt_mask"][no_gt] = False
        one = build_mapper(cfg.model, 0)
        mapper_loss(one, one.forward_batch(full), full, cfg.loss, 0.5)["total"].backward()
        model = build_mapper(cfg.model, 0)
        net = ctx.wrap(model)
        local, real = ctx.shard(list(range(len(idx))))
        batch = _local(full, local)
        outputs = net(batch["raster"], mapper_proposals(model, batch))
        terms = mapper_loss(model, outputs, batch, cfg.loss, 0.5)
        matched = int(batch["gt_mask"].sum(-1).clamp(max=cfg.model.num_queries).sum())
        loss, _ = ctx.reduce_loss(terms, "total", matched, real, outputs)
        loss.backward()
        for tag, m in (("ddp", model), ("one", one)):
            found.update({f"{case}/{tag}/{n}": g for n, g in _grads(m).items()})
    pcfg = load_predictor_config(ws / "p.toml")
    pds = predictor_dataset(pcfg, ws / "pdata", "gt")
    items = [pds[i] for i in range(4)]
    models = []
    for _ in range(2):
        torch.manual_seed(0)
        models.append(HiVTPredictor(pcfg.model))
    one, model = models
    full = collate_predictor(items, pcfg.model.map_rank)
    prediction_loss(one(full.inputs), full.future, full.future_valid, full.inputs.agent_mask)[
        "loss"
    ].backward()
    local, real = ctx.shard(items)
    batch = collate_predictor(local, pcfg.model.map_rank)
    net = ctx.wrap(model)  # kept: DDP reduces gradients only while its wrapper lives
    forecast = net(batch.inputs)
    terms = prediction_loss(forecast, batch.future, batch.future_valid, batch.inputs.agent_mask)
    agents = int((batch.inputs.agent_mask & batch.future_valid.any(-1)).sum())
    loss, _ = ctx.reduce_loss(terms, "loss", agents, real, forecast)
    loss.backward()
    for tag, m in (("ddp", model), ("one", one)):
        found.update({f"predictor/{tag}/{n}": g for n, g in _grads(m).items()})
    return found


def _worker(ws: Path) -> None:
    """Run under torchrun by the `ddp` fixture."""
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo")  # the trainers use a caller's group and leave it alone
    try:
        ctx = DistContext(current_launch(), torch.device("cpu"))
        grads = _gradients(ws, ctx)
        if ctx.is_main:
            save_file(grads, str(ws / "grads.safetensors"))
        data, p, pdrop = ws / "pdata", ws / "p.toml", ws / "pdrop.toml"
        train_predictor(load_predictor_config(p), data, "gt", ws / "p-ddp")
        train_predictor(load_predictor_config(pdrop), data, "gt", ws / "pdrop-ddp")
        with contextlib.suppress(Killed):  # the stand-in kill after the first epoch
            train_predictor(load_predictor_config(pdrop), data, "gt", ws / "pdrop-killed",
                            on_epoch=_kill_after_first_epoch)  # fmt: skip
        train_predictor(load_predictor_config(pdrop), data, "gt", ws / "pdrop-killed")
        train_mapper(load_mapper_config(ws / "m.toml"), [ws / "mdata"], ws / "m-resume",
                     seed=int(SEED), resume=True, progress=False)  # fmt: skip
    finally:
        dist.destroy_process_group()


# --- comparisons -----------------------------------------------------------------------------


def adam_rms(ckpt: Checkpoint, names: list[str]) -> dict[str, torch.Tensor]:
    """Adam's bias-corrected gradient RMS per coordinate; optimizer state i is names[i]."""
    beta2 = ckpt.optimizer["param_groups"][0]["betas"][1]
    out = {}
    for i, name in enumerate(names):
        state = ckpt.optimizer["state"][i]
        out[name] = (state["exp_avg_sq"] / (1 - beta2 ** float(state["step"]))).sqrt()
    return out


def compare_weights(
    a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], rms: dict[str, torch.Tensor]
) -> tuple[float, float, float]:
    """(max |a - b| where the RMS is >= RMS_FLOOR, max |a - b| elsewhere, noise fraction)."""
    assert set(a) == set(b) and set(rms) <= set(a)
    signal, noise, n_noise, n = 0.0, 0.0, 0, 0
    for name, r in rms.items():
        d = (a[name] - b[name]).abs()
        real = r >= RMS_FLOOR
        if real.any():
            signal = max(signal, float(d[real].max()))
        if not real.all():
            noise = max(noise, float(d[~real].max()))
        n_noise, n = n_noise + int((~real).sum()), n + r.numel()
    for name in set(a) - set(rms):  # buffers
        assert torch.allclose(a[name], b[name], atol=WEIGHT_ATOL, rtol=0), name
    return signal, noise, n_noise / n


def log_rows(run: Path) -> list[dict[str, str]]:
    with (run / "log.csv").open() as f:
        return list(csv.DictReader(f))


def assert_logs_close(a: Path, b: Path, skip: tuple[str, ...] = ()) -> None:
    ra, rb = log_rows(a), log_rows(b)
    assert len(ra) == len(rb) and ra[0].keys() == rb[0].keys()
    for x, y in zip(ra, rb):
        for key in x:
            if key not in skip:
                assert float(x[key]) == pytest.approx(float(y[key]), rel=1e-5, abs=1e-7), key


@pytest.mark.slow
def test_ddp_gradient_equals_the_full_batch_gradient(ddp: Path) -> None:
    grads = load_file(str(ddp / "grads.safetensors"))
    for case in ("mapper-nogt", "mapper-one", "predictor"):
        names = [k.split("/", 2)[2] for k in grads if k.startswith(f"{case}/one/")]
        one = torch.cat([grads[f"{case}/one/{n}"].flatten() for n in names])
        got = torch.cat([grads[f"{case}/ddp/{n}"].flatten() for n in names])
        err = float((got - one).abs().max() / one.abs().max())
        print(f"{case}: max |g_ddp - g_one| / max |g_one| = {err:.2e}")
        assert err <= GRAD_RTOL, case


@pytest.mark.slow
def test_mapper_ddp_equals_one_process(single: Path, ddp: Path) -> None:
    one, two = single / "m-single", ddp / "m-ddp"
    # rank 0 alone wrote: one log row per step, the same checkpoints, every rank's RNG state
    assert_logs_close(one, two, skip=("frames_per_s",))
    names = [c.name for c in list_checkpoints(one / "checkpoints")]
    assert names == [c.name for c in list_checkpoints(two / "checkpoints")] and names
    ck_one, ck_two = latest_checkpoint(one / "checkpoints"), latest_checkpoint(two / "checkpoints")
    assert ck_one is not None and ck_two is not None
    assert set(ck_one.extra) == {"rng/torch"}
    assert set(ck_two.extra) == {"rng/torch", "rng/torch/rank-1"}
    # the trained models compute the same function
    m_one, cfg, _ = load_mapper_run(one)
    m_two, _, _ = load_mapper_run(two)
    ds = MapDataset(ddp / "mdata")
    whole = collate([ds[i] for i in range(len(ds))])
    with torch.no_grad():
        for oa, ob in zip(m_one.forward_batch(whole), m_two.forward_batch(whole)):
            for field in ("logits", "points", "extra"):
                x, y = getattr(oa, field), getattr(ob, field)
                scale = max(1.0, float(x.abs().max()))  # points are metres, up to 30 m
                assert float((x - y).abs().max()) <= OUT_ATOL * scale, field
    decay, no_decay = parameter_groups(m_one)
    rms = adam_rms(ck_one, decay + no_decay)
    signal, noise, frac = compare_weights(ck_one.model, ck_two.model, rms)
    print(f"mapper weights: {signal:.2e}, {noise:.2e} in the {frac:.1%} weak-gradient coords")
    assert signal <= WEIGHT_ATOL
    assert noise <= 2 * ADAM_STEP * ck_one.step * cfg.train.lr


@pytest.mark.slow
def test_predictor_ddp_equals_one_process(single: Path, ddp: Path) -> None:
    one, two = single / "p-single", ddp / "p-ddp"
    assert_logs_close(one, two)
    m_one, cfg, _ = load_predictor(one)
    m_two, _, _ = load_predictor(two)
    ds = predictor_dataset(cfg, ddp / "pdata", "gt")
    batch = collate_predictor([ds[i] for i in range(len(ds))], cfg.model.map_rank)
    with torch.no_grad():
        fa, fb = m_one(batch.inputs), m_two(batch.inputs)
    mask = batch.inputs.agent_mask
    # mode probabilities, not logits: a shift of all logits (a null direction) changes nothing
    for field in ("loc", "scale", "probs"):
        x, y = getattr(fa, field)[mask], getattr(fb, field)[mask]
        assert float((x - y).abs().max()) <= OUT_ATOL, field
    ck_one, ck_two = latest_checkpoint(one / "ckpt"), latest_checkpoint(two / "ckpt")
    assert ck_one is not None and ck_two is not None
    rms = adam_rms(ck_one, [n for n, _ in m_one.named_parameters()])
    signal, noise, frac = compare_weights(ck_one.model, ck_two.model, rms)
    print(f"predictor weights: {signal:.2e}, {noise:.2e} in the {frac:.1%} weak-gradient coords")
    assert signal <= WEIGHT_ATOL
    assert noise <= 2 * ADAM_STEP * ck_one.step * cfg.train.lr


@pytest.mark.slow
def test_ddp_resume_equals_uninterrupted(ddp: Path) -> None:
    for a, b in (("m-ddp", "m-resume"), ("pdrop-ddp", "pdrop-killed")):
        assert (ddp / a / "model.safetensors").read_bytes() == (
            ddp / b / "model.safetensors"
        ).read_bytes(), b
        assert_logs_close(ddp / a, ddp / b, skip=("frames_per_s",))
    # with dropout, rank 1 draws its own masks and resumes its own RNG stream
    ck = latest_checkpoint(ddp / "pdrop-ddp" / "ckpt")
    assert ck is not None and not torch.equal(ck.extra["rng/torch"], ck.extra["rng/torch/rank-1"])


@pytest.mark.parametrize("what", ["mapper", "predictor"])
def test_batch_not_divisible_by_world_is_one_line(ws: Path, what: str, monkeypatch, capsys):
    # The check runs before any process group exists, so torchrun's variables are enough.
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    if what == "mapper":
        args = ["train", "mapper", "--config", str(ws / "m3.toml"), "--data", str(ws / "mdata"),
                "--out", str(ws / "bad"), "--quiet"]  # fmt: skip
    else:
        args = predictor_cli(ws, "p3.toml", "bad")
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err
    assert "train.batch_size = 3 is not divisible by the 2 processes" in err
    assert not (ws / "bad").exists()


# --- helpers ---------------------------------------------------------------------------------


def test_rank_slices_tile_the_batch_contiguously() -> None:
    for world in (1, 2, 3, 4):
        for n in range(0, 11):
            parts = [list(range(n))[rank_slice(n, world, r)] for r in range(world)]
            assert [i for part in parts for i in part] == list(range(n))
            assert max(map(len, parts)) - min(map(len, parts)) <= 1
    ctx = DistContext(Launch(2, 0, 0), torch.device("cpu"))
    assert ctx.shard([7, 8, 9, 10]) == ([7, 8], True)
    assert ctx.shard([7]) == ([7], False)  # an empty slice: the last item, weighted 0
    assert DistContext(Launch(2, 1, 1), torch.device("cpu")).shard([7]) == ([7], True)


def test_launch_from_the_environment() -> None:
    assert current_launch({}) == Launch(1, 0, 0)
    got = current_launch({"WORLD_SIZE": "4", "RANK": "2", "LOCAL_RANK": "0"})
    assert got == Launch(4, 2, 0) and got.enabled
    for env in (
        {"WORLD_SIZE": "2", "RANK": "x", "LOCAL_RANK": "0"},
        {"WORLD_SIZE": "2", "RANK": "2", "LOCAL_RANK": "0"},
        {"WORLD_SIZE": "2", "LOCAL_RANK": "0"},
    ):
        with pytest.raises(ConfigError, match="RANK"):
            current_launch(env)


def test_one_process_is_the_identity() -> None:
    import torch.distributed as dist

    with distributed(torch.device("cpu"), Launch()) as ctx:
        assert not dist.is_initialized() and ctx.is_main and ctx.world_size == 1
        model = torch.nn.Linear(2, 1)
        assert ctx.wrap(model) is model
        assert ctx.shard([1, 2, 3]) == ([1, 2, 3], True)
        terms = {"total": torch.tensor(2.5), "a": torch.tensor(1.5)}
        loss, values = ctx.reduce_loss(terms, "total", 7, True, None)
        assert loss is terms["total"] and values == {"total": 2.5, "a": 1.5}
        assert ctx.all_reduce_sum([1.0, 2.0]) == [1.0, 2.0]
        assert torch.equal(ctx.rng_state()["rng/torch"], torch.get_rng_state())
        before = torch.get_rng_state()
        ctx.reseed(5)  # rank 0 keeps its stream
        assert torch.equal(torch.get_rng_state(), before)


if __name__ == "__main__":
    _worker(Path(sys.argv[1]))
