"""Benchmark: where a mapper training step spends its CPU time.

Runs `--steps` training steps of the mapper of `--config` on `--data` (batch 8, one torch
thread, AdamW) and prints one JSON object: CPU seconds per step and the share of the data
loading, the encoder, the decoder with its heads, the loss (Hungarian matching included) and
backward + optimiser step, plus the Hungarian solver's own share. CPU time (process time),
so the numbers hold on a busy machine.

    python benchmarks/mapper_step_profile.py --config models/mapper-lrpd.toml --data DIR
        [--steps 15] [--proposals observation|none]
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch.utils.data import DataLoader

import simbench.models.mapper.losses as losses
from simbench.data import MapDataset, collate_keyframes
from simbench.models.mapper.config import load_mapper_config
from simbench.models.mapper.run import build_mapper


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True)
    parser.add_argument("--data", required=True)
    parser.add_argument("--steps", type=int, default=15)
    parser.add_argument("--proposals", choices=("observation", "none"), default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_mapper_config(args.config)
    model_cfg = cfg.model
    if args.proposals is not None:
        from dataclasses import replace

        model_cfg = replace(model_cfg, proposals=args.proposals)
    model = build_mapper(model_cfg, 0)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr)
    loader = DataLoader(
        MapDataset(args.data),
        batch_size=8,
        shuffle=True,
        collate_fn=collate_keyframes,
        generator=torch.Generator().manual_seed(0),
    )
    parts = dict.fromkeys(("data", "encoder", "decoder+heads", "loss", "backward+step"), 0.0)
    solver = [0.0]
    hungarian = losses.hungarian_match

    def timed_hungarian(*a, **k):
        start = time.process_time()
        result = hungarian(*a, **k)
        solver[0] += time.process_time() - start
        return result

    losses.hungarian_match = timed_hungarian
    batches = iter(loader)
    for _ in range(args.steps):
        t = time.process_time()
        batch = next(batches)
        parts["data"] += time.process_time() - t
        t = time.process_time()
        with torch.no_grad():
            model.encoder(batch["raster"])  # timed alone; the forward below runs it again
        parts["encoder"] += time.process_time() - t
        t = time.process_time()
        outputs = model.forward_batch(batch)
        parts["decoder+heads"] += time.process_time() - t
        t = time.process_time()
        terms = losses.mapper_loss(model, outputs, batch, cfg.loss, 1.0)
        parts["loss"] += time.process_time() - t
        t = time.process_time()
        opt.zero_grad()
        terms["total"].backward()
        opt.step()
        parts["backward+step"] += time.process_time() - t
    parts["decoder+heads"] -= parts["encoder"]
    total = sum(parts.values())
    print(
        json.dumps(
            {
                "config": args.config,
                "proposals": model_cfg.proposals,
                "steps": args.steps,
                "cpu_s_per_step": total / args.steps,
                "share": {k: round(v / total, 3) for k, v in parts.items()},
                "hungarian_share": round(solver[0] / total, 3),
            }
        )
    )


if __name__ == "__main__":
    main()
