"""The bad-input matrix of issue 30, items 3 to 5: inconsistent inputs named by their key,
whole scenarios validated, empty configs refused, no tracebacks, no debris, bounded counts,
a configurable TraCI liveness timeout, the scenario's traffic in rollouts, moved datasets.
Each matrix case is a one-line error, exit 2, nothing written or changed."""

from __future__ import annotations

import os
import shutil
import signal
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import simbench.env  # noqa: F401  (registers the ids)
from simbench.cli import main
from simbench.data.generate import generate_dataset
from simbench.data.manifest import fingerprint, fingerprint_difference
from simbench.env.errors import SimulatorError
from simbench.errors import ConfigError
from simbench.traffic.density import demand_advice
from simbench.traffic.sumo import warn_if_alone
from tests.hardening_matrix import (
    DEEP,
    copy_with,
    edit_json,
    make_workspace,
    run_refused,
    write_text,
)
from tests.test_data_sources import tiny_scenario
from tests.test_hardening_sumo import SMALL as SUMO_SMALL
from tests.test_mapper_synth import write_synthetic_dataset

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROOT = Path(__file__).resolve().parents[1]
PREDICTOR_TOML = str(ROOT / "models" / "predictor-lrpd.toml")
CITY = ROOT / "scenarios" / "examples"


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    root = make_workspace(tmp_path_factory.mktemp("consistency"))
    write_synthetic_dataset(root / "data10", frames=3, seed=2, n=10, per_shard=4)
    write_synthetic_dataset(root / "data-b", frames=3, seed=3, per_shard=4)
    m = root / "m.toml"
    (root / "rank0.toml").write_text(m.read_text().replace("rank = 3", "rank = 0"))
    (root / "bev40.toml").write_text(m.read_text() + "\n[model.bev]\nx_max = 40.0\n")
    scenarios = {
        "s-unknown-nested.toml": "[noise.white]\nsigma = 0.1\nfoo = 1\n",
        "s-duration-nan.toml": "[traffic.sumo]\nduration_s = nan\n",
        "s-sigma-inf.toml": "[noise.white]\nsigma = inf\n",
        "s-sigma-negative.toml": "[noise.white]\nsigma = -1.0\n",
        "s-road-unknown.toml": "[road.procedural]\nbogus = 2\n",
    }
    for name, text in scenarios.items():
        (root / name).write_text(text)
    return root


def _train(w: Path, data: str, config: str = "m.toml", *extra: str) -> list[str]:
    return ["train", "mapper", "--config", str(w / config), "--data", data, "--out",
            str(w / "n"), "--quiet", *extra]  # fmt: skip


def _eval_pred(run: str, *extra: str) -> list[str]:
    return ["eval", "predictor", run, "--data", str(Path(run).parent / "data"), "--maps", "gt",
            *extra]  # fmt: skip


def _stats(w: Path, scenario: str) -> list[str]:
    return ["roads", "stats", "--scenario", str(w / scenario)]


def _other_bev(d: Path) -> None:
    edit_json("manifest.json", lambda m: m["config"]["patch"]["bev"].update(x_max=40.0))(d)


def _truncate(d: Path) -> None:
    shard = d / "shard-00001.npz"
    shard.write_bytes(shard.read_bytes()[:-300])


