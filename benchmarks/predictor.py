"""Benchmark: the predictor's inference latency, size and training throughput on CPU.

- ``infer_ms_30_agents``: median wall time of one forward pass on one scene of 30 agents
  (21 history steps) and 40 map elements of 20 points with LRPD features, with
  ``torch.set_num_threads(1)``, in milliseconds; ``infer_ms_30_agents_best`` the fastest
  pass; ``infer_cpu_ms_30_agents`` the median CPU time of the calling thread (on a shared
  machine it is less disturbed by other processes than the wall time) and ``..._best`` the
  least;
- ``params``: number of parameters;
- ``train_scenes_per_s``: keyframes per second of full training steps (forward, loss,
  backward, AdamW) at the config's batch size with ``--train-threads`` threads (default 1), on
  synthetic keyframes like the ``correlated`` preset's (6 agents, 40 elements) or, with
  ``--data DIR [--maps gt|EXPORT]``, on the first keyframes of a dataset;
  ``train_scenes_per_cpu_s`` the same per CPU second of the process (all its threads);
  ``train_minutes_per_1000_keyframes_x20`` converts it to the wall time of 20 epochs on 1000
  keyframes.

Prints one JSON object. Usage:
``python benchmarks/predictor.py [--config models/predictor-lrpd.toml] [--data DIR]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from simbench.models.predictor import HiVTPredictor, PredictorInput, prediction_loss
from simbench.models.predictor.run import load_predictor_config
from simbench.train.predictor import iterate_batches, predictor_dataset

ROOT = Path(__file__).resolve().parent.parent


def synthetic_scene(
    batch: int, agents: int, elements: int, cfg, gen: torch.Generator
) -> tuple[PredictorInput, torch.Tensor]:
    """Agents on arcs around the ego and straight map elements (timing only)."""
    m = cfg.model
    t_hist = torch.arange(-m.history_steps, m.future_steps + 1, dtype=torch.float32) * 0.1
    heading = torch.rand(batch, agents, generator=gen) * 6.283
    speed = 3 + 10 * torch.rand(batch, agents, generator=gen)
    turn = (torch.rand(batch, agents, generator=gen) - 0.5) * 0.4  # rad/s
    start = (torch.rand(batch, agents, 2, generator=gen) - 0.5) * torch.tensor([60.0, 30.0])
    yaw = heading[..., None] + turn[..., None] * t_hist
    vel = speed[..., None, None] * torch.stack([yaw.cos(), yaw.sin()], -1)
    traj = start[:, :, None] + vel.cumsum(2) * 0.1
    traj = traj - traj[:, :, m.history_steps : m.history_steps + 1] + start[:, :, None]
    hist, fut = traj[:, :, : m.history_steps + 1], traj[:, :, m.history_steps + 1 :]
    ends = (torch.rand(batch, elements, 2, 2, generator=gen) - 0.5) * torch.tensor([60.0, 30.0])
    s = torch.linspace(0, 1, 20)[:, None]
    mean = ends[:, :, None, 0] * (1 - s) + ends[:, :, None, 1] * s
    r = m.map_rank
    inp = PredictorInput(
        history=hist,
        history_valid=torch.ones(hist.shape[:3], dtype=torch.bool),
        heading=yaw[:, :, m.history_steps],
        agent_mask=torch.ones(batch, agents, dtype=torch.bool),
        map_mean=mean,
        map_cov=torch.eye(2).expand(batch, elements, 20, 2, 2) * 0.05,
        map_lowrank=torch.randn(batch, elements, 20, 2, r, generator=gen) * 0.1,
        map_score=torch.rand(batch, elements, generator=gen),
        map_class=torch.randint(0, 4, (batch, elements), generator=gen),
        map_mask=torch.ones(batch, elements, dtype=torch.bool),
    )
    return inp, fut


def time_inference(model: HiVTPredictor, inp: PredictorInput, repeats: int) -> dict[str, float]:
    torch.set_num_threads(1)
    wall, cpu = [], []
    with torch.inference_mode():
        for _ in range(5):
            model(inp)
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            model(inp)
            cpu.append((time.thread_time() - c0) * 1e3)
            wall.append((time.perf_counter() - t0) * 1e3)
    return {
        "infer_ms_30_agents": statistics.median(wall),
        "infer_ms_30_agents_best": min(wall),
        "infer_cpu_ms_30_agents": statistics.median(cpu),
        "infer_cpu_ms_30_agents_best": min(cpu),
    }


def time_training(model: HiVTPredictor, batches: list, threads: int) -> tuple[float, float]:
    """(keyframes per wall second, keyframes per CPU second of the process)."""
    torch.set_num_threads(threads)
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step(inp: PredictorInput, fut: torch.Tensor, valid: torch.Tensor) -> None:
        loss = prediction_loss(model(inp), fut, valid, inp.agent_mask)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()

    step(*batches[0])  # warm-up
    start, cpu = time.perf_counter(), time.process_time()
    for b in batches:
        step(*b)
    scenes = sum(int(b[0].agent_mask.shape[0]) for b in batches)
    return scenes / (time.perf_counter() - start), scenes / (time.process_time() - cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "models" / "predictor-lrpd.toml"))
    parser.add_argument("--data", help="dataset directory for the training throughput")
    parser.add_argument("--maps", default="gt", help="'gt' or a mapper export for --data")
    parser.add_argument("--agents", type=int, default=30)
    parser.add_argument("--elements", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=50, help="timed forward passes")
    parser.add_argument("--train-steps", type=int, default=8)
    parser.add_argument("--train-threads", type=int, default=1)
    args = parser.parse_args()

    cfg = load_predictor_config(args.config)
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = HiVTPredictor(cfg.model).eval()
    inp, _ = synthetic_scene(1, args.agents, args.elements, cfg, gen)
    result: dict[str, object] = {"config": Path(args.config).name}
    result.update(time_inference(model, inp, args.repeats))
    result["params"] = sum(p.numel() for p in model.parameters())

    bs = cfg.train.batch_size
    if args.data:
        ds = predictor_dataset(cfg, args.data, args.maps)
        batches = [
            (b.inputs, b.future, b.future_valid)
            for b, _ in zip(iterate_batches(ds, bs, cfg.model.map_rank), range(args.train_steps))
        ]
    else:
        batches = []
        for _ in range(args.train_steps):
            b, fut = synthetic_scene(bs, 6, args.elements, cfg, gen)
            batches.append((b, fut, torch.ones(fut.shape[:3], dtype=torch.bool)))
    rate, cpu_rate = time_training(model, batches, args.train_threads)
    result["train_scenes_per_s"] = rate
    result["train_scenes_per_cpu_s"] = cpu_rate
    result["train_threads"] = args.train_threads
    result["train_minutes_per_1000_keyframes_x20"] = 1000 * 20 / rate / 60
    print(json.dumps(result, sort_keys=True))


if __name__ == "__main__":
    main()
