"""What a cheaper built-in planner would buy in closed-loop throughput.

Drives the same episodes (`benchmarks/env.py`'s configuration, constant-velocity forecasts,
perception every 0.5 s, seeds 0 … --episodes − 1) with the default `PlannerConfig` and with
cheaper ones — half the map samples, three lateral offsets instead of five, both — taking
turns episode by episode, one thread, and prints JSON: per variant the simulated seconds per
CPU second of env + planner and the ratio to the default (the baseline, in the same run).
The variants decide differently (fewer candidates and samples), so this measures cost only,
not driving quality, and each drives its own trajectories.

    python benchmarks/planner_configs.py [--episodes 4] [--seconds 10] [--rounds 2]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env import CONFIG  # noqa: E402

import simbench.env  # noqa: E402, F401  (registers the ids)
from simbench.planning.lane import LanePlanner  # noqa: E402

VARIANTS = {
    "default": {},
    "map_samples_8": {"map_samples": 8},
    "three_offsets": {"lateral_offsets": (-0.6, 0.0, 0.6)},
    "both": {"map_samples": 8, "lateral_offsets": (-0.6, 0.0, 0.6)},
}


def episode(planner: dict, seed: int, seconds: float) -> tuple[float, float]:
    """(simulated s, CPU s) of env + planner over one episode of `seed`."""
    config = {**CONFIG, "episode_s": seconds, "map_update_s": 0.5}
    env = gym.make("simbench/ClosedLoop-v0", config=config)
    obs, _ = env.reset(seed=seed)
    agent = LanePlanner.for_env(env, planner, rng=np.random.default_rng(seed))
    done, steps, start = False, 0, time.process_time()
    while not done:
        obs, _, terminated, truncated, _ = env.step(agent.act(obs))
        done, steps = terminated or truncated, steps + 1
    cpu = time.process_time() - start
    env.close()
    return steps * 0.1, cpu


def rates(episodes: int, seconds: float, rounds: int) -> dict[str, float]:
    """Simulated seconds per CPU second of each variant. The variants take turns episode by
    episode: this machine's speed drifts by up to a third within minutes (every stage at
    once), which a variant run after another would read as its own cost."""
    simulated = dict.fromkeys(VARIANTS, 0.0)
    cpu = dict.fromkeys(VARIANTS, 0.0)
    for _ in range(rounds):
        for seed in range(episodes):
            for name, planner in VARIANTS.items():
                sim, used = episode(planner, seed, seconds)
                simulated[name] += sim
                cpu[name] += used
    return {name: simulated[name] / cpu[name] for name in VARIANTS}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    rate = rates(args.episodes, args.seconds, args.rounds)
    out = {
        "sim_s_per_cpu_s": {k: round(v, 3) for k, v in rate.items()},
        "over_default": {k: round(v / rate["default"], 3) for k, v in rate.items()},
        "episodes": args.episodes,
        "seconds": args.seconds,
        "rounds": args.rounds,
        "load_average": round(os.getloadavg()[0], 2),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
