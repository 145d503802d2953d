"""Benchmark: LRPD log_prob (forward + backward) against torch.distributions.

For each case (B elements, dim = 2N, rank R), in float32, it times ``log_prob(x).sum()`` and
``.backward()`` with respect to the mean, the diagonal D and the factor L, with κ = 1:

- ``lrpd``: `simbench.uncertainty.LRPDGauss` (Woodbury + determinant lemma, fused backward);
- ``torch_lowrank``: ``LowRankMultivariateNormal(mu, cov_factor=L, cov_diag=D)``;
- ``torch_full``: ``MultivariateNormal(mu, covariance_matrix=D + L Lᵀ)``.

Constructing each distribution (and, for ``torch_full``, the dense covariance) is part of the
forward; every contender keeps its default argument validation. Contenders run interleaved,
one call each per round, so that machine load affects them alike; times are medians over the
rounds after warm-up, in milliseconds. ``max_abs_diff`` is max |lrpd − torch_lowrank| of the
log_prob values (nats). Prints one JSON object to stdout:

    {"cases": [{"B", "dim", "rank", "lrpd_ms", "torch_lowrank_ms", "torch_full_ms",
                "max_abs_diff"}], "threads": int, "dtype": "float32", "rounds": int}

Usage: ``python benchmarks/uncertainty.py [--rounds 9] [--full-rounds 3] [--batch 8192]``
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.distributions import LowRankMultivariateNormal, MultivariateNormal

from simbench.uncertainty import LRPDGauss

CASES: tuple[tuple[int, int], ...] = ((40, 8), (100, 24))  # (dim = 2N, rank R)


@dataclass(frozen=True)
class Inputs:
    """Leaf tensors of one case: mean (B, 2N), diag (B, 2N), factor (B, 2N, R), x (B, 2N)."""

    mean: torch.Tensor
    diag: torch.Tensor
    factor: torch.Tensor
    x: torch.Tensor

    def clear_grads(self) -> None:
        for t in (self.mean, self.diag, self.factor):
            t.grad = None


def make_inputs(batch: int, dim: int, rank: int, generator: torch.Generator) -> Inputs:
    """Mapper-like parameters: D = softplus(·) + 0.01 m², L ~ 0.3·N(0, 1) m, x = μ + noise."""

    def randn(*shape: int) -> torch.Tensor:
        return torch.randn(*shape, generator=generator, dtype=torch.float32)

    mean = randn(batch, dim)
    diag = torch.nn.functional.softplus(randn(batch, dim)) + 0.01
    factor = 0.3 * randn(batch, dim, rank)
    x = mean + randn(batch, dim)
    return Inputs(
        mean.requires_grad_(), diag.requires_grad_(), factor.requires_grad_(), x.contiguous()
    )


def lrpd(p: Inputs) -> torch.Tensor:
    return LRPDGauss(p.mean, p.diag, p.factor, kappa=1.0).log_prob(p.x)


def torch_lowrank(p: Inputs) -> torch.Tensor:
    return LowRankMultivariateNormal(p.mean, cov_factor=p.factor, cov_diag=p.diag).log_prob(p.x)


def torch_full(p: Inputs) -> torch.Tensor:
    cov = torch.diag_embed(p.diag) + p.factor @ p.factor.mT
    return MultivariateNormal(p.mean, covariance_matrix=cov).log_prob(p.x)


def forward_backward(fn: Callable[[Inputs], torch.Tensor], p: Inputs) -> float:
    """Seconds for one forward + backward of fn(p).sum()."""
    p.clear_grads()
    start = time.perf_counter()
    fn(p).sum().backward()
    return time.perf_counter() - start


def run_case(batch: int, dim: int, rank: int, rounds: int, full_rounds: int) -> dict[str, object]:
    p = make_inputs(batch, dim, rank, torch.Generator().manual_seed(dim * 1000 + rank))
    contenders = {"lrpd": lrpd, "torch_lowrank": torch_lowrank, "torch_full": torch_full}
    times: dict[str, list[float]] = {name: [] for name in contenders}
    for fn in contenders.values():  # warm-up
        forward_backward(fn, p)
    for fn in (lrpd, torch_lowrank):
        forward_backward(fn, p)
    for i in range(rounds):
        for name, fn in contenders.items():
            if name != "torch_full" or i < full_rounds:
                times[name].append(forward_backward(fn, p))
    with torch.no_grad():
        diff = (lrpd(p) - torch_lowrank(p)).abs().max().item()
    ms = {name: round(1e3 * statistics.median(ts), 3) for name, ts in times.items()}
    return {
        "B": batch,
        "dim": dim,
        "rank": rank,
        "lrpd_ms": ms["lrpd"],
        "torch_lowrank_ms": ms["torch_lowrank"],
        "torch_full_ms": ms["torch_full"],
        "max_abs_diff": diff,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8192, help="elements per batch B")
    parser.add_argument("--rounds", type=int, default=9, help="timed rounds (lrpd, lowrank)")
    parser.add_argument("--full-rounds", type=int, default=3, help="timed rounds (full MVN)")
    args = parser.parse_args()
    threads = len(os.sched_getaffinity(0))
    torch.set_num_threads(threads)
    cases = [
        run_case(args.batch, dim, rank, args.rounds, min(args.full_rounds, args.rounds))
        for dim, rank in CASES
    ]
    out = {"cases": cases, "threads": threads, "dtype": "float32", "rounds": args.rounds}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
