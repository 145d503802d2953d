"""PPO (stable-baselines3) on the closed-loop env: does SUMO survive an RL trainer's actions?

Issue 16's crash came from PPO: an untrained policy steers hard, the env moves the ego with
libsumo's moveToXY, and SUMO 1.28 segfaulted at about step 1,937 of seed 0. This trains
stable-baselines3's PPO (MultiInputPolicy, one torch thread) for `--steps` env steps on the
default scenario (a new procedural road per episode) through `--interface`, and counts what
happened. A `SimulatorError` (SUMO failed but the process lives, e.g. a crashed TraCI child)
ends that episode as truncated and is counted in ``simulator_errors``; a segfault under libsumo
ends this process (exit status 139), which the caller sees; the steps done so far go to
stderr every 100 steps. The observation is shrunk (`OBS`) so that the MLP stays small: SUMO's
side of the env is the same. ``--old-takeover`` replays the takeover of before the fix of
issue 16 (the env takes the ego over even mid-lane-change), the baseline.

Prints JSON: {"seed", "interface", "steps", "resets", "episodes", "reasons": {reason: count},
"simulator_errors", "traffic_redraws", "cpu_s", "wall_s", "load_average"}.

    python benchmarks/ppo_closed_loop.py --seed 0 [--steps 5000] [--interface libsumo]
        [--old-takeover]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads: one core

import argparse  # noqa: E402
import collections  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402

import simbench.env  # noqa: E402, F401  (registers the ids)
from simbench.env.errors import SimulatorError  # noqa: E402

OBS = {"max_agents": 8, "max_map_elements": 16, "map_rank": 2, "num_modes": 2}


class Counting(gym.Wrapper):
    """Counts resets, episode ends and redraws; a SimulatorError ends the episode (truncated)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.resets = self.errors = self.redraws = self.steps = 0
        self.reasons: collections.Counter[str] = collections.Counter()
        self._last: Any = None

    def reset(self, **kwargs: Any) -> Any:
        self.resets += 1
        obs, info = self.env.reset(**kwargs)
        self.redraws += info.get("traffic_redraws", 0)
        self._last = obs
        return obs, info

    def step(self, action: Any) -> Any:
        self.steps += 1
        if self.steps % 100 == 0:
            print(f"steps {self.steps}", file=sys.stderr, flush=True)
        try:
            obs, reward, term, trunc, info = self.env.step(action)
        except SimulatorError as exc:
            self.errors += 1
            self.reasons["simulator_error"] += 1
            return self._last, 0.0, False, True, {"simulator_error": str(exc)}
        self._last = obs
        if term or trunc:
            self.reasons[info["episode"]["reason"]] += 1
        return obs, reward, term, trunc, info


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--interface", default="libsumo", choices=["libsumo", "traci"])
    parser.add_argument("--old-takeover", action="store_true", help="the baseline (pre-fix)")
    args = parser.parse_args()
    if args.old_takeover:
        import simbench.env.backends.sumo as sumo_backend

        sumo_backend._settled = lambda ls: True  # take over whatever SUMO is doing
    import torch
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    config = {**OBS, "traffic": {"interface": args.interface}}
    env = Counting(gym.make("simbench/ClosedLoop-v0", config=config))
    cpu, wall = time.process_time(), time.perf_counter()
    model = PPO("MultiInputPolicy", env, n_steps=512, batch_size=64, seed=args.seed, verbose=0)
    model.learn(total_timesteps=args.steps)
    out = {
        "seed": args.seed,
        "interface": args.interface,
        "old_takeover": args.old_takeover,
        "steps": int(model.num_timesteps),
        "resets": env.resets,
        "episodes": sum(env.reasons.values()),
        "reasons": dict(sorted(env.reasons.items())),
        "simulator_errors": env.errors,
        "traffic_redraws": env.redraws,
        "cpu_s": round(time.process_time() - cpu, 1),
        "wall_s": round(time.perf_counter() - wall, 1),
        "load_average": round(os.getloadavg()[0], 2),
    }
    env.close()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
