"""libsumo vs TraCI: env steps per second of the SUMO backend through each interface.

The same episodes (same seeds, same planner) run through ``traffic.interface = "libsumo"``
(SUMO in this process) and ``"traci"`` (SUMO in a child process over a socket), one process,
one thread. Two measurements per interface:

- ``env``: whole env steps (traffic, perception, map estimate, forecasts, scores) driven by the
  built-in planner;
- ``sim_only``: the SUMO backend alone (the ego moved by the bicycle model with a fixed action,
  every vehicle read back each 0.1 s step), where the interface's cost shows undiluted.

CPU seconds count this process and, for TraCI, the SUMO child too (from /proc, Linux); on a
busy machine compare the ``cpu_`` keys. ``same_observations`` says whether both interfaces gave
bit-identical observations over the env run. Prints JSON with the ratios libsumo / traci
(the baseline is libsumo, measured in the same run):

    python benchmarks/sumo_interface.py [--seconds 30] [--episodes 2]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads: one core per measurement

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from typing import Any  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import simbench.env  # noqa: E402, F401  (registers the ids)
from simbench.planning.lane import LanePlanner  # noqa: E402

CONFIG = {
    "scenario": "correlated",
    "road_seed": 1,
    "traffic": {"insertion_rate": 2.0, "warmup_s": 30.0},
    "terminate_on_collision": False,
    "terminate_on_offroad": False,
}


def _child_cpu(env: Any) -> float:
    """CPU seconds of the env's SUMO child so far (0 for libsumo)."""
    pid = getattr(env.unwrapped._backend._ls, "pid", None)
    if pid is None:
        return 0.0
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run(interface: str, seconds: float, episodes: int, sim_only: bool) -> dict[str, Any]:
    config = {**CONFIG, "episode_s": seconds}
    config["traffic"] = {**CONFIG["traffic"], "interface": interface}
    env = gym.make("simbench/ClosedLoop-v0", config=config)
    steps, wall, cpu, obs_log = 0, 0.0, 0.0, []
    for ep in range(episodes):
        obs, _ = env.reset(seed=ep)
        planner = LanePlanner.for_env(env, rng=np.random.default_rng(ep))
        u = env.unwrapped
        ego, done = u._ego.copy(), False
        c0, w0, k0 = time.process_time(), time.perf_counter(), _child_cpu(env)
        while not done:
            if sim_only:
                ego = u.config.kinematics.step(ego, 0.0, 0.0, 0.1)
                u._backend.step(ego)
                done = steps + 1 >= (ep + 1) * round(seconds / 0.1)
            else:
                obs, _, term, trunc, _ = env.step(planner.act(obs))
                obs_log.append(b"".join(v.tobytes() for _, v in sorted(obs.items())))
                done = term or trunc
            steps += 1
        cpu += time.process_time() - c0 + _child_cpu(env) - k0
        wall += time.perf_counter() - w0
    env.close()
    return {"steps_per_s": steps / wall, "cpu_steps_per_s": steps / cpu, "obs": obs_log}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated s per episode")
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    out: dict[str, Any] = {}
    logs = {}
    for mode in ("env", "sim_only"):
        for interface in ("libsumo", "traci"):
            r = run(interface, args.seconds, args.episodes, mode == "sim_only")
            out[f"{mode}_{interface}_steps_per_s"] = round(r["steps_per_s"], 1)
            out[f"cpu_{mode}_{interface}_steps_per_s"] = round(r["cpu_steps_per_s"], 1)
            logs[(mode, interface)] = r["obs"]
        for key in (f"{mode}", f"cpu_{mode}"):
            ratio = out[f"{key}_libsumo_steps_per_s"] / out[f"{key}_traci_steps_per_s"]
            out[f"{key}_libsumo_over_traci"] = round(ratio, 2)
    out["same_observations"] = logs[("env", "libsumo")] == logs[("env", "traci")]
    out["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
