"""The built-in planner against an earlier version of it, same episode, same observations.

Loads `simbench/env/planner.py` of git revision ``--baseline`` (default: the last version
before the planner was split into modules) as the baseline, drives the same closed-loop
episode (the `benchmarks/env.py` configuration, constant-velocity forecasts) once with each,
and prints JSON: the planner's CPU seconds for both, the whole pipeline's simulated seconds
per CPU second for both, their ratios, and whether every action was identical.

    python benchmarks/planner.py [--seconds 20] [--seed 0] [--baseline 4bed4a9~1]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import simbench.env  # noqa: E402, F401
from simbench.planning.lane import LanePlanner  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from env import CONFIG  # noqa: E402


def baseline_planner(revision: str, tmp: Path) -> type:
    """`LanePlanner` of `simbench/env/planner.py` at git `revision` (one file, self-contained)."""
    text = subprocess.run(
        ["git", "-C", str(ROOT), "show", f"{revision}:simbench/env/planner.py"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    path = tmp / "planner_baseline.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("planner_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["planner_baseline"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module.LanePlanner


def drive(cls: type, seconds: float, seed: int) -> tuple[np.ndarray, float, float]:
    """(actions, planner CPU s, pipeline CPU s) of one episode driven by `cls`."""
    env = gym.make("simbench/ClosedLoop-v0", config={**CONFIG, "episode_s": seconds})
    obs, _ = env.reset(seed=seed)
    planner = cls.for_env(env, rng=np.random.default_rng(seed))
    actions, planning, done = [], 0.0, False
    start = time.process_time()
    while not done:
        t0 = time.process_time()
        action = planner.act(obs)
        planning += time.process_time() - t0
        actions.append(action)
        obs, _, term, trunc, _ = env.step(action)
        done = term or trunc
    total = time.process_time() - start
    env.close()
    return np.asarray(actions), planning, total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", default="4bed4a9~1", help="git revision of the baseline")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        old_cls = baseline_planner(args.baseline, Path(tmp))
        new, new_plan, new_total = drive(LanePlanner, args.seconds, args.seed)
        old, old_plan, old_total = drive(old_cls, args.seconds, args.seed)
    same = old.shape == new.shape and bool(np.array_equal(old, new))
    print(
        json.dumps(
            {
                "baseline": args.baseline,
                "steps": len(new),
                "planner_cpu_s": round(new_plan, 3),
                "baseline_planner_cpu_s": round(old_plan, 3),
                "planner_speedup": round(old_plan / new_plan, 2),
                "pipeline_cpu_sim_s_per_s": round(args.seconds / new_total, 3),
                "baseline_pipeline_cpu_sim_s_per_s": round(args.seconds / old_total, 3),
                "pipeline_speedup": round(old_total / new_total, 2),
                "identical_actions": same,
                "load_average": round(os.getloadavg()[0], 2),
            }
        )
    )


if __name__ == "__main__":
    main()
