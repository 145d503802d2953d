"""`simbench generate | inspect | plot`: determinism, resumability, bad input, the real pipeline."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest

from simbench.cli import main
from simbench.data import open_dataset
from simbench.data.generate import generate_dataset, with_overrides
from simbench.data.journal import JOURNAL_NAME, Journal
from simbench.data.manifest import COUNT_KEYS, ShardRecord, fingerprint, fingerprint_difference
from simbench.data.pipeline import SceneSeeds
from simbench.data.shard import file_sha256
from simbench.errors import DataError
from simbench.scenario import load_scenario
from simbench.sumo_install import SUMO_DISTRIBUTIONS, sumo_version
from tests.test_data_sources import PLUGIN, tiny_scenario

REPO = Path(__file__).resolve().parent.parent
# How long a wait may take before the test calls it a hang. The waits below end as soon as
# what they wait for happens; the cap only has to outlast a loaded machine (2 cores shared
# with other jobs, spawned workers that are still importing simbench), so it is generous.
HANG_S = 600.0

TINY_TOML = """
name = "tiny-cli"
seed = 3
[road]
source = "test-straight"
[traffic]
backend = "test-cv"
[traffic.test-cv]
duration_s = {duration}
[dataset]
scenes = {scenes}
scenes_per_shard = 1
[noise.rigid]
enabled = true
[noise.temporal]
enabled = true
"""


def dataset_bytes(root: Path) -> dict[str, bytes]:
    """Every file of a finished dataset, by name."""
    return {p.name: p.read_bytes() for p in sorted(root.iterdir())}


def run_cli(args: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(args)
    except SystemExit as stop:  # refused by the argument parser itself (bounded counts)
        code = stop.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, pattern: str) -> None:
    assert code == 2, err
    lines = [ln for ln in err.splitlines() if ln.startswith("simbench: error:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert pattern in lines[0], lines[0]


def test_scene_seeds_are_the_spawned_children_of_the_root_seed():
    children = np.random.SeedSequence(7).spawn(5)
    for i in (0, 4):
        expect = [np.random.default_rng(s).random() for s in children[i].spawn(3)]
        got = SceneSeeds.of(7, i)
        assert [got.road.random(), got.traffic.random(), got.noise.random()] == expect


def test_same_seed_same_bytes_whatever_the_workers(tmp_path):
    scenario = tiny_scenario(scenes=4, per_shard=1, noise={"temporal": {"enabled": True}})
    a = generate_dataset(scenario, tmp_path / "w1", workers=1, progress=False)
    b = generate_dataset(scenario, tmp_path / "w2", workers=2, plugins=[PLUGIN], progress=False)
    assert a.written == b.written == 4
    assert dataset_bytes(tmp_path / "w1") == dataset_bytes(tmp_path / "w2")
    assert sorted(dataset_bytes(tmp_path / "w1")) == [
        "manifest.json",
        *(f"shard-{i:05d}.npz" for i in range(4)),
    ]
    manifest = json.loads((tmp_path / "w1" / "manifest.json").read_text())
    assert manifest["schema_version"] == 1 and manifest["root_seed"] == 0
    assert manifest["config"]["noise"]["temporal"] == {"enabled": True, "rho": 0.8}
    assert manifest["config"]["traffic"]["params"] == {"duration_s": 6.0, "agents": 5}
    assert manifest["totals"]["keyframes"] == sum(
        s["counts"]["keyframes"] for s in manifest["shards"]
    )
    for shard in manifest["shards"]:
        assert file_sha256(tmp_path / "w1" / shard["file"]) == shard["sha256"]
    # A scene depends on (root seed, index) only: a smaller dataset shares its first shards.
    c = generate_dataset(with_overrides(scenario, scenes=2), tmp_path / "n2", progress=False)
    assert c.written == 2
    for name in ("shard-00000.npz", "shard-00001.npz"):
        assert (tmp_path / "n2" / name).read_bytes() == (tmp_path / "w1" / name).read_bytes()
    # Another seed, other bytes.
    d = generate_dataset(
        tiny_scenario(scenes=1, per_shard=1, seed=1), tmp_path / "s1", progress=False
    )
    assert d.manifest["shards"][0]["sha256"] != manifest["shards"][0]["sha256"]


def test_rerun_skips_intact_shards_and_remakes_damaged_ones(tmp_path):
    scenario = tiny_scenario(scenes=3, per_shard=1)
    generate_dataset(scenario, tmp_path, progress=False)
    reference = dataset_bytes(tmp_path)
    again = generate_dataset(scenario, tmp_path, progress=False)
    assert (again.written, again.reused) == (0, 3) and dataset_bytes(tmp_path) == reference
    (tmp_path / "shard-00001.npz").unlink()
    (tmp_path / "shard-00002.npz").write_bytes(b"truncated")
    (tmp_path / ".shard-00000.npz.abc.tmp").write_bytes(b"left by a killed run")
    repaired = generate_dataset(scenario, tmp_path, progress=False)
    assert (repaired.written, repaired.reused) == (2, 1)
    assert dataset_bytes(tmp_path) == reference  # the temp file is gone, the journal too


def test_journal_drops_a_torn_last_line_and_rejects_another_fingerprint(tmp_path):
    fp = fingerprint({"a": 1}, 0)
    journal = Journal.open(tmp_path, fp)
    rec = ShardRecord(0, "shard-00000.npz", (0, 1), "ab" * 32, 10, dict.fromkeys(COUNT_KEYS, 1))
    journal.record(rec)
    with open(tmp_path / JOURNAL_NAME, "ab") as f:
        f.write(b'{"index": 1, "fi')  # the process died mid-line
    reopened = Journal.open(tmp_path, fp)
    assert list(reopened.records) == [0] and reopened.records[0] == rec
    assert (tmp_path / JOURNAL_NAME).read_bytes().endswith(b"\n")
    with pytest.raises(DataError, match="different config.a"):
        Journal.open(tmp_path, fingerprint({"a": 2}, 0))


def test_the_fingerprint_records_the_sumo_version_and_compares_it_where_recorded():
    fp = fingerprint({"a": 1}, 0)
    installed = sumo_version()
    assert installed is not None  # SUMO is a dependency
    assert fp["sumo_version"] == installed
    for dist in SUMO_DISTRIBUTIONS:
        assert metadata.version(dist) in installed
    assert fingerprint_difference(fp, fingerprint({"a": 1}, 0)) is None
    assert fingerprint_difference({**fp, "sumo_version": "0.0.1"}, fp) == "sumo_version"
    # A dataset made before the version was recorded keeps its fingerprint.
    recorded_none = {k: v for k, v in fp.items() if k != "sumo_version"}
    assert fingerprint_difference(recorded_none, fp) is None
    assert fingerprint_difference(recorded_none, fingerprint({"a": 2}, 0)) == "config.a"


@pytest.mark.slow
def test_sigkill_mid_run_loses_nothing(tmp_path):
    """Kill `simbench generate` (the parent, as `kill -9` would) once the first shard is on
    disk; every shard visible by then is complete, the orphaned workers exit, and a rerun
    gives the bytes of an uninterrupted run."""
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_TOML.format(duration=12.0, scenes=6))
    reference = tmp_path / "reference"
    generate_dataset(load_scenario(toml), reference, progress=False)
    expected = dataset_bytes(reference)

    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "simbench.cli", "generate", "--scenario", str(toml)]
    cmd += ["--out", str(out), "--workers", "2", "--plugin", PLUGIN]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        cmd,
        cwd=REPO,
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + HANG_S
        # Wait until the first shard is journaled (it is renamed into place just before).
        journal = out / JOURNAL_NAME
        while not (journal.exists() and journal.read_bytes().count(b"\n") >= 2):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, f"no shard journaled in {HANG_S:g} s"
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(HANG_S) == -signal.SIGKILL
        # The orphaned spawn workers notice and exit (their watchdog polls once a second, and
        # one still importing simbench starts it only when done), leaving the group empty.
        deadline = time.monotonic() + HANG_S
        while True:
            try:
                os.killpg(proc.pid, 0)
            except ProcessLookupError:
                break
            assert time.monotonic() < deadline, f"orphaned workers still run after {HANG_S:g} s"
            time.sleep(0.05)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.stderr.close()
    assert not (out / "manifest.json").exists() and (out / JOURNAL_NAME).exists()
    seen = {p.name for p in out.glob("shard-*.npz")}
    assert seen
    for name in seen:  # never a half-written shard under its final name
        assert (out / name).read_bytes() == expected[name]
    rerun = generate_dataset(load_scenario(toml), out, progress=False)
    # Journaled shards are kept; one renamed just before the kill but not yet journaled is
    # remade (same bytes).
    assert 0 < rerun.reused <= len(seen) and rerun.reused + rerun.written == 6
    assert dataset_bytes(out) == expected


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenes", "0"], "--scenes: must be an integer in [1, 10000000], got 0"),
        (["--workers", "0"], "--workers: must be an integer in [1, 1024], got 0"),
        (["--scenario", "no-such-preset"], "config file not found"),
    ],
)
def test_generate_rejects_bad_arguments(tmp_path, capsys, args, message):
    code, _, err = run_cli(["generate", "--out", str(tmp_path / "d"), *args], capsys)
    assert_one_line_error(code, err, message)
    assert not (tmp_path / "d").exists()


def test_generate_rejects_unusable_output_dirs(tmp_path, capsys):
    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_TOML.format(duration=6.0, scenes=1))
    base = ["generate", "--scenario", str(toml), "--plugin", PLUGIN]
    blocker = tmp_path / "file"
    blocker.write_text("x")
    code, _, err = run_cli([*base, "--out", str(blocker / "sub")], capsys)
    assert_one_line_error(code, err, "is below the file")
    code, _, err = run_cli([*base, "--out", str(blocker)], capsys)
    assert_one_line_error(code, err, "is a file")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    code, _, err = run_cli([*base, "--out", str(foreign)], capsys)
    assert_one_line_error(code, err, "not empty and holds no simbench dataset")

    out = tmp_path / "ds"
    assert run_cli([*base, "--out", str(out)], capsys)[0] == 0
    before = dataset_bytes(out)
    code, _, err = run_cli([*base, "--out", str(out), "--seed", "4"], capsys)
    assert_one_line_error(code, err, "holds a dataset made with a different root_seed")
    toml.write_text(TINY_TOML.format(duration=6.0, scenes=1) + "[noise.white]\nsigma = 0.2\n")
    code, _, err = run_cli([*base, "--out", str(out)], capsys)
    assert_one_line_error(code, err, "different config.noise.white.sigma")
    assert dataset_bytes(out) == before


def test_an_error_in_a_worker_reaches_the_cli_as_one_line(tmp_path, capsys):
    toml = tmp_path / "short.toml"
    toml.write_text(TINY_TOML.format(duration=4.0, scenes=2))  # < 2 s history + 3 s future
    out = tmp_path / "d"
    args = ["generate", "--scenario", str(toml), "--out", str(out), "--plugin", PLUGIN]
    code, _, err = run_cli([*args, "--workers", "2"], capsys)
    assert_one_line_error(code, err, "has 40 steps (4 s), too few")
    assert not (out / "manifest.json").exists()


def test_inspect_and_plot(tmp_path, capsys):
    # Gaussian-only noise (white + along-line + rigid + temporal, no non-Gaussian effect).
    scenario = tiny_scenario(
        scenes=4,
        per_shard=2,
        duration_s=8.0,
        noise={"rigid": {"enabled": True, "sigma_yaw": 0.01}, "temporal": {"enabled": True}},
    )
    generate_dataset(scenario, tmp_path, progress=False)
    code, out, _ = run_cli(["inspect", str(tmp_path), "--json"], capsys)
    assert code == 0
    report = json.loads(out)
    ds = open_dataset(tmp_path)
    assert report["keyframes"] == len(ds) == 24 and report["scenes"] == 4
    c = report["counts"]
    assert c["false_positives"] == c["misses"] == c["partially_visible"] == 0
    assert c["gt_elements"] == c["observed"] and c["gt_elements"]["ped_crossing"] > 0
    e = report["exactness"]
    assert e["status"] == "pass", e
    # Temporal correlation: only the first keyframe of each scene is an independent sample.
    assert e["independent_elements"] == sum(len(ds[i].gt_classes) for i in range(0, 24, 6))
    assert e["elements"] == sum(c["gt_elements"].values())
    rows = [r for r in report["noise_vs_range"] if r["points"]]
    assert rows[-1]["predicted_rms_m"] > rows[0]["predicted_rms_m"]  # σ grows with range
    assert all(r["mean_m"] < r["p95_m"] for r in rows)
    code, text, _ = run_cli(["inspect", str(tmp_path)], capsys)
    assert code == 0 and "exactness self-check: PASS" in text

    png = tmp_path / "fig.png"
    code, text, _ = run_cli(["plot", str(tmp_path), "--frame", "7", "--out", str(png)], capsys)
    assert code == 0 and "000001-0025" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 50_000
    code, _, err = run_cli(["plot", str(tmp_path), "--frame", "24", "--out", str(png)], capsys)
    assert_one_line_error(code, err, "--frame 24 is out of range")

    shard = tmp_path / "shard-00001.npz"
    shard.write_bytes(shard.read_bytes()[:-100])
    code, _, err = run_cli(["inspect", str(tmp_path)], capsys)
    assert_one_line_error(code, err, "shard shard-00001.npz")


def test_real_procedural_sumo_pipeline(tmp_path, capsys):
    toml = tmp_path / "real.toml"
    toml.write_text(
        """
name = "real-tiny"
[road]
source = "procedural"
[road.procedural]
num_blocks = 2
[traffic]
backend = "sumo"
[traffic.sumo]
duration_s = 6.0
warmup_s = 5.0
insertion_rate = 2.0
[dataset]
scenes = 2
scenes_per_shard = 1
[noise.rigid]
enabled = true
"""
    )
    code, out, err = run_cli(
        ["generate", "--scenario", str(toml), "--out", str(tmp_path / "d")], capsys
    )
    assert code == 0, err
    assert "2 scenes, 4 keyframes in 2 shards" in out
    ds = open_dataset(tmp_path / "d", verify=True)
    kf = ds[1]
    assert kf.raster.shape == (5, 200, 100) and kf.gt_points.shape[1:] == (20, 2)
    assert len(kf.gt_classes) > 5 and len(kf.agents_type) >= 1
    np.testing.assert_allclose(kf.agents_history[kf.ego_agent_index, -1, :3], 0.0, atol=1e-4)
    code, out, _ = run_cli(["inspect", str(tmp_path / "d"), "--json"], capsys)
    assert code == 0 and json.loads(out)["exactness"]["status"] == "pass"
