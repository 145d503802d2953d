"""The wheel: built from the sources, installed outside the repository, it runs on its own.

The test builds the wheel (`pip wheel --no-deps --no-build-isolation`, from a copy of the
sources so the checkout gets no build/ directory), installs it with `pip install --no-deps
--target <tmp>/site`, and from another directory, with ``PYTHONPATH=<tmp>/site``, runs
`simbench roads stats` on a built-in scenario and the first stage of `simbench bench --preset
quick` (which plans every model from the shipped configs and checks every shipped reference
checkpoint). The dependencies come from the interpreter running the tests: a fresh venv with
all of them would download torch and SUMO, which a test cannot rely on.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _run(args: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 600):
    return subprocess.run(
        args, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout, check=False
    )


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The site directory the wheel was installed into."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(
        REPO / "simbench",
        src / "simbench",
        ignore=shutil.ignore_patterns("__pycache__", "*.pyc", ".*"),
    )
    pip = [sys.executable, "-m", "pip"]
    built = _run([*pip, "wheel", "--no-deps", "--no-build-isolation", "-w", str(tmp), "."], src)
    assert built.returncode == 0, built.stdout + built.stderr
    (wheel,) = tmp.glob("simbench-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    data = "simbench/resources/"
    for member in (
        "scenarios/correlated.toml",
        "scenarios/examples/city_net.net.xml",
        "models/mapper-lrpd.toml",
        "models/reference/quick/mapper-lrpd/model.safetensors",
        "models/reference/quick/predictor-lrpd/reference.json",
    ):
        assert data + member in names, f"the wheel lacks {member}"
    site = tmp / "site"
    done = _run([*pip, "install", "--no-deps", "--target", str(site), str(wheel)], tmp)
    assert done.returncode == 0, done.stdout + done.stderr
    return site


@pytest.fixture
def elsewhere(installed: Path, tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A working directory outside the repository, and an environment that imports the
    installed simbench (not the checkout)."""
    env = {**os.environ, "PYTHONPATH": str(installed)}
    cwd = tmp_path / "elsewhere"
    cwd.mkdir()
    return cwd, env


def test_the_installed_package_is_the_one_imported(installed, elsewhere):
    cwd, env = elsewhere
    code = (
        "import simbench, simbench.scenario as s, simbench.bench.reference as r; "
        "print(simbench.__file__, s.SCENARIO_DIR, r.REFERENCE_ROOT, sep='\\n')"
    )
    res = _run([sys.executable, "-c", code], cwd, env)
    assert res.returncode == 0, res.stderr
    paths = [Path(p) for p in res.stdout.split()]
    assert len(paths) == 3
    for path in paths:
        assert path.is_relative_to(installed), path


def test_roads_stats_of_a_built_in_scenario(elsewhere):
    cwd, env = elsewhere
    cmd = [sys.executable, "-m", "simbench", "roads", "stats", "--scenario", "correlated"]
    res = _run([*cmd, "--json"], cwd, env)
    assert res.returncode == 0, res.stderr
    stats = json.loads(res.stdout)
    assert stats["centerline"]["count"] > 0 and stats["boundary"]["length_m"] > 0


def test_first_bench_stage_from_the_shipped_references(installed, elsewhere):
    cwd, env = elsewhere
    cmd = [sys.executable, "-m", "simbench", "bench", "--preset", "quick", "--out", "b"]
    res = _run([*cmd, "--stop-after", "mapper/det", "--quiet"], cwd, env)
    assert res.returncode == 0, res.stderr
    assert "stopped after mapper/det" in res.stderr
    journal = json.loads((cwd / "b" / "journal.json").read_text())
    assert list(journal["stages"]) == ["mapper/det"]
    reference = Path(journal["stages"]["mapper/det"]["summary"]["reference"])
    assert reference == installed / "simbench/resources/models/reference/quick/mapper-det"
    assert (cwd / "b" / journal["stages"]["mapper/det"]["output"] / "model.safetensors").is_file()
    assert not (cwd / "b" / "report").exists()
