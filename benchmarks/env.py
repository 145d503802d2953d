"""Closed-loop env throughput: simulated seconds per wall-clock second, one process.

Three measurements in the same run, on one core (BLAS and torch limited to one thread):

- ``pipeline_sim_s_per_s``: the whole env step at 10 Hz on the SUMO backend — traffic, the
  ego's bicycle model, GT patch, corruptor, map estimate (``observation`` with its LRPD
  decomposition), constant-velocity forecasts, safety metrics — plus the built-in planner's
  decision; ``pipeline_predictor_sim_s_per_s`` the same with the HiVT-style predictor instead
  of constant velocity (``--predictor RUN``, else a randomly initialised predictor of the
  default HiVT-64 size: throughput does not depend on the weights);
- ``pipeline_mapper_predictor_sim_s_per_s``: the trained mapper in the loop (``--mapper RUN``,
  default the quick reference LRPD mapper ``models/reference/quick/mapper-lrpd``) and a
  trained predictor (``--loop-predictor RUN``, default the quick reference
  ``models/reference/quick/predictor-lrpd``: the pair the quick bench's closed loop drives
  with — trained forecasts, not random ones, because the planner's collision risk costs more
  the more (agent, mode) pairs come near the ego); the ``_map_update_0p5`` keys run perception
  and mapping every 0.5 s instead of every step (``map_update_s``, the map carried by the
  ego's motion in between), with constant velocity and with mapper + predictor;
- ``..._vector{B}`` keys: the same two configurations with perception every 0.5 s in the vector
  env (``gym.make_vec``, `simbench.env.vector`) of ``--num-envs`` B envs, each in a worker
  process, one planner per env here, the mapper's and predictor's calls batched across the
  envs; CPU time is this process's plus the workers' (read from /proc), so the ``cpu_`` rate is
  per core; the wall rate uses both cores. The baseline in the same run, ``..._lone{B}``: the
  same B episodes (seeds seed … seed + B − 1) one after the other in one env, per CPU second;
  ``..._vector_over_lone`` the ratio of the two CPU rates, the two taking turns over
  ``--rounds`` rounds (this machine's speed drifts within minutes; ``..._per_round`` gives
  each round's ratio);
- ``sim_only_sim_s_per_s``: the SUMO backend alone (ego moved by the bicycle model with a
  fixed action, libsumo traffic, every vehicle's state read back each 0.1 s step);
- ``highway_v0_sim_s_per_s``: highway-env's own ``highway-v0`` at its default 15 Hz
  simulation (1 Hz policy, Kinematics observation, IDLE action) with the same number of
  vehicles as the SUMO runs had on average (``vehicles``).

Every rate is that of a warmed-up process: a 1-s episode with the mapper and predictor runs
first, untimed (``warm_up_cpu_s``: the compiled planner and lane-anchor loops load once per
process, torch and SUMO pay their first calls); vector-env workers are fresh processes and
pay it inside their timing.

Rates are simulated seconds per wall-clock second; the ``cpu_`` keys give the same per second
of this process's CPU time, which is what a shared machine does not distort (on an idle core
the two agree). Prints JSON: {"pipeline_sim_s_per_s": float, "sim_only_sim_s_per_s": float,
"highway_v0_sim_s_per_s": float, "vehicles": int, "pipeline_predictor_sim_s_per_s": float,
"cpu_...": float, "sim_only_over_highway_v0": float, "load_average": float,
"stage_cpu_ms_per_step": {stage: CPU ms per 0.1 s step}, the same "..._predictor"}: the
stages are simulation (SUMO + reading the vehicles back), map_patch (GT patch), corruptor,
map_estimate, forecaster, safety_metrics and planner, wrapped on the env instance; "other"
is the rest of the step (observation assembly, lane matching, the bicycle model).

    python benchmarks/env.py [--seconds 60] [--seed 0] [--predictor RUN] [--mapper RUN]
        [--loop-predictor RUN] [--num-envs 8] [--rounds 2]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads: one core per measurement

import argparse  # noqa: E402  (the thread limits above come first)
import json  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import simbench.env  # noqa: E402, F401  (registers the ids)
from simbench.planning.lane import LanePlanner  # noqa: E402

REFERENCES = Path(__file__).resolve().parents[1] / "models/reference/quick"
REFERENCE_MAPPER = REFERENCES / "mapper-lrpd"
REFERENCE_PREDICTOR = REFERENCES / "predictor-lrpd"


def models_in_loop(
    mapper: str | Path = REFERENCE_MAPPER, predictor: str | Path = REFERENCE_PREDICTOR
) -> dict:
    """The env config that puts a trained mapper and a trained predictor in the loop (default:
    the quick reference LRPD pair, the one the bench's closed loop drives with)."""
    return {
        "map_estimator": "mapper",
        "mapper_run": str(mapper),
        "forecaster": "predictor",
        "predictor_run": str(predictor),
    }


CONFIG = {
    "scenario": "correlated",
    "road_seed": 1,
    "map_estimator": "observation",
    "map_uncertainty": "full",
    "traffic": {"insertion_rate": 2.0, "warmup_s": 30.0},
    "terminate_on_collision": False,
    "terminate_on_offroad": False,
}


class Clock:
    """Wall-clock and process CPU seconds of a block."""

    def __enter__(self) -> Clock:
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._wall
        self.cpu = time.process_time() - self._cpu


STAGES = {  # stage -> (attribute of the env holding it, method)
    "simulation": ("_backend", "step"),
    "map_patch": ("_extractor", "extract"),
    "corruptor": ("_corruptor", "corrupt"),
    "map_estimate": ("_estimator", "estimate"),
    "forecaster": ("_forecaster", "forecast"),
    "safety_metrics": ("_scorer", "update"),
}


class StageTimer:
    """CPU seconds per pipeline stage: wraps the stages' methods on one env instance."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}

    def wrap(self, name: str, owner: object, method: str) -> None:
        inner = getattr(owner, method)
        self.cpu.setdefault(name, 0.0)

        def timed(*args, **kwargs):
            t0 = time.process_time()
            try:
                return inner(*args, **kwargs)
            finally:
                self.cpu[name] += time.process_time() - t0

        setattr(owner, method, timed)

    def attach(self, env: object) -> None:
        """Wrap every stage in `STAGES` that `env` has (after `reset`: the backend and
        estimator exist from then on)."""
        for name, (attr, method) in STAGES.items():
            owner = getattr(env, attr, None)
            if owner is not None and hasattr(owner, method):
                self.wrap(name, owner, method)


def pipeline(
    seconds: float, seed: int, extra: dict, actions: list | None = None
) -> tuple[float, float, float, dict]:
    """(sim s per wall s, per CPU s, mean vehicles, CPU ms per step of each stage) of env +
    planner over `seconds`; the planner's actions are appended to `actions` if given."""
    env = gym.make("simbench/ClosedLoop-v0", config={**CONFIG, "episode_s": seconds, **extra})
    obs, _ = env.reset(seed=seed)
    planner = LanePlanner.for_env(env, rng=np.random.default_rng(seed))
    timer = StageTimer()
    timer.attach(env.unwrapped)
    timer.wrap("planner", planner, "act")
    vehicles, steps, done = [], 0, False
    with Clock() as clock:
        while not done:
            action = planner.act(obs)
            if actions is not None:
                actions.append(action.tolist())
            obs, _, term, trunc, _ = env.step(action)
            vehicles.append(len(env.unwrapped._history._frames[-1][0].ids) + 1)
            steps += 1
            done = term or trunc
    env.close()
    stages = {k: 1e3 * v / steps for k, v in timer.cpu.items()}
    stages["other"] = 1e3 * clock.cpu / steps - sum(stages.values())
    stages = {k: round(v, 2) for k, v in stages.items()}
    return steps * 0.1 / clock.wall, steps * 0.1 / clock.cpu, float(np.mean(vehicles)), stages


def warm_up(seed: int, extra: dict) -> float:
    """CPU seconds of a 1-s episode run before any clock starts: it loads the compiled planner
    and lane-anchor loops (numba, from the on-disk cache: once per process) and pays torch's
    and SUMO's first calls, so that the rates below are those of a process that drives many
    episodes (a rollout or sweep worker); the key ``warm_up_cpu_s`` reports the cost."""
    with Clock() as clock:
        pipeline(1.0, seed, extra)
    return clock.cpu


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process `pid` so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def vector_pipeline(seconds: float, seed: int, extra: dict, num_envs: int) -> tuple[float, float]:
    """(sim s per wall s, per CPU s of this process and the workers) of the vector env of
    `num_envs` envs + one planner per env over `seconds` of each env."""
    from gymnasium.vector.utils import iterate

    config = {**CONFIG, "episode_s": seconds, **extra}
    envs = gym.make_vec("simbench/ClosedLoop-v0", num_envs=num_envs, config=config)
    obs, _ = envs.reset(seed=[seed + i for i in range(num_envs)])
    space = envs.single_action_space
    planners = [
        LanePlanner(None, space.low, space.high, np.random.default_rng(seed + i))
        for i in range(num_envs)
    ]
    pids = [p.pid for p in envs._processes]
    steps = round(seconds / 0.1)
    workers0 = sum(_cpu_s(pid) for pid in pids)
    with Clock() as clock:
        for _ in range(steps):
            split = iterate(envs.observation_space, obs)
            actions = np.stack([p.act(o) for p, o in zip(planners, split, strict=True)])
            obs, *_ = envs.step(actions)
    workers = sum(_cpu_s(pid) for pid in pids) - workers0
    envs.close()
    simulated = num_envs * steps * 0.1
    return simulated / clock.wall, simulated / (clock.cpu + workers)


def vector_against_lone(
    args: argparse.Namespace, change: dict
) -> tuple[float, float, float, list[float]]:
    """(vector wall rate, vector CPU rate, lone CPU rate, per-round CPU ratios) over
    `args.rounds` rounds, vector and lone taking turns (which goes first alternates): this
    machine's speed drifts within minutes, so back-to-back blocks would read the drift."""
    simulated = args.num_envs * args.seconds
    seeds = range(args.seed, args.seed + args.num_envs)
    vec_wall = vec_cpu = lone_cpu = 0.0
    ratios = []
    for r in range(args.rounds):
        cost = {}
        for kind in ("vector", "lone") if r % 2 == 0 else ("lone", "vector"):
            if kind == "vector":
                wall, cpu = vector_pipeline(args.seconds, args.seed, change, args.num_envs)
                vec_wall += simulated / wall
                cost[kind] = simulated / cpu
            else:
                cost[kind] = sum(args.seconds / pipeline(args.seconds, s, change)[1] for s in seeds)
        vec_cpu += cost["vector"]
        lone_cpu += cost["lone"]
        ratios.append(cost["lone"] / cost["vector"])
    total = args.rounds * simulated
    return total / vec_wall, total / vec_cpu, total / lone_cpu, ratios


def sim_only(seconds: float, seed: int) -> tuple[float, float, float]:
    """(sim s per wall s, per CPU s, mean vehicles) of the SUMO backend stepping the ego."""
    env = gym.make("simbench/ClosedLoop-v0", config={**CONFIG, "episode_s": seconds}).unwrapped
    env.reset(seed=seed)
    backend, model = env._backend, env.config.kinematics
    ego = env._ego.copy()
    vehicles = []
    steps = round(seconds / 0.1)
    with Clock() as clock:
        for _ in range(steps):
            ego = model.step(ego, 0.0, 0.0, 0.1)
            frame = backend.step(ego)
            vehicles.append(len(frame.ids) + 1)
    env.close()
    return steps * 0.1 / clock.wall, steps * 0.1 / clock.cpu, float(np.mean(vehicles))


def highway_v0(vehicles: int, seconds: float, seed: int) -> tuple[float, float]:
    """(sim s per wall s, per CPU s) of highway-env's highway-v0 with `vehicles` vehicles
    (the ego included) at its default 15 Hz simulation and 1 Hz policy."""
    import highway_env  # noqa: F401

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = gym.make("highway-v0", disable_env_checker=True)
    env.unwrapped.configure({"vehicles_count": max(vehicles - 1, 1)})
    env.reset(seed=seed)
    policy_dt = 1.0 / env.unwrapped.config["policy_frequency"]
    idle = 1  # DiscreteMetaAction IDLE
    simulated = 0.0
    with Clock() as clock:
        while simulated < seconds:
            _, _, term, trunc, _ = env.step(idle)
            simulated += policy_dt
            if term or trunc:
                env.reset()
    env.close()
    return simulated / clock.wall, simulated / clock.cpu


def untrained_predictor(root: Path) -> Path:
    """A predictor run directory with the default config and random weights."""
    from simbench.models.predictor.run import PredictorRunConfig, write_untrained_run

    return write_untrained_run(PredictorRunConfig(), root)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--predictor", help="a trained predictor run (default: random weights)")
    parser.add_argument("--mapper", default=str(REFERENCE_MAPPER), help="a trained mapper run")
    parser.add_argument(
        "--loop-predictor",
        default=str(REFERENCE_PREDICTOR),
        help="the trained predictor run driven with the mapper",
    )
    parser.add_argument("--num-envs", type=int, default=8, help="envs of the vector env runs")
    parser.add_argument(
        "--rounds", type=int, default=2, help="turns of vector env and lone episodes"
    )
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    mapper = models_in_loop(args.mapper, args.loop_predictor)
    warm = warm_up(args.seed, mapper)
    pipe, pipe_cpu, veh_pipe, stages = pipeline(args.seconds, args.seed, {})
    sim, sim_cpu, veh_sim = sim_only(args.seconds, args.seed)
    vehicles = round((veh_pipe + veh_sim) / 2)
    hw, hw_cpu = highway_v0(vehicles, min(args.seconds, 30.0), args.seed)
    slow_map = {"map_update_s": 0.5}
    more = {}
    with tempfile.TemporaryDirectory() as tmp:
        run = args.predictor or str(untrained_predictor(Path(tmp)))
        extra = {"forecaster": "predictor", "predictor_run": run}
        pred, pred_cpu, _, pred_stages = pipeline(args.seconds, args.seed, extra)
        for key, change in (
            ("pipeline_map_update_0p5", slow_map),
            ("pipeline_mapper_predictor", mapper),
            ("pipeline_mapper_predictor_map_update_0p5", {**mapper, **slow_map}),
        ):
            wall, cpu, _, st = pipeline(args.seconds, args.seed, change)
            more[f"{key}_sim_s_per_s"] = round(wall, 3)
            more[f"cpu_{key}_sim_s_per_s"] = round(cpu, 3)
            more[f"stage_cpu_ms_per_step_{key.removeprefix('pipeline_')}"] = st
        for key, change in (
            ("pipeline_map_update_0p5", slow_map),
            ("pipeline_mapper_predictor_map_update_0p5", {**mapper, **slow_map}),
        ):
            wall, cpu, lone, ratios = vector_against_lone(args, change)
            more[f"{key}_vector{args.num_envs}_sim_s_per_s"] = round(wall, 3)
            more[f"cpu_{key}_vector{args.num_envs}_sim_s_per_s"] = round(cpu, 3)
            more[f"cpu_{key}_lone{args.num_envs}_sim_s_per_s"] = round(lone, 3)
            more[f"cpu_{key}_vector_over_lone"] = round(cpu / lone, 3)
            more[f"cpu_{key}_vector_over_lone_per_round"] = [round(r, 3) for r in ratios]
    out = {
        "pipeline_sim_s_per_s": round(pipe, 3),
        "sim_only_sim_s_per_s": round(sim, 2),
        "highway_v0_sim_s_per_s": round(hw, 3),
        "vehicles": vehicles,
        "pipeline_predictor_sim_s_per_s": round(pred, 3),
        "cpu_pipeline_sim_s_per_s": round(pipe_cpu, 3),
        "cpu_sim_only_sim_s_per_s": round(sim_cpu, 2),
        "cpu_highway_v0_sim_s_per_s": round(hw_cpu, 3),
        "cpu_pipeline_predictor_sim_s_per_s": round(pred_cpu, 3),
        "sim_only_over_highway_v0": round(sim / hw, 1),
        "cpu_sim_only_over_highway_v0": round(sim_cpu / hw_cpu, 1),
        "load_average": round(os.getloadavg()[0], 2),
        "warm_up_cpu_s": round(warm, 2),
        "stage_cpu_ms_per_step": stages,
        "stage_cpu_ms_per_step_predictor": pred_stages,
        **more,
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
