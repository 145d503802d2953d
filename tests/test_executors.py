"""`simbench.executors`: the Ray executor gives the local executor's results, errors are one line.

The Ray tests share one local Ray instance of 2 CPUs (a module fixture; skipped without Ray);
the executor uses an initialised Ray as it is. Workers import this module for `probe`, so it
imports the heavy parts of simbench inside the tests that need them.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from simbench.errors import ConfigError, RegistryError
from simbench.executors import ExecutorError, make_executor

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    # "local": a fresh instance even where $RAY_ADDRESS names a cluster.
    ray.init(address="local", num_cpus=2, include_dashboard=False, logging_level=logging.WARNING)
    yield ray
    ray.shutdown()


class ProbeWarning(UserWarning):
    """What every `probe` task warns."""


def probe(i: int) -> tuple[int, str | None, str | None, int]:
    """(i, the worker's OMP and OpenBLAS thread variables, torch's intra-op threads); warns
    `ProbeWarning` with the same message in every task."""
    import torch

    warnings.warn("probed", ProbeWarning, stacklevel=1)
    return (
        i,
        os.environ.get("OMP_NUM_THREADS"),
        os.environ.get("OPENBLAS_NUM_THREADS"),
        (torch.get_num_threads()),
    )


@pytest.mark.parametrize("name", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_results_in_submission_order_with_one_thread_per_worker(request, name):
    if name == "ray":
        request.getfixturevalue("ray_cluster")
    items = [3, 0, 2, 1, 4]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("default")  # Python's own: a message once per location
        got = list(make_executor(name, 2).map_ordered(probe, items))
    assert got == [(i, "1", "1", 1) for i in items]
    # The workers' warnings are raised again here, once for the run, not once per task or
    # worker process.
    assert [(w.category, str(w.message)) for w in caught] == [(ProbeWarning, "probed")]


@pytest.mark.slow
def test_ray_generate_gives_the_bytes_of_a_local_run(ray_cluster, tmp_path, capsys):
    from tests.test_data_sources import PLUGIN
    from tests.test_generate import TINY_TOML, dataset_bytes, run_cli

    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_TOML.format(duration=6.0, scenes=4))
    base = ["generate", "--scenario", str(toml), "--plugin", PLUGIN]
    code, out, err = run_cli([*base, "--out", str(tmp_path / "local")], capsys)
    assert code == 0, err
    code, out, err = run_cli(
        [*base, "--out", str(tmp_path / "ray"), "--executor", "ray", "--workers", "2"], capsys
    )
    assert code == 0, err
    assert "4 scenes, 8 keyframes in 4 shards (4 written" in out
    local, distributed = dataset_bytes(tmp_path / "local"), dataset_bytes(tmp_path / "ray")
    assert sorted(local) == ["manifest.json", *(f"shard-{i:05d}.npz" for i in range(4))]
    assert local == distributed


@pytest.mark.slow
def test_ray_rollouts_give_the_results_of_a_local_run(ray_cluster):
    from simbench.env.rollouts.rollout import RolloutSpec, jsonable, run_rollouts, variant_config
    from tests.test_env_rollout import TINY

    spec = RolloutSpec(
        variants=tuple((s, variant_config(s)) for s in ("oracle", "observation-iid")),
        env_config={"scenario": "correlated", "forecaster": "constant_velocity", **TINY},
        episodes=2,
        seed=5,
    )
    local = run_rollouts(spec, workers=1)
    distributed = run_rollouts(spec, workers=2, executor="ray")
    assert [(r["episode"], r["variant"]) for r in distributed] == [
        (0, "oracle"),
        (0, "observation-iid"),
        (1, "oracle"),
        (1, "observation-iid"),
    ]
    assert all("failed" not in r and r["steps"] > 0 for r in distributed)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert json.dumps(strip(jsonable(local)), sort_keys=True) == json.dumps(
        strip(jsonable(distributed)), sort_keys=True
    )


@pytest.mark.slow
def test_an_error_in_a_ray_task_reaches_the_cli_as_one_line(ray_cluster, tmp_path, capsys):
    from tests.test_data_sources import PLUGIN
    from tests.test_generate import TINY_TOML, assert_one_line_error, run_cli

    toml = tmp_path / "short.toml"
    toml.write_text(TINY_TOML.format(duration=4.0, scenes=2))  # < 2 s history + 3 s future
    out = tmp_path / "d"
    args = ["generate", "--scenario", str(toml), "--out", str(out), "--plugin", PLUGIN]
    code, _, err = run_cli([*args, "--executor", "ray", "--workers", "2"], capsys)
    assert_one_line_error(code, err, "has 40 steps (4 s), too few")
    assert not (out / "manifest.json").exists()


@pytest.mark.parametrize("name", ["local", pytest.param("ray", marks=pytest.mark.slow)])
def test_a_dead_worker_is_an_executor_error(request, name):
    if name == "ray":
        request.getfixturevalue("ray_cluster")
    with pytest.raises(ExecutorError, match="worker"):
        list(make_executor(name, 2).map_ordered(os._exit, [3, 3]))


def test_missing_ray_and_bad_executors_are_one_line_errors(tmp_path, capsys, monkeypatch):
    from simbench.cli import main
    from tests.test_data_sources import PLUGIN
    from tests.test_generate import TINY_TOML, assert_one_line_error, run_cli

    toml = tmp_path / "tiny.toml"
    toml.write_text(TINY_TOML.format(duration=6.0, scenes=1))
    out = tmp_path / "d"
    base = ["generate", "--scenario", str(toml), "--plugin", PLUGIN, "--out", str(out)]
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as if not installed
    code, _, err = run_cli([*base, "--executor", "ray"], capsys)
    assert_one_line_error(code, err, "install the extra: pip install -e '.[ray]'")
    assert not out.exists()  # refused before touching the disk
    code, _, err = run_cli(["rollout", "--episodes", "1", "--executor", "ray"], capsys)
    assert_one_line_error(code, err, "--executor ray needs Ray")
    monkeypatch.undo()

    with pytest.raises(SystemExit) as exit_info:  # argparse's own one-line error
        main([*base, "--executor", "dask"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "invalid choice: 'dask'" in err
    code, _, err = run_cli([*base, "--ray-address", "auto"], capsys)
    assert_one_line_error(code, err, "--ray-address needs --executor ray")
    with pytest.raises(RegistryError, match="unknown executor 'dask'; known: local, ray"):
        make_executor("dask", 1)
    with pytest.raises(ConfigError, match="workers"):
        make_executor("local", 0)


@pytest.mark.slow
def test_an_unreachable_cluster_is_a_one_line_error_before_any_file(tmp_path):
    pytest.importorskip("ray")
    with socket.socket() as s:  # a port nobody listens on once closed
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "d"
    # A fresh process: in this one the fixture's Ray may be up, and it would be used instead.
    cmd = [sys.executable, "-m", "simbench.cli", "generate", "--out", str(out), "--executor"]
    cmd += ["ray", "--ray-address", f"127.0.0.1:{port}"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"simbench: error: cannot reach the Ray cluster at 127.0.0.1:{port} (Connection refused); "
        "check --ray-address / $RAY_ADDRESS"
    ]
    assert not out.exists()
