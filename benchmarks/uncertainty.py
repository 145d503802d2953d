"""Benchmark: LRPD log_prob (forward + backward) against torch.distributions.

For each case (B elements, dim = 2N, rank R), in float32, it times ``log_prob(x).sum()`` and
``.backward()`` with respect to the mean, the diagonal D and the factor L, with κ = 1:

- ``lrpd``: `simbench.uncertainty.LRPDGauss` (Woodbury + determinant lemma, analytic backward)
  with its default argument validation (finiteness and positivity scans, ``validate=True``);
- ``lrpd_unvalidated``: the same with ``validate=False`` (the trainer's cheap path);
- ``torch_lowrank``: ``LowRankMultivariateNormal(mu, cov_factor=L, cov_diag=D)``;
- ``torch_full``: ``MultivariateNormal(mu, covariance_matrix=D + L Lᵀ)``.

Constructing each distribution (and, for ``torch_full``, the dense covariance) is part of the
forward; the torch contenders keep their default argument validation, so the two speed-ups,
``speedup_vs_lowrank`` and ``speedup_vs_full``, compare validated ``lrpd`` with validated
torch. Contenders run interleaved, one call each per round, so that machine load affects them
alike; times are medians over the rounds after warm-up of the process CPU time (robust to
other jobs on the machine; with one thread it is the compute time), in milliseconds.
``max_abs_diff`` is max |lrpd − torch_lowrank| of the log_prob values (nats) and
``max_rel_grad_diff`` the largest elementwise |Δ| / max(|g|, 1) between the two gradients of
mean, diag and factor. ``load_avg`` is the 1-minute load average before and after the run.
Prints one JSON object to stdout:

    {"cases": [{"B", "dim", "rank", "lrpd_ms", "lrpd_unvalidated_ms", "torch_lowrank_ms",
                "torch_full_ms", "speedup_vs_lowrank", "speedup_vs_full", "max_abs_diff",
                "max_rel_grad_diff"}],
     "threads": int, "dtype": "float32", "rounds": int, "full_rounds": int, "clock": str,
     "load_avg": [before, after]}

Usage: ``python benchmarks/uncertainty.py [--rounds 9] [--full-rounds 3] [--batch 8192]
[--threads T]``. T defaults to $OMP_NUM_THREADS, else 1: one thread measures the work itself
and stays comparable on a shared machine, where two or more threads oversubscribed by other
jobs mostly measure the waits at OpenMP barriers (small ops suffer most).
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


def lrpd_unvalidated(p: Inputs) -> torch.Tensor:
    return LRPDGauss(p.mean, p.diag, p.factor, kappa=1.0, validate=False).log_prob(p.x)


def torch_lowrank(p: Inputs) -> torch.Tensor:
    return LowRankMultivariateNormal(p.mean, cov_factor=p.factor, cov_diag=p.diag).log_prob(p.x)


def torch_full(p: Inputs) -> torch.Tensor:
    cov = torch.diag_embed(p.diag) + p.factor @ p.factor.mT
    return MultivariateNormal(p.mean, covariance_matrix=cov).log_prob(p.x)


def forward_backward(fn: Callable[[Inputs], torch.Tensor], p: Inputs) -> float:
    """Process CPU seconds for one forward + backward of fn(p).sum()."""
    p.clear_grads()
    start = time.process_time()
    fn(p).sum().backward()
    return time.process_time() - start


def gradients(fn: Callable[[Inputs], torch.Tensor], p: Inputs) -> list[torch.Tensor]:
    """[log_prob, ∂/∂mean, ∂/∂diag, ∂/∂factor] of fn(p).sum()."""
    p.clear_grads()
    out = fn(p)
    out.sum().backward()
    grads = [t.grad for t in (p.mean, p.diag, p.factor)]
    assert all(g is not None for g in grads)
    return [out.detach(), *grads]  # type: ignore[list-item]


def run_case(batch: int, dim: int, rank: int, rounds: int, full_rounds: int) -> dict[str, object]:
    p = make_inputs(batch, dim, rank, torch.Generator().manual_seed(dim * 1000 + rank))
    contenders = {
        "lrpd": lrpd,
        "lrpd_unvalidated": lrpd_unvalidated,
        "torch_lowrank": torch_lowrank,
        "torch_full": torch_full,
    }
    times: dict[str, list[float]] = {name: [] for name in contenders}
    for fn in contenders.values():  # warm-up
        forward_backward(fn, p)
    for fn in (lrpd, lrpd_unvalidated, torch_lowrank):
        forward_backward(fn, p)
    for i in range(rounds):
        for name, fn in contenders.items():
            if name != "torch_full" or i < full_rounds:
                times[name].append(forward_backward(fn, p))
    ours, ref = gradients(lrpd, p), gradients(torch_lowrank, p)
    p.clear_grads()
    diff = (ours[0] - ref[0]).abs().max().item()
    grad_diff = max(
        ((a - b).abs() / b.abs().clamp_min(1.0)).max().item()
        for a, b in zip(ours[1:], ref[1:], strict=True)
    )
    ms = {name: 1e3 * statistics.median(ts) for name, ts in times.items()}
    return {
        "B": batch,
        "dim": dim,
        "rank": rank,
        **{f"{name}_ms": round(value, 3) for name, value in ms.items()},
        "speedup_vs_lowrank": round(ms["torch_lowrank"] / ms["lrpd"], 2),
        "speedup_vs_full": round(ms["torch_full"] / ms["lrpd"], 1),
        "max_abs_diff": diff,
        "max_rel_grad_diff": grad_diff,
    }


def default_threads() -> int:
    """$OMP_NUM_THREADS when set to a positive integer, else 1."""
    env = os.environ.get("OMP_NUM_THREADS", "")
    return int(env) if env.isdigit() and int(env) > 0 else 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=8192, help="elements per batch B")
    parser.add_argument("--rounds", type=int, default=9, help="timed rounds (lrpd, lowrank)")
    parser.add_argument("--full-rounds", type=int, default=3, help="timed rounds (full MVN)")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch intra-op threads ($OMP_NUM_THREADS or 1)"
    )
    args = parser.parse_args()
    threads = args.threads or default_threads()
    torch.set_num_threads(threads)
    full_rounds = min(args.full_rounds, args.rounds)
    load_before = os.getloadavg()[0]
    cases = [run_case(args.batch, dim, rank, args.rounds, full_rounds) for dim, rank in CASES]
    out = {
        "cases": cases,
        "threads": threads,
        "dtype": "float32",
        "rounds": args.rounds,
        "full_rounds": full_rounds,
        "clock": "process CPU time, median of interleaved rounds",
        "load_avg": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
