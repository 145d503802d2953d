"""Benchmark: the default mapper's inference latency, size and training throughput on CPU.

- ``infer_ms_per_frame``: median wall time of one forward pass on a single frame
  (B = 1, the (5, 200, 100) raster) with ``torch.set_num_threads(1)``, in milliseconds;
- ``infer_cpu_ms_per_frame``: the same pass's median CPU time of the calling thread
  (equal to the wall time on an idle machine, and unaffected by other processes);
- ``params``: number of parameters;
- ``train_frames_per_s``: frames per second of full training steps (forward, Hungarian
  matching, loss, backward, AdamW step) at the config's batch size and torch's default
  thread count (``train_threads``), on synthetic frames of random straight polylines
  (about 18 elements per frame, like the ``correlated`` scenario) or, with ``--data DIR``,
  on the first frames of a dataset; ``train_frames_per_cpu_s`` divides by the process's CPU
  time instead (all threads), which other processes on the machine do not inflate.

Prints one JSON object. Usage:
``python benchmarks/mapper.py [--config models/mapper-lrpd.toml] [--data DIR] [--steps 10]``
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from simbench.models.mapper.config import load_mapper_config
from simbench.models.mapper.losses import mapper_loss
from simbench.models.mapper.model import count_parameters
from simbench.models.mapper.run import build_mapper

ROOT = Path(__file__).resolve().parent.parent


def synthetic_batch(cfg, batch_size: int, elements: int, gen: torch.Generator) -> dict:
    """Random rasters, straight GT polylines in the BEV range and their observation (the GT
    plus 0.1 m noise: the mapper's proposals), for timing only."""
    m = cfg.model
    lo = torch.tensor([m.bev.x_min, m.bev.y_min])
    size = torch.tensor(m.bev.size)
    ends = lo + torch.rand(batch_size, elements, 2, 2, generator=gen) * size
    t = torch.linspace(0, 1, m.num_points)[:, None]
    points = ends[:, :, :1] * (1 - t) + ends[:, :, 1:] * t  # (B, K, N, 2)
    raster = (
        torch.rand(batch_size, m.in_channels, m.raster_height, m.raster_width, generator=gen) > 0.97
    ).float()
    classes = torch.randint(0, m.num_classes, (batch_size, elements), generator=gen)
    every = torch.ones(batch_size, elements, dtype=torch.bool)
    return {
        "raster": raster,
        "gt_classes": classes,
        "gt_points": points,
        "gt_closed": torch.zeros_like(every),
        "gt_mask": every,
        "obs_classes": classes,
        "obs_points": points + 0.1 * torch.randn(points.shape, generator=gen),
        "obs_visible": torch.ones(batch_size, elements, m.num_points, dtype=torch.bool),
        "obs_mask": every,
        "frame_id": [str(i) for i in range(batch_size)],
    }


def dataset_batch(path: str, batch_size: int) -> dict:
    from simbench.data.torch_dataset import MapDataset, collate_keyframes

    ds = MapDataset(path)
    return collate_keyframes([ds[i] for i in range(min(batch_size, len(ds)))])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "models" / "mapper-lrpd.toml"))
    parser.add_argument("--data", help="time training on this dataset's first frames")
    parser.add_argument("--steps", type=int, default=10, help="timed training steps")
    parser.add_argument("--rounds", type=int, default=30, help="timed inference passes")
    args = parser.parse_args()

    cfg = load_mapper_config(args.config)
    model = build_mapper(cfg.model, 0)
    gen = torch.Generator().manual_seed(0)
    train_threads = torch.get_num_threads()

    # Inference, one thread, one frame.
    torch.set_num_threads(1)
    model.eval()
    frame = synthetic_batch(cfg, 1, 18, gen)
    times, cpu_times = [], []
    with torch.no_grad():
        for i in range(args.rounds + 5):
            tic, cpu_tic = time.perf_counter(), time.thread_time()
            model.forward_batch(frame)
            if i >= 5:
                times.append(time.perf_counter() - tic)
                cpu_times.append(time.thread_time() - cpu_tic)
    infer_ms = 1000 * statistics.median(times)
    infer_cpu_ms = 1000 * statistics.median(cpu_times)

    # Training steps at the default thread count.
    torch.set_num_threads(train_threads)
    model.train()
    bs = cfg.train.batch_size
    batch = dataset_batch(args.data, bs) if args.data else synthetic_batch(cfg, bs, 18, gen)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr)
    step_times, step_cpu = [], []
    for i in range(args.steps + 2):
        tic, cpu_tic = time.perf_counter(), time.process_time()
        outputs = model.forward_batch(batch)
        loss = mapper_loss(model, outputs, batch, cfg.loss, kappa=1.0)["total"]
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.train.grad_clip)
        opt.step()
        if i >= 2:
            step_times.append(time.perf_counter() - tic)
            step_cpu.append(time.process_time() - cpu_tic)
    frames_per_s = len(batch["frame_id"]) / statistics.median(step_times)
    frames_per_cpu_s = len(batch["frame_id"]) / statistics.median(step_cpu)

    print(
        json.dumps(
            {
                "infer_ms_per_frame": round(infer_ms, 3),
                "infer_cpu_ms_per_frame": round(infer_cpu_ms, 3),
                "params": count_parameters(model),
                "train_frames_per_s": round(frames_per_s, 2),
                "train_frames_per_cpu_s": round(frames_per_cpu_s, 2),
                "train_threads": train_threads,
                "head": cfg.model.head,
                "config": str(Path(args.config).name),
            }
        )
    )


if __name__ == "__main__":
    main()
