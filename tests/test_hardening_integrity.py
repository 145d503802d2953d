"""The bad-input matrix of issue 30, items 1 and 2: every load checks integrity (run weights,
export shards, dataset shards), and no output clobbers a run of another kind, a device node
or the current directory. Each case is a one-line error, exit 2, nothing written or changed."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest

from simbench.bench.reference import REFERENCE_ROOT, install_reference
from simbench.cli import main
from simbench.cli_args import directory_kind, output_dir, output_path
from simbench.errors import DataError, InputFileError
from simbench.io import atomic_write_bytes
from simbench.models.mapper.run import load_mapper_run
from simbench.models.predictor.run import load_predictor
from tests.hardening_matrix import (
    copy_with,
    edit_json,
    flip_byte,
    inject_nan,
    make_workspace,
    run_refused,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")
PREDICTOR_TOML = str(Path(__file__).resolve().parents[1] / "models" / "predictor-lrpd.toml")


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return make_workspace(tmp_path_factory.mktemp("integrity"))


def _eval_pred(run: str, *extra: str) -> list[str]:
    return ["eval", "predictor", run, "--data", str(Path(run).parent / "data"), "--maps", "gt",
            *extra]  # fmt: skip


def _train_pred(w: Path, maps: str, out: str = "n") -> list[str]:
    return ["train", "predictor", "--config", PREDICTOR_TOML, "--data", str(w / "data"),
            "--maps", maps, "--out", str(w / out), "--quiet"]  # fmt: skip


def _shard(name: str) -> Callable[[dict], None]:
    return lambda m: m["shards"][0].update(file=name)


CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    # 1. integrity: run weights
    "reference-predictor-flipped-byte": (
        lambda w: _eval_pred(copy_with(w / "pred", w / "p1", flip_byte("model.safetensors"))),
        "sha256 mismatch",
    ),
    "predictor-without-checksum": (
        lambda w: _eval_pred(copy_with(w / "pred", w / "p2",
                                       lambda d: (d / "reference.json").unlink())),
        "no recorded sha256",
    ),
    "predictor-checksum-not-a-string": (
        lambda w: _eval_pred(copy_with(w / "pred", w / "p3", edit_json(
            "reference.json", lambda m: m.update(weights_sha256=5)))),
        "no recorded sha256",
    ),
    "mapper-flipped-byte": (
        lambda w: ["eval", "mapper", copy_with(w / "run", w / "r1", flip_byte("model.safetensors")),
                   "--data", str(w / "data")],
        "sha256 mismatch",
    ),
    "mapper-without-checksum": (
        lambda w: ["eval", "mapper", copy_with(w / "run", w / "r2", edit_json(
            "model.json", lambda m: m.pop("sha256"))), "--data", str(w / "data")],
        "no recorded sha256",
    ),
    "mapper-checkpoint-without-checksum": (  # no final weights: the newest checkpoint loads
        lambda w: ["export", "mapper", copy_with(w / "run", w / "r3", _checkpoint_only),
                   "--data", str(w / "data"), "--out", str(w / "n")],
        "no recorded sha256",
    ),
    # 1. integrity: the mapper export's shards
    "export-shard-parent-path": (
        lambda w: _train_pred(w, copy_with(w / "exp", w / "x1", edit_json(
            "manifest.json", _shard("../data/shard-00000.npz")))),
        "not a plain file name",
    ),
    "export-shard-absolute-path": (
        lambda w: _train_pred(w, copy_with(w / "exp", w / "x2", edit_json(
            "manifest.json", _shard(str(w / "exp" / "shard-00000.npz"))))),
        "not a plain file name",
    ),
    "export-shard-dotdot": (
        lambda w: _train_pred(w, copy_with(w / "exp", w / "x3", edit_json(
            "manifest.json", _shard("..")))),
        "not a plain file name",
    ),
    "export-shard-flipped-byte": (
        lambda w: _eval_pred(str(w / "pred"), "--maps", copy_with(
            w / "exp", w / "x4", flip_byte("shard-00000.npz"))),
        "sha256 differs",
    ),
    "export-shard-without-sha": (
        lambda w: _train_pred(w, copy_with(w / "exp", w / "x5", edit_json(
            "manifest.json", lambda m: m["shards"][0].pop("sha256")))),
        "has no sha256",
    ),
    # 1. integrity: dataset shards, for every reader
    "plot-shard-with-nan": (
        lambda w: ["plot", copy_with(w / "data", w / "d1", inject_nan()), "--out",
                   str(w / "f.png")],
        "checksum differs",
    ),
    "eval-mapper-shard-with-nan": (
        lambda w: ["eval", "mapper", str(w / "run"), "--data",
                   copy_with(w / "data", w / "d2", inject_nan())],
        "checksum differs",
    ),
    "train-predictor-shard-with-nan": (
        lambda w: ["train", "predictor", "--config", PREDICTOR_TOML, "--data",
                   copy_with(w / "data", w / "d3", inject_nan()), "--maps", "gt", "--out",
                   str(w / "n"), "--quiet"],
        "checksum differs",
    ),
    "plot-mapper-shard-with-nan": (
        lambda w: ["plot-mapper", str(w / "run"), "--data",
                   copy_with(w / "data", w / "d4", inject_nan()), "--out", str(w / "f.png")],
        "checksum differs",
    ),
    # 2. outputs that would clobber another kind of directory
    "train-predictor-into-a-mapper-run": (
        lambda w: _train_pred(w, "gt", out="run"), "holds a mapper run"
    ),
    "train-predictor-into-an-export": (
        lambda w: _train_pred(w, "gt", out="exp"), "holds a mapper export"
    ),
    "train-predictor-into-a-dataset": (
        lambda w: _train_pred(w, "gt", out="data"), "holds a dataset"
    ),
    "train-mapper-into-a-predictor-run": (
        lambda w: ["train", "mapper", "--config", str(w / "m.toml"), "--data", str(w / "data"),
                   "--out", str(w / "pred"), "--resume", "--quiet"],
        "holds a predictor run",
    ),
    "generate-into-a-mapper-run": (
        lambda w: ["generate", "--scenario", "correlated", "--out", str(w / "run")],
        "holds a mapper run",
    ),
    "generate-into-an-export": (
        lambda w: ["generate", "--scenario", "correlated", "--out", str(w / "exp")],
        "holds a mapper export",
    ),
    "export-into-a-dataset": (
        lambda w: ["export", "mapper", str(w / "run"), "--data", str(w / "data"), "--out",
                   str(w / "data")],
        "holds a dataset",
    ),
    "bench-into-a-mapper-run": (
        lambda w: ["bench", "--preset", "quick", "--out", str(w / "run")], "holds a mapper run"
    ),
    # 2. outputs onto a non-regular file (a FIFO here; /dev/null is the same case)
    "scenes-out-fifo": (
        lambda w: ["scenes", "simulate", "--out", str(w / "fifo")], "not a regular file"
    ),
    "rollout-out-fifo": (
        lambda w: ["rollout", "--episodes", "1", "--out", str(w / "fifo")], "not a regular file"
    ),
    "rollout-csv-fifo": (
        lambda w: ["rollout", "--episodes", "1", "--csv", str(w / "fifo")],
        "not a regular file",
    ),
    "plot-out-fifo": (
        lambda w: ["plot", str(w / "data"), "--out", str(w / "fifo")], "not a regular file"
    ),
    # 2. empty output paths (would write into the current directory)
    "generate-out-empty": (
        lambda w: ["generate", "--scenario", "correlated", "--out", ""], "empty path"
    ),
    "export-out-empty": (
        lambda w: ["export", "mapper", str(w / "run"), "--data", str(w / "data"), "--out", ""],
        "empty path",
    ),
    "train-mapper-out-empty": (
        lambda w: ["train", "mapper", "--config", str(w / "m.toml"), "--data", str(w / "data"),
                   "--out", "", "--quiet"],
        "empty path",
    ),
    "train-predictor-out-empty": (
        lambda w: ["train", "predictor", "--config", PREDICTOR_TOML, "--data", str(w / "data"),
                   "--maps", "gt", "--out", " ", "--quiet"],
        "empty path",
    ),
    "rollout-out-empty": (lambda w: ["rollout", "--episodes", "1", "--out", ""], "empty path"),
    "rollout-csv-empty": (lambda w: ["rollout", "--episodes", "1", "--csv", ""], "empty path"),
    "scenes-out-empty": (lambda w: ["scenes", "simulate", "--out", ""], "empty path"),
    "roads-workdir-empty": (
        lambda w: ["roads", "stats", "--source", "procedural", "--workdir", ""], "empty path"
    ),
    "bench-out-empty": (lambda w: ["bench", "--preset", "quick", "--out", ""], "empty path"),
}  # fmt: skip


def _checkpoint_only(d: Path) -> None:
    """The run without its final weights, and its newest checkpoint without checksums."""
    import json

    (d / "model.json").unlink()
    (d / "model.safetensors").unlink()
    state = sorted((d / "checkpoints").iterdir())[-1] / "state.json"
    data = json.loads(state.read_text())
    data.pop("files")
    state.write_text(json.dumps(data))


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_a_one_line_error_that_changes_nothing(ws, case, capsys, monkeypatch):
    monkeypatch.chdir(ws)  # an empty path would write here: the snapshot would show it
    build, message = CASES[case]
    line = run_refused(build(ws), ws, capsys)
    assert message in line, line
    assert not (ws / "n").exists()


def test_the_shipped_references_carry_checksums_and_load_without_trust(tmp_path):
    for ref in sorted((REFERENCE_ROOT / "quick").iterdir()):
        if ref.name.startswith("mapper-"):
            load_mapper_run(ref)
        else:
            load_predictor(ref)
        work = tmp_path / ref.name
        install_reference(ref, work)  # what the bench installs must verify too
        (load_mapper_run if ref.name.startswith("mapper-") else load_predictor)(work)


def test_trust_unverified_loads_weights_without_a_checksum_but_never_wrong_ones(ws, capsys):
    run = copy_with(ws / "pred", ws / "t1", lambda d: (d / "reference.json").unlink())
    assert main([*_eval_pred(run), "--trust-unverified", "--json"]) == 0
    bad = copy_with(ws / "pred", ws / "t2", flip_byte("model.safetensors"))
    with pytest.raises(DataError, match="sha256 mismatch"):
        load_predictor(bad, trust_unverified=True)
    mapper = copy_with(ws / "run", ws / "t3", edit_json("model.json", lambda m: m.pop("sha256")))
    load_mapper_run(mapper, trust_unverified=True)


def test_an_export_shard_is_hashed_once_however_often_it_is_read(ws, monkeypatch):
    import hashlib

    from simbench.models.predictor.data import PredictionStore

    calls = []
    real = hashlib.sha256
    monkeypatch.setattr(hashlib, "sha256", lambda *a: calls.append(1) or real(*a))
    store = PredictionStore(ws / "exp")
    for frame in list(store._index)[:4]:
        store.get(frame)
    assert len(calls) == len(store._shards)  # once per shard, not per read


def test_writers_refuse_to_replace_a_device_node_and_output_kinds_are_told_apart(ws):
    with pytest.raises(InputFileError, match="not a regular file"):
        output_path("/dev/null")
    with pytest.raises(InputFileError, match="not a regular file"):
        atomic_write_bytes(ws / "fifo", b"x")  # the library writers too, not only the CLI
    assert os.path.exists("/dev/null") and not os.path.isfile("/dev/null")
    kinds = {name: directory_kind(ws / name) for name in ("data", "run", "exp", "pred", "m.toml")}
    assert kinds == {
        "data": "dataset",
        "run": "mapper run",
        "exp": "mapper export",
        "pred": "predictor run",
        "m.toml": None,
    }
    assert output_dir(ws / "run", kind="mapper run") == ws / "run"  # its own kind: resumable