CASES: dict[str, tuple[Callable[[Path], list[str]], str]] = {
    # 3. consistency of training data
    "train-bev-unlike-the-data": (lambda w: _train(w, str(w / "data"), "bev40.toml"), "BEV range"),
    "train-two-bev-ranges": (
        lambda w: _train(w, f"{w / 'data'},{copy_with(w / 'data-b', w / 'b1', _other_bev)}"),
        "BEV range",
    ),
    "train-the-same-dataset-twice": (
        lambda w: _train(w, f"{w / 'data'},{w / 'data'}"), "twice"
    ),
    "train-the-same-dataset-spelt-twice": (
        lambda w: _train(w, f"{w / 'data'},{w / 'data-b' / '..' / 'data'}"), "twice"
    ),
    # 3. -p values with more than one TOML value
    "param-trailing-table": (
        lambda w: ["rollout", "--episodes", "1", "-p", "max_agents=4\n[extra]\nx = 1"],
        "more than one TOML value",
    ),
    "param-second-key": (
        lambda w: ["roads", "stats", "-p", "num_blocks=2\nseed = 3"], "more than one TOML value"
    ),
    # 3. the whole scenario validated wherever one is read
    "roads-stats-unknown-nested-key": (lambda w: _stats(w, "s-unknown-nested.toml"), "'foo'"),
    "roads-stats-duration-nan": (
        lambda w: _stats(w, "s-duration-nan.toml"), "traffic.sumo.duration_s"
    ),
    "roads-stats-sigma-inf": (lambda w: _stats(w, "s-sigma-inf.toml"), "noise.white.sigma"),
    "roads-stats-sigma-negative": (
        lambda w: _stats(w, "s-sigma-negative.toml"), "noise.white.sigma"
    ),
    "roads-show-unknown-road-key": (
        lambda w: ["roads", "show", "--scenario", str(w / "s-road-unknown.toml"), "--out",
                   str(w / "r.png")],
        "'bogus'",
    ),
    "scenes-sigma-negative": (
        lambda w: ["scenes", "simulate", "--scenario", str(w / "s-sigma-negative.toml"),
                   "--out", str(w / "s.npz")],
        "noise.white.sigma",
    ),
    "rollout-sigma-negative": (
        lambda w: ["rollout", "--episodes", "1", "--scenario", str(w / "s-sigma-negative.toml")],
        "noise.white.sigma",
    ),
    # 3. empty config files
    "roads-stats-empty-scenario": (lambda w: _stats(w, "empty.toml"), "is empty"),
    "generate-empty-scenario": (
        lambda w: ["generate", "--scenario", str(w / "empty.toml"), "--out", str(w / "n")],
        "is empty",
    ),
    "rollout-empty-scenario": (
        lambda w: ["rollout", "--episodes", "1", "--scenario", str(w / "empty.toml")], "is empty"
    ),
    "scenes-empty-scenario": (
        lambda w: ["scenes", "simulate", "--scenario", str(w / "empty.toml"), "--out",
                   str(w / "s.npz")],
        "is empty",
    ),
    "train-mapper-empty-config": (
        lambda w: _train(w, str(w / "data"), "empty.toml"), "is empty"
    ),
    "train-predictor-empty-config": (
        lambda w: ["train", "predictor", "--config", str(w / "empty.toml"), "--data",
                   str(w / "data"), "--maps", "gt", "--out", str(w / "n")],
        "is empty",
    ),
    "scenario-empty-name": (lambda w: ["roads", "stats", "--scenario", ""], "empty name"),
    # 3. unknown manifest keys
    "inspect-unknown-manifest-key": (
        lambda w: ["inspect", copy_with(w / "data", w / "m1", edit_json(
            "manifest.json", lambda m: m.update(comment="hand edit")))],
        "unknown key 'comment'",
    ),
    "inspect-unknown-shard-key": (
        lambda w: ["inspect", copy_with(w / "data", w / "m2", edit_json(
            "manifest.json", lambda m: m["shards"][0].update(extra=1)))],
        "unknown key 'extra'",
    ),
    "inspect-unknown-totals-key": (
        lambda w: ["inspect", copy_with(w / "data", w / "m3", edit_json(
            "manifest.json", lambda m: m["totals"].update(bonus=1)))],
        "unknown key 'bonus'",
    ),
    # 4. tracebacks that are one-line errors now
    "plugin-empty": (
        lambda w: ["generate", "--plugin", "", "--out", str(w / "n")], "not a module name"
    ),
    "plugin-relative": (
        lambda w: ["generate", "--plugin", ".x", "--out", str(w / "n")], "not a module name"
    ),
    "manifest-nested-deep": (
        lambda w: ["inspect", copy_with(w / "data", w / "j1", write_text("manifest.json", DEEP))],
        "nested too deeply",
    ),
    "model-json-nested-deep": (
        lambda w: ["eval", "mapper", copy_with(w / "run", w / "j2",
                                               write_text("model.json", DEEP)),
                   "--data", str(w / "data")],
        "nested too deeply",
    ),
    "predictor-config-nested-deep": (
        lambda w: _eval_pred(copy_with(w / "pred", w / "j3", write_text("config.json", DEEP))),
        "nested too deeply",
    ),
    "reference-json-nested-deep": (
        lambda w: _eval_pred(copy_with(w / "pred", w / "j4", write_text("reference.json", DEEP))),
        "nested too deeply",
    ),
    "export-manifest-nested-deep": (
        lambda w: _eval_pred(str(w / "pred"), "--maps", copy_with(
            w / "exp", w / "j5", write_text("manifest.json", DEEP))),
        "nested too deeply",
    ),
    "scenario-toml-nested-deep": (
        lambda w: _stats(w, _deep_toml(w)), "nested too deeply"
    ),
    "eval-predictor-data-5": (
        lambda w: ["eval", "predictor", copy_with(w / "pred", w / "k1", edit_json(
            "config.json", lambda m: m.update(data=5)))],
        "'data' must be a path string",
    ),
    "eval-predictor-maps-a-list": (
        lambda w: ["eval", "predictor", copy_with(w / "pred", w / "k2", edit_json(
            "config.json", lambda m: m.update(maps=["gt"])))],
        "'maps' must be a path string",
    ),
    "map-shift-nan": (lambda w: _eval_pred(str(w / "pred"), "--map-shift", "nan"), "--map-shift"),
    "map-shift-inf": (lambda w: _eval_pred(str(w / "pred"), "--map-shift", "inf"), "--map-shift"),
    "map-shift-1e308": (
        lambda w: _eval_pred(str(w / "pred"), "--map-shift", "1e308"), "--map-shift"
    ),
    # 4. refusals that used to leave debris
    "nuscenes-missing-dataroot": (
        lambda w: ["generate", "--scenario", "nuscenes", "--dataroot", str(w / "nowhere"),
                   "--out", str(w / "n")],
        "dataroot",
    ),
    "train-mapper-rank-0": (lambda w: _train(w, str(w / "data"), "rank0.toml"), "rank = 0"),
    "train-mapper-n-mismatch": (lambda w: _train(w, str(w / "data10")), "N = 10"),
    "train-mapper-truncated-shard": (
        lambda w: _train(w, copy_with(w / "data", w / "t1", _truncate)), "corrupted"
    ),
    "export-damaged-data": (
        lambda w: ["export", "mapper", str(w / "run"), "--data",
                   copy_with(w / "data", w / "t2", _truncate), "--out", str(w / "n" / "deep")],
        "corrupted",
    ),
    # 4. upper bounds on counts
    "train-mapper-epochs-huge": (
        lambda w: _train(w, str(w / "data"), "m.toml", "--epochs", "1000000000"), "--epochs"
    ),
    "train-predictor-epochs-huge": (
        lambda w: ["train", "predictor", "--config", PREDICTOR_TOML, "--data", str(w / "data"),
                   "--maps", "gt", "--out", str(w / "n"), "--epochs", "1000000000"],
        "--epochs",
    ),
    "train-predictor-seed-negative": (
        lambda w: ["train", "predictor", "--config", PREDICTOR_TOML, "--data", str(w / "data"),
                   "--maps", "gt", "--out", str(w / "n"), "--seed", "-1"],
        "--seed",
    ),
    "generate-scenes-huge": (
        lambda w: ["generate", "--out", str(w / "n"), "--scenes", "1000000000000"], "--scenes"
    ),
    "generate-workers-huge": (
        lambda w: ["generate", "--out", str(w / "n"), "--workers", "100000"], "--workers"
    ),
    "rollout-episodes-huge": (
        lambda w: ["rollout", "--episodes", "100000000000"], "--episodes"
    ),
    "plot-frame-negative": (
        lambda w: ["plot", str(w / "data"), "--frame", "-1", "--out", str(w / "f.png")],
        "--frame",
    ),
    # 4. writability of an output checked before work starts
    "bench-make-reference-read-only": (
        lambda w: ["bench", "--preset", "quick", "--out", str(w / "n"), "--make-reference",
                   "--reference-dir", "/sys/simbench-references"],
        "not writable",
    ),
    "bench-make-reference-below-a-file": (
        lambda w: ["bench", "--preset", "quick", "--out", str(w / "n"), "--make-reference",
                   "--reference-dir", str(w / "afile" / "refs")],
        "not a directory",
    ),
}  # fmt: skip


