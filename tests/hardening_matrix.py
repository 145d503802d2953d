"""Shared parts of the bad-input matrices (issues 16 and 30): a workspace with a dataset, a
trained tiny mapper, its export and a copy of a shipped reference predictor; and the check
that a case is a one-line `simbench: error:` with exit status 2 that wrote and changed
nothing."""

from __future__ import annotations

import dataclasses
import json
import shutil
import stat
from collections.abc import Callable
from pathlib import Path

import numpy as np

from simbench.cli import main
from simbench.data.shard import ShardReader, write_shard
from tests.test_mapper_synth import write_synthetic_dataset
from tests.test_mapper_train import CONFIG

REFERENCE_PREDICTOR = Path(__file__).resolve().parents[1] / "models/reference/quick/predictor-lrpd"


def make_workspace(root: Path) -> Path:
    """`root` with: data/ (6 synthetic keyframes, 2 shards), m.toml + run/ (a trained LRPD
    mapper), exp/ (its export of data/), pred/ (a copy of a shipped reference predictor),
    afile, empty.toml, fifo (a named pipe: a non-regular output)."""
    write_synthetic_dataset(root / "data", frames=6, seed=1, per_shard=4)
    (root / "m.toml").write_text(CONFIG.format(head="lrpd").replace("epochs = 2", "epochs = 1"))
    argv = ["train", "mapper", "--config", str(root / "m.toml"), "--data", str(root / "data"),
            "--out", str(root / "run"), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    argv = ["export", "mapper", str(root / "run"), "--data", str(root / "data"), "--out",
            str(root / "exp")]  # fmt: skip
    assert main(argv) == 0
    shutil.copytree(REFERENCE_PREDICTOR, root / "pred")
    (root / "afile").write_text("x")
    (root / "empty.toml").write_text("# nothing set\n\n")
    import os

    os.mkfifo(root / "fifo")
    return root


def copy_with(src: Path, dst: Path, edit: Callable[[Path], object]) -> str:
    """A fresh copy of directory `src` at `dst`, changed by `edit(dst)`."""
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(src, dst)
    edit(dst)
    return str(dst)


def edit_json(name: str, change: Callable[[dict], object]) -> Callable[[Path], None]:
    def edit(d: Path) -> None:
        data = json.loads((d / name).read_text())
        change(data)
        (d / name).write_text(json.dumps(data))

    return edit


def write_text(name: str, text: str) -> Callable[[Path], None]:
    return lambda d: (d / name).write_text(text)


def flip_byte(name: str, offset: int = -100) -> Callable[[Path], None]:
    def edit(d: Path) -> None:
        raw = bytearray((d / name).read_bytes())
        raw[offset] ^= 0x01
        (d / name).write_bytes(bytes(raw))

    return edit


def inject_nan(name: str = "shard-00000.npz") -> Callable[[Path], None]:
    """Rewrite dataset shard `name` as a valid shard whose first observed point is NaN."""

    def edit(d: Path) -> None:
        reader = ShardReader(d / name)
        keyframes = [reader.read(k) for k in range(len(reader))]
        reader.close()
        points = keyframes[0].obs_points.copy()
        points[0, 0, 0] = np.nan
        keyframes[0] = dataclasses.replace(keyframes[0], obs_points=points)
        write_shard(d / name, keyframes)

    return edit


DEEP = "[" * 100_000 + "]" * 100_000  # a RecursionError in json.loads


def snapshot(root: Path) -> dict[str, tuple[int, int, int]]:
    """Every path under `root` with its type, size and mtime: equal snapshots mean nothing
    was written, replaced or removed."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[str(p.relative_to(root))] = (stat.S_IFMT(st.st_mode), st.st_size, st.st_mtime_ns)
    return out


def run_refused(argv: list[str], ws: Path, capsys) -> str:
    """Run `argv`; assert exit 2 with one `simbench: error:` line and no traceback, and that
    nothing under `ws` changed. Returns the error line."""
    before = snapshot(ws)
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own errors exit from inside parse_args
        code = exc.code
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("simbench: error:")]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    after = snapshot(ws)
    changed = sorted(set(before.items()) ^ set(after.items()))
    assert not changed, f"the refusal changed {changed[:5]}"
    return lines[0]
