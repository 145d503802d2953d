"""The closed-loop pipeline of this tree against that of a git revision, same episodes.

Exports the `simbench` package of ``--baseline`` (``git archive``) into a temporary directory
and drives the same episodes — `benchmarks/env.py`'s pipeline and configuration, with the
configurations below — once with each code base per round, each in its own process (one
thread), alternating, ``--rounds`` times, so that both see the same machine. Prints JSON: per
configuration, the median sim-s per CPU-s of each side, their ratio (current / baseline), the
median CPU ms per step of each stage, and the fraction of steps at which the planner's action
is bit-identical (a speed-up that changes no decision gives 1.0). Each process runs
`env.warm_up` (a 1-s episode) before its clock starts.

Configurations: ``cv_map_update_0p5`` (constant-velocity forecasts, perception every 0.5 s)
and ``mapper_predictor_map_update_0p5`` (the quick reference LRPD mapper and predictor in the
loop, perception every 0.5 s).

    python benchmarks/env_baseline.py --baseline REV [--seconds 20] [--rounds 2] [--seed 0]
        [--configs cv_map_update_0p5 mapper_predictor_map_update_0p5]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))
from env import models_in_loop  # noqa: E402

CONFIGS = {
    "cv_map_update_0p5": {"map_update_s": 0.5},
    "mapper_predictor_map_update_0p5": {"map_update_s": 0.5, **models_in_loop()},
}


def worker(spec: str) -> None:
    """One episode with the `simbench` on sys.path; prints {"cpu", "stages", "actions"}."""
    import torch

    torch.set_num_threads(1)
    from env import pipeline, warm_up

    job = json.loads(spec)
    warm_up(job["seed"], job["extra"])  # both sides: first calls and compiled loops untimed
    actions: list = []
    _, cpu, _, stages = pipeline(job["seconds"], job["seed"], job["extra"], actions)
    print(json.dumps({"cpu": cpu, "stages": stages, "actions": actions}))


def export(revision: str, into: Path) -> Path:
    """The `simbench` package (and the scenario presets it reads) of git `revision`, unpacked
    under `into`."""
    archive = into / "baseline.tar"
    subprocess.run(
        ["git", "-C", str(ROOT), "archive", "-o", str(archive), revision, "simbench", "scenarios"],
        check=True,
    )
    with tarfile.open(archive) as tar:
        tar.extractall(into, filter="data")
    return into


def run(code: Path, job: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(code), "OMP_NUM_THREADS": "1"}
    env.update(OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(job)],
        env=env, capture_output=True, text=True, check=True, cwd=str(ROOT),
    ).stdout  # fmt: skip
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", help="git revision to compare with")
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--configs", nargs="+", choices=sorted(CONFIGS), default=list(CONFIGS),
        help="the configurations to run (default: both)",
    )  # fmt: skip
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker)
        return
    if not args.baseline:
        parser.error("--baseline REV is required")
    out: dict = {"baseline": args.baseline, "seconds": args.seconds, "rounds": args.rounds}
    with tempfile.TemporaryDirectory() as tmp:
        base = export(args.baseline, Path(tmp))
        for name in args.configs:
            extra = CONFIGS[name]
            job = {"seconds": args.seconds, "seed": args.seed, "extra": extra}
            runs: dict[str, list[dict]] = {"baseline": [], "current": []}
            for _ in range(args.rounds):
                runs["baseline"].append(run(base, job))
                runs["current"].append(run(ROOT, job))
            row = {}
            for side, results in runs.items():
                row[f"{side}_cpu_sim_s_per_s"] = round(
                    statistics.median([r["cpu"] for r in results]), 3
                )
                row[f"{side}_stage_cpu_ms_per_step"] = {
                    k: round(statistics.median([r["stages"][k] for r in results]), 2)
                    for k in results[0]["stages"]
                }
            speed = row["current_cpu_sim_s_per_s"] / row["baseline_cpu_sim_s_per_s"]
            row["ratio"] = round(speed, 2)
            a, b = runs["baseline"][0]["actions"], runs["current"][0]["actions"]
            same = sum(x == y for x, y in zip(a, b, strict=False))
            row["identical_actions"] = round(same / max(len(a), len(b), 1), 3)
            out[name] = row
    out["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
