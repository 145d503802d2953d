"""The bad-input matrix of issue 16: every case is a one-line `simbench: error:` with exit 2 —
no traceback, and no exit 0 with a wrong or empty result."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import pytest

import simbench.env  # noqa: F401  (registers the ids)
from simbench.cli import main
from simbench.data.generate import generate_dataset
from simbench.data.journal import JOURNAL_NAME
from simbench.data.manifest import fingerprint
from simbench.errors import ConfigError
from tests.test_data_sources import tiny_scenario
from tests.test_mapper_synth import write_synthetic_dataset
from tests.test_mapper_train import CONFIG

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """A synthetic dataset with a tiny trained mapper, a generated dataset, odd files."""
    root = tmp_path_factory.mktemp("bad-inputs")
    write_synthetic_dataset(root / "data", frames=6, seed=1, per_shard=4)
    (root / "m.toml").write_text(CONFIG.format(head="lrpd").replace("epochs = 2", "epochs = 1"))
    argv = ["train", "mapper", "--config", str(root / "m.toml"), "--data", str(root / "data"),
            "--out", str(root / "run"), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    generate_dataset(tiny_scenario(scenes=3, per_shard=1), root / "gen", progress=False)
    (root / "latin1.toml").write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    (root / "afile").write_text("x")
    return root


def _edit_json(src: Path, dst: Path, name: str, edit: Callable[[dict], object]) -> str:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    data = json.loads((dst / name).read_text())
    edit(data)
    (dst / name).write_text(json.dumps(data))
    return str(dst)


def _raw(src: Path, dst: Path, name: str, text: str) -> str:
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    (dst / name).write_text(text)
    return str(dst)


def _too_many_keyframes(m: dict) -> None:
    m["shards"][0]["counts"]["keyframes"] += 40
    m["totals"]["keyframes"] += 40


def _other_bev(m: dict) -> None:
    m["config"]["patch"]["bev"]["x_max"] = 40.0


# name -> (argv built from the workspace, a piece of the expected message)
CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    # TOML that is not UTF-8
    "toml-latin1-train": (
        lambda w: ["train", "mapper", "--config", str(w / "latin1.toml"), "--data",
                   str(w / "data"), "--out", str(w / "n"), "--quiet"],
        "not UTF-8",
    ),
    "toml-latin1-generate": (
        lambda w: ["generate", "--scenario", str(w / "latin1.toml"), "--out", str(w / "n")],
        "not UTF-8",
    ),
    "toml-latin1-rollout": (
        lambda w: ["rollout", "--scenario", str(w / "latin1.toml"), "--episodes", "1"],
        "not UTF-8",
    ),
    # negative seeds
    "seed-roads-show": (
        lambda w: ["roads", "show", "--source", "procedural", "--seed", "-1", "--out",
                   str(w / "r.png")],
        "--seed",
    ),
    "seed-roads-stats": (lambda w: ["roads", "stats", "--seed", "-1"], "--seed"),
    "seed-scenes": (
        lambda w: ["scenes", "simulate", "--seed", "-1", "--out", str(w / "s.npz")], "--seed"
    ),
    "seed-train": (
        lambda w: ["train", "mapper", "--config", str(w / "m.toml"), "--data", str(w / "data"),
                   "--out", str(w / "n"), "--seed", "-1", "--quiet"],
        "--seed",
    ),
    "seed-rollout": (lambda w: ["rollout", "--episodes", "1", "--seed", "-1"], "--seed"),
    "seed-generate": (
        lambda w: ["generate", "--scenario", "correlated", "--out", str(w / "n"), "--seed", "-2"],
        "--seed",
    ),
    # output paths
    "workdir-is-a-file": (
        lambda w: ["roads", "stats", "--source", "procedural", "--workdir", str(w / "afile")],
        "is a file",
    ),
    "workdir-below-a-file": (
        lambda w: ["scenes", "simulate", "--workdir", str(w / "afile" / "sub"), "--out",
                   str(w / "s.npz")],
        "below the file",
    ),
    "scenes-out-is-a-dir": (
        lambda w: ["scenes", "simulate", "--out", str(w)], "output is a directory"
    ),
    "scenes-out-dir-missing": (
        lambda w: ["scenes", "simulate", "--out", str(w / "no" / "s.npz")], "does not exist"
    ),
    "rollout-out-is-a-dir": (
        lambda w: ["rollout", "--episodes", "1", "--out", str(w)], "output is a directory"
    ),
    "train-out-is-a-file": (
        lambda w: ["train", "mapper", "--config", str(w / "m.toml"), "--data", str(w / "data"),
                   "--out", str(w / "afile"), "--quiet"],
        "is a file",
    ),
    "export-out-is-a-file": (
        lambda w: ["export", "mapper", str(w / "run"), "--data", str(w / "data"), "--out",
                   str(w / "afile")],
        "is a file",
    ),
    "png-out-is-a-dir": (lambda w: ["plot", str(w / "data"), "--out", str(w)], "is a directory"),
    "png-out-without-suffix": (
        lambda w: ["plot", str(w / "data"), "--out", str(w / "figure")], "must be a .png"
    ),
    "plot-mapper-out-is-a-dir": (
        lambda w: ["plot-mapper", str(w / "run"), "--data", str(w / "data"), "--out", str(w)],
        "is a directory",
    ),
    "roads-show-out-is-a-dir": (
        lambda w: ["roads", "show", "--source", "procedural", "--out", str(w)], "is a directory"
    ),
    "png-name-too-long": (  # the OS refuses the file: one line, not an OSError traceback
        lambda w: ["plot", str(w / "data"), "--out", str(w / ("x" * 300 + ".png"))],
        "too long",
    ),
    # manifests that are valid JSON but wrong in content
    "manifest-missing-total": (
        lambda w: ["inspect", _edit_json(w / "gen", w / "g1", "manifest.json",
                                         lambda m: m["totals"].pop("keyframes"))],
        "totals.keyframes",
    ),
    "manifest-negative-count": (
        lambda w: ["inspect", _edit_json(w / "gen", w / "g2", "manifest.json",
                                         lambda m: m["shards"][0]["counts"].update(agents=-1))],
        "negative count",
    ),
    "manifest-counts-beyond-the-shards": (
        lambda w: ["plot", _edit_json(w / "gen", w / "g3", "manifest.json", _too_many_keyframes),
                   "--frame", "5", "--out", str(w / "p.png")],
        "the manifest says",
    ),
    "manifest-shards-not-a-list": (
        lambda w: ["inspect", _edit_json(w / "gen", w / "g4", "manifest.json",
                                         lambda m: m.update(shards={}))],
        "must be a list",
    ),
    "manifest-shard-path-escapes": (
        lambda w: ["inspect", _edit_json(w / "gen", w / "g5", "manifest.json",
                                         lambda m: m["shards"][0].update(file="../x.npz"))],
        "not a plain file name",
    ),
    "manifest-without-patch": (
        lambda w: ["inspect", _edit_json(w / "gen", w / "g6", "manifest.json",
                                         lambda m: m["config"].pop("patch"))],
        "patch",
    ),
    "manifest-without-noise": (  # the synthetic dataset has none: inspect cannot check it
        lambda w: ["inspect", str(w / "data")],
        "no [noise] table",
    ),
    # damaged runs
    "model-json-a-list": (
        lambda w: ["eval", "mapper", _raw(w / "run", w / "r1", "model.json", "[]"), "--data",
                   str(w / "data")],
        "damaged",
    ),
    "model-json-without-config": (
        lambda w: ["eval", "mapper", _edit_json(w / "run", w / "r2", "model.json",
                                                lambda m: m.pop("config")),
                   "--data", str(w / "data")],
        "damaged",
    ),
    # numbers and devices
    "eval-batch-size-0": (
        lambda w: ["eval", "mapper", str(w / "run"), "--data", str(w / "data"), "--batch-size",
                   "0"],
        "--batch-size",
    ),
    "eval-batch-size-negative": (
        lambda w: ["eval", "mapper", str(w / "run"), "--data", str(w / "data"), "--batch-size",
                   "-1"],
        "--batch-size",
    ),
    "export-batch-size-negative": (
        lambda w: ["export", "mapper", str(w / "run"), "--data", str(w / "data"), "--out",
                   str(w / "e"), "--batch-size", "-1"],
        "--batch-size",
    ),
    "plot-mapper-samples-beyond-memory": (
        lambda w: ["plot-mapper", str(w / "run"), "--data", str(w / "data"), "--out",
                   str(w / "pm.png"), "--samples", "1000000000000"],
        "--samples",
    ),
    "plot-mapper-threshold-nan": (
        lambda w: ["plot-mapper", str(w / "run"), "--data", str(w / "data"), "--out",
                   str(w / "pm.png"), "--threshold", "nan"],
        "--threshold",
    ),
    "plot-mapper-threshold-5": (
        lambda w: ["plot-mapper", str(w / "run"), "--data", str(w / "data"), "--out",
                   str(w / "pm.png"), "--threshold", "5"],
        "--threshold",
    ),
    "device-meta-train": (
        lambda w: ["train", "mapper", "--config", str(w / "m.toml"), "--data", str(w / "data"),
                   "--out", str(w / "n"), "--device", "meta", "--quiet"],
        "--device",
    ),
    "device-mps-eval": (
        lambda w: ["eval", "mapper", str(w / "run"), "--data", str(w / "data"), "--device",
                   "mps"],
        "--device",
    ),
    "ego-nan": (
        lambda w: ["roads", "show", "--source", "procedural", "--ego", "nan,0,0", "--out",
                   str(w / "r.png")],
        "finite",
    ),
    # a mapper on a dataset with another BEV range
    "bev-mismatch-eval": (
        lambda w: ["eval", "mapper", str(w / "run"), "--data",
                   _edit_json(w / "data", w / "d1", "manifest.json", _other_bev)],
        "BEV range",
    ),
    "bev-mismatch-export": (
        lambda w: ["export", "mapper", str(w / "run"), "--data",
                   _edit_json(w / "data", w / "d2", "manifest.json", _other_bev),
                   "--out", str(w / "e2")],
        "BEV range",
    ),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_a_one_line_error(ws: Path, case: str, capsys) -> None:
    build, message = CASES[case]
    argv = build(ws)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors exit from inside parse_args
        code = exc.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("simbench: error:")]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert message in lines[0], lines[0]
    assert not (ws / "n").exists()  # nothing was half made
    assert not list(ws.glob("*.png")) and not (ws / "e").exists()


def test_the_env_refuses_a_map_rank_above_2n():
    with pytest.raises(ConfigError, match="exceeds 2N = 40"):
        gym.make("simbench/ClosedLoop-v0", config={"map_rank": 41})


def test_a_damaged_journal_line_in_the_middle_resumes_to_the_same_bytes(ws: Path) -> None:
    reference = {p.name: p.read_bytes() for p in sorted((ws / "gen").iterdir())}
    root = ws / "resume"
    shutil.rmtree(root, ignore_errors=True)
    shutil.copytree(ws / "gen", root)
    manifest = json.loads((root / "manifest.json").read_text())
    records = [json.dumps(s, sort_keys=True) for s in manifest["shards"]]
    header = json.dumps({"fingerprint": fingerprint(manifest["config"], manifest["root_seed"])})
    # An unfinished run: shard 1 on disk but its journal line damaged, shard 2 not made yet.
    (root / "manifest.json").unlink()
    (root / "shard-00002.npz").unlink()
    lines = [header, records[0], records[1][:25] + "#garbage", ""]
    (root / JOURNAL_NAME).write_text("\n".join(lines))
    result = generate_dataset(tiny_scenario(scenes=3, per_shard=1), root, progress=False)
    assert (result.written, result.reused) == (2, 1)
    assert {p.name: p.read_bytes() for p in sorted(root.iterdir())} == reference


def test_no_pickle_on_write_either(tmp_path: Path) -> None:
    import numpy as np

    from simbench.io import atomic_savez

    with pytest.raises(ValueError, match="allow_pickle=False"):
        atomic_savez(tmp_path / "x.npz", {"a": np.array([{"code": 1}], dtype=object)})
    assert not list(tmp_path.iterdir())  # nothing left behind, not even the temp file


@pytest.mark.slow
def test_a_write_the_os_refuses_is_one_line_and_leaves_no_partial_plot(ws: Path) -> None:
    # A file-size limit makes the PNG write fail the way a full disk does (an OSError from
    # write), without root or a real full disk.
    import subprocess
    import sys

    script = (
        "import resource, signal, sys\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))\n"
        "from simbench.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    out = ws / "limited"
    out.mkdir(exist_ok=True)
    argv = ["plot", str(ws / "data"), "--frame", "0", "--out", str(out / "frame.png")]
    done = subprocess.run(
        [sys.executable, "-c", script, *argv], capture_output=True, text=True, timeout=1800
    )
    lines = [line for line in done.stderr.splitlines() if line.startswith("simbench: error:")]
    assert done.returncode == 2, done.stderr
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert "too large" in lines[0].lower()
    assert not list(out.iterdir())  # no half-written PNG, no temp file
