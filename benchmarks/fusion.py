"""Benchmark: one map-fusion frame, 100 elements, 2N = 40, R = 6, on one core.

A frame's update: every tracked posterior (block-diagonal plus rank-6 low rank, what a carried
LRPD estimate is) is carried by the ego's motion (`simbench.fusion.carry`) and fused with the
frame's LRPD estimate (`fuse`, the Woodbury/latent form, O(N·R'²) per element, posterior rank
R' = 12, never a 2N × 2N matrix). Contenders take turns, `--calls` consecutive calls each per
round (the per-call mean of those, so each is timed with its own data in cache, as in a loop
over frames); medians over rounds of process CPU time (robust to other jobs on the machine;
BLAS limited to one thread):

- ``lrpd_update``: `fuse` of the carried posterior and the LRPD estimate (block-low-rank path);
- ``lrpd_update_capped``: the same with ``max_rank=6`` (an approximation that keeps the rank
  constant from frame to frame: per-point marginals exact, cross-point terms of the dropped
  directions lost);
- ``dense_update``: the same product with both laws dense (covariance-form Kalman update, one
  batched LU solve), the same inputs converted beforehand;
- ``carry``: the rigid carry of the 100 posteriors;
- ``reparam_update``: the dense path a clipped element takes (the carried posterior entered as
  an interpolated linear observation of the new points, `observe_linear`).

``ms_per_frame`` = carry + lrpd_update; ``lrpd_speedup_over_dense`` = dense_update /
lrpd_update; ``max_abs_diff`` compares the two posteriors' means and covariances. Prints one
JSON object. Usage: ``python benchmarks/fusion.py [--rounds 31] [--calls 5] [--elements 100]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy: one core, as the target says

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from simbench.fusion import BlockLowRank, carry, covariance, fuse, lrpd_law, to_dense  # noqa: E402
from simbench.fusion.carry import as_observation  # noqa: E402
from simbench.fusion.product import observe_linear  # noqa: E402


def inputs(elements: int, n: int, rank: int, rng: np.random.Generator):
    """A carried posterior (block + rank R) and an LRPD estimate of `elements` polylines."""
    xs = np.linspace(-30.0, 30.0, n)
    lines = np.stack([np.stack([xs, np.full(n, y)], 1) for y in np.linspace(-15, 15, elements)])
    a = rng.normal(size=(elements, n, 2, 2)) * 0.05
    post = BlockLowRank(
        lines.reshape(elements, -1) + rng.normal(0, 0.1, (elements, 2 * n)),
        a @ np.swapaxes(a, -1, -2) + 0.01 * np.eye(2),
        rng.normal(size=(elements, 2 * n, rank)) * 0.1,
    )
    obs = lrpd_law(
        lines + rng.normal(0, 0.2, lines.shape),
        rng.uniform(0.001, 0.01, (elements, 2 * n)),
        rng.normal(size=(elements, 2 * n, rank)) * 0.1,
    )
    return post, obs


def cpu_ms(fn, calls: int) -> float:
    """Mean process CPU time of `calls` consecutive calls, ms."""
    t0 = time.process_time()
    for _ in range(calls):
        fn()
    return 1e3 * (time.process_time() - t0) / calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=31)
    parser.add_argument("--calls", type=int, default=5)
    parser.add_argument("--elements", type=int, default=100)
    parser.add_argument("--points", type=int, default=20)
    parser.add_argument("--rank", type=int, default=6)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    post, obs = inputs(args.elements, args.points, args.rank, rng)
    seen, pose = np.zeros(3), np.array([6.0, 0.2, 0.02])  # 6 m and 1.1 degrees per keyframe
    carried = carry(post, seen, pose)
    dense_post, dense_obs = to_dense(carried), to_dense(obs)
    n = args.points
    t = np.clip(np.arange(n) - 6.0 / (60.0 / (n - 1)), 0, n - 1)[None].repeat(args.elements, 0)
    valid = (t > 0) & (t < n - 1)
    h, y, noise = as_observation(carried, t, valid, n)
    contenders = {
        "carry": lambda: carry(post, seen, pose),
        "lrpd_update": lambda: fuse(carried, obs),
        "lrpd_update_capped": lambda: fuse(carried, obs, max_rank=args.rank),
        "dense_update": lambda: fuse(dense_post, dense_obs),
        "reparam_update": lambda: observe_linear(obs, h, y, noise),
    }
    for fn in contenders.values():  # warm-up
        fn()
    load = [os.getloadavg()[0]]
    times: dict[str, list[float]] = {k: [] for k in contenders}
    for _ in range(args.rounds):
        for name, fn in contenders.items():
            times[name].append(cpu_ms(fn, args.calls))
    load.append(os.getloadavg()[0])
    med = {k: statistics.median(v) for k, v in times.items()}
    a, b = fuse(carried, obs), fuse(dense_post, dense_obs)
    diff = max(np.abs(a.mean - b.mean).max(), np.abs(covariance(a) - b.cov).max())
    print(
        json.dumps(
            {
                "ms_per_frame": round(med["carry"] + med["lrpd_update"], 4),
                "lrpd_speedup_over_dense": round(med["dense_update"] / med["lrpd_update"], 2),
                "ms": {k: round(v, 4) for k, v in med.items()},
                "posterior_rank": a.rank,
                "max_abs_diff": float(f"{diff:.3g}"),
                "elements": args.elements,
                "dim": 2 * n,
                "rank": args.rank,
                "rounds": args.rounds,
                "calls_per_round": args.calls,
                "clock": "process CPU time, median per contender, 1 BLAS thread",
                "load_avg": load,
            }
        )
    )


if __name__ == "__main__":
    main()