def _deep_toml(w: Path) -> str:
    (w / "deep.toml").write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    return "deep.toml"


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_a_one_line_error_that_changes_nothing(ws, case, capsys, monkeypatch):
    monkeypatch.chdir(ws)
    build, message = CASES[case]
    line = run_refused(build(ws), ws, capsys)
    assert message in line, line
    assert not (ws / "n").exists()


def test_a_refused_training_leaves_nothing_so_the_corrected_rerun_runs(ws, capsys):
    out = ws / "rerun"
    argv = ["train", "mapper", "--data", str(ws / "data"), "--out", str(out), "--quiet"]
    assert main([*argv, "--config", str(ws / "rank0.toml")]) == 2
    assert not out.exists()
    out.mkdir()  # an existing empty directory stays, and stays empty
    assert main([*argv, "--config", str(ws / "rank0.toml")]) == 2
    assert not any(out.iterdir())
    assert main([*argv, "--config", str(ws / "m.toml")]) == 0
    assert (out / "model.safetensors").is_file()


def test_a_training_that_fails_before_its_first_checkpoint_removes_what_it_wrote(ws, monkeypatch):
    from simbench.models.mapper.config import load_mapper_config
    from simbench.train import mapper as train

    out = ws / "fails"
    config = load_mapper_config(ws / "m.toml")

    def interrupted(*args, **kwargs):  # a Ctrl-C in the first epoch
        assert (out / "run.json").is_file() and (out / "log.csv").is_file()
        raise KeyboardInterrupt

    monkeypatch.setattr(train, "_loop", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train.train_mapper(config, [ws / "data"], out, progress=False)
    assert not out.exists()


def test_empty_configs_mean_every_default_with_the_flag(ws, capsys):
    assert main(["roads", "stats", "--scenario", str(ws / "empty.toml"), "--defaults"]) == 0
    assert "divider" in capsys.readouterr().out


def test_a_generate_that_fails_at_once_leaves_no_journal(ws, tmp_path):
    from simbench.data.journal import JOURNAL_NAME

    out = tmp_path / "empty"
    out.mkdir()
    scenario = tiny_scenario(scenes=2, duration_s=1.0)  # too short for a keyframe: fails
    with pytest.raises(ConfigError, match="too few"):
        generate_dataset(scenario, out, progress=False)
    assert not (out / JOURNAL_NAME).exists() and not any(out.iterdir())


def test_a_moved_dataset_with_its_scenario_and_network_resumes(tmp_path, capsys, monkeypatch):
    first = tmp_path / "a"
    first.mkdir()
    shutil.copy(CITY / "city_net.net.xml", first)
    text = (CITY / "city_net.toml").read_text()
    text = text.replace("duration_s = 30.0", "duration_s = 6.0").replace("scenes = 8", "scenes = 1")
    (first / "city.toml").write_text(text)
    argv = ["generate", "--scenario", "city.toml", "--out", "ds"]
    assert (
        main(["generate", "--scenario", str(first / "city.toml"), "--out", str(first / "ds")]) == 0
    )
    manifest = (first / "ds" / "manifest.json").read_text()
    assert '"net_file": "city_net.net.xml"' in manifest  # relative to the scenario
    moved = tmp_path / "b"
    first.rename(moved)
    monkeypatch.chdir(moved)  # the same command, run where everything now lies
    capsys.readouterr()
    assert main(argv) == 0
    assert "1 already complete" in capsys.readouterr().out
    assert (moved / "ds" / "manifest.json").read_text() == manifest


def test_an_input_file_with_the_same_sha256_is_the_same_input_wherever_it_lies():
    config = {"road": {"source": "sumo", "params": {"net_file": "/old/place/x.net.xml"}}}
    inputs = {"road.sumo.net_file": "ab" * 32}
    old = fingerprint(config, 0, inputs)
    moved = fingerprint(
        {"road": {"source": "sumo", "params": {"net_file": "x.net.xml"}}}, 0, inputs
    )
    assert fingerprint_difference(old, moved) is None
    changed = fingerprint(moved["config"], 0, {"road.sumo.net_file": "cd" * 32})
    assert fingerprint_difference(old, changed) == "config.road.params.net_file"


def test_rollout_takes_the_scenarios_traffic_table(tmp_path):
    scenario = tmp_path / "dense.toml"
    scenario.write_text(
        (CITY / "city_net.toml")
        .read_text()
        .replace('net_file = "city_net.net.xml"', f'net_file = "{CITY / "city_net.net.xml"}"')
    )
    env = gym.make("simbench/ClosedLoop-v0", config={"scenario": str(scenario)}).unwrapped
    assert env._backend.config.vehicles_per_lane_km == 20.0
    assert env._backend.config.warmup_s == 10.0  # the dataset's warm-up is not the env's
    env.close()
    own = gym.make(
        "simbench/ClosedLoop-v0",
        config={"scenario": str(scenario), "traffic": {"insertion_rate": 2.0}},
    ).unwrapped
    assert own._backend.config.insertion_rate == 2.0  # the env's own demand replaces it
    assert own._backend.config.vehicles_per_lane_km is None
    own.close()


def test_the_density_messages_say_what_is_set():
    rate = demand_advice("traffic.sumo", 0.5, None)
    assert "insertion_rate = 0.5 is a rate per network" in rate
    assert "set traffic.sumo.vehicles_per_lane_km" in rate
    density = demand_advice("traffic.sumo", None, 20.0)
    assert density == "traffic.sumo.vehicles_per_lane_km = 20 is set; raise it for denser traffic"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        warn_if_alone(12.0, density)
    assert "vehicles_per_lane_km = 20 is set" in str(caught[0].message)
    assert "thins out" not in str(caught[0].message)


def test_the_traci_liveness_timeout_is_seconds_and_configurable():
    with pytest.raises(ConfigError, match="traffic.sumo.traci_timeout_s"):
        gym.make("simbench/ClosedLoop-v0", config={"traffic": {"traci_timeout_s": 0.0}})
    config = {**SUMO_SMALL, "traffic": {**SUMO_SMALL["traffic"], "interface": "traci",
                                        "traci_timeout_s": 2.0}}  # fmt: skip
    env = gym.make("simbench/ClosedLoop-v0", config=config).unwrapped
    env.reset(seed=0)
    env.step(np.zeros(2))
    child = env._backend._ls._process
    os.kill(child.pid, signal.SIGSTOP)  # a hung SUMO: alive, but answering nothing
    tic = time.monotonic()
    try:
        with pytest.raises(SimulatorError, match="call reset"):
            env.step(np.zeros(2))
        detected = time.monotonic() - tic
    finally:
        if child.poll() is None:
            child.kill()
    assert 1.5 < detected < 8.0, detected  # the timeout, not 60 s + a 10 s wait for the exit
    assert child.poll() is not None  # a stopped child is killed at once, not waited for
    env.close()


def test_an_export_that_fails_part_way_removes_its_files_and_folders(ws):
    from simbench.data.reader import open_dataset
    from simbench.errors import DataError
    from simbench.models.mapper.export import export_predictions
    from simbench.models.mapper.run import load_mapper_run

    model, _, _ = load_mapper_run(ws / "run")
    damaged = open_dataset(copy_with(ws / "data", ws / "late", _truncate))  # shard 1 of 2
    out = ws / "new" / "export"
    with pytest.raises(DataError, match="corrupted"):
        export_predictions(model, damaged, out, {})
    assert not (ws / "new").exists()  # shard 0 was written, then removed with the folders
