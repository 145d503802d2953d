"""What batching across environments would buy the predictor in the closed loop.

Drives one closed-loop episode (`benchmarks/env.py`'s configuration, the quick reference LRPD
mapper and predictor in the loop, perception every 0.5 s) for ``--steps`` steps, keeps the
predictor's last input, and times the predictor's forward on that input repeated B times in
one batch (what a vector env that batched its environments' forecasts would run), one thread.
Prints JSON: per B, CPU ms per forward and per environment, and the per-environment speed-up
over B = 1 (the baseline: one environment, one forward).

    python benchmarks/predictor_batching.py [--steps 40] [--batches 1,2,4,8] [--repeats 10]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from env import CONFIG, models_in_loop  # noqa: E402

from simbench.planning.lane import LanePlanner  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--batches", default="1,2,4,8")
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    config = {
        **CONFIG,
        "episode_s": args.steps * 0.1 + 1.0,
        "map_update_s": 0.5,
        **models_in_loop(),
    }
    env = gym.make("simbench/ClosedLoop-v0", config=config)
    obs, _ = env.reset(seed=args.seed)
    model = env.unwrapped._forecaster.model
    forward = model.forward
    seen = []

    def keep(inp):
        seen.append(inp)
        return forward(inp)

    model.forward = keep
    planner = LanePlanner.for_env(env, rng=np.random.default_rng(args.seed))
    for _ in range(args.steps):
        obs, *_ = env.step(planner.act(obs))
    env.close()
    fields = {f.name: getattr(seen[-1], f.name) for f in dataclasses.fields(seen[-1])}
    out: dict = {
        "agents": int(fields["agent_mask"].sum()),
        "map_elements": int(fields["map_mask"].sum()),
    }
    rows = {}
    for b in (int(x) for x in args.batches.split(",")):
        batch = type(seen[-1])(
            **{
                k: None if v is None else v.expand(b, *v.shape[1:]).contiguous()
                for k, v in fields.items()
            }
        )
        with torch.inference_mode():
            forward(batch)  # warm-up
            start = time.process_time()
            for _ in range(args.repeats):
                forward(batch)
            ms = 1e3 * (time.process_time() - start) / args.repeats
        rows[str(b)] = {"cpu_ms_per_forward": round(ms, 2), "cpu_ms_per_env": round(ms / b, 2)}
    base = rows[min(rows, key=int)]["cpu_ms_per_env"]
    for row in rows.values():
        row["per_env_speedup"] = round(base / row["cpu_ms_per_env"], 2)
    out["batches"] = rows
    print(json.dumps(out))


if __name__ == "__main__":
    main()
