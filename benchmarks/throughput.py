"""The closed loop's throughput per core, read over several rounds: this machine's speed swings
by up to 2× within minutes (other tenants), so one reading is not a rate.

One warmed-up process (`env.warm_up`), one thread. Each round drives the same episodes —
seeds ``--seed`` … ``--seed + --episodes − 1``, ``--seconds`` each, perception every 0.5 s —
once with constant-velocity forecasts and once with the quick reference LRPD mapper and
predictor (`env.models_in_loop`), the two configurations in turns. Prints JSON: per
configuration the sim-s per CPU-s of every round, their median and range, and per round the
simulation stage's CPU ms per step (libsumo stepping and reading the vehicles back: the same
work in every round, so a gauge of the machine's speed at the time) and the product of the
two (``rate_x_gauge``, sim-s per CPU-s × ms: constant where the whole step slows down with
the machine, as it has here to within ±10 %; the rate on a machine whose libsumo step takes
g ms is then about ``rate_x_gauge`` / g).

    python benchmarks/throughput.py [--rounds 5] [--episodes 8] [--seconds 20] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env import models_in_loop, pipeline, warm_up  # noqa: E402

CONFIGS = {
    "constant_velocity": {"map_update_s": 0.5},
    "mapper_predictor": {"map_update_s": 0.5, **models_in_loop()},
}


def one_round(args: argparse.Namespace, extra: dict) -> tuple[float, float]:
    """(sim-s per CPU-s over the round's episodes, simulation stage CPU ms per step)."""
    sim_s = cpu_s = sim_ms = 0.0
    for seed in range(args.seed, args.seed + args.episodes):
        actions: list = []  # one per step: an episode may end early (the ego's route ends)
        _, rate, _, stages = pipeline(args.seconds, seed, extra, actions)
        episode_sim = 0.1 * len(actions)
        sim_s += episode_sim
        cpu_s += episode_sim / rate
        sim_ms += stages["simulation"] * episode_sim
    return sim_s / cpu_s, sim_ms / sim_s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    warm_up(args.seed, CONFIGS["mapper_predictor"])
    rates: dict[str, list[float]] = {name: [] for name in CONFIGS}
    gauge: dict[str, list[float]] = {name: [] for name in CONFIGS}
    for _ in range(args.rounds):
        for name, extra in CONFIGS.items():
            rate, sim_ms = one_round(args, extra)
            rates[name].append(round(rate, 3))
            gauge[name].append(round(sim_ms, 2))
    out: dict = {"episodes": args.episodes, "seconds": args.seconds, "rounds": args.rounds}
    for name in CONFIGS:
        out[name] = {
            "sim_s_per_cpu_s": rates[name],
            "median": round(statistics.median(rates[name]), 3),
            "range": [min(rates[name]), max(rates[name])],
            "simulation_cpu_ms_per_step": gauge[name],
            "rate_x_gauge": [round(r * g, 2) for r, g in zip(rates[name], gauge[name])],
        }
    out["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
