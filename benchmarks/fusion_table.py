"""Table V — what fusion buys — on generated datasets (`simbench.fusion.table.fusion_table`).

Each dataset directory is one corruptor length scale ℓ (make them with `python -m simbench
generate --scenario FILE --scenes S --out DIR`, FILE a copy of a preset with
`[noise.along_line] length_scale` changed). Prints a markdown table of far-point RMSE, NLL,
Mahalanobis² per coordinate and coverage with their 95 % bootstrap intervals, the
Σ_true-vs-diag gains, and writes the whole JSON to `--json`.

Usage: ``python benchmarks/fusion_table.py DIR [DIR ...] [--frames 1 3 10] [--bootstrap 1000]
[--seed 0] [--max-keyframes K] [--json table.json]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # the table's solves are small: threaded BLAS only adds waits

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from simbench.config import from_dict  # noqa: E402
from simbench.data.reader import open_dataset  # noqa: E402
from simbench.fusion.table import TableConfig, fusion_table  # noqa: E402
from simbench.perception.config import NoiseConfig  # noqa: E402


def cell(score: dict) -> str:
    lo, hi = score["ci95"]
    return f"{score['value']:.3f} [{lo:.3f}, {hi:.3f}]"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dirs", nargs="+")
    parser.add_argument("--frames", type=int, nargs="+", default=[1, 3, 10])
    parser.add_argument("--bootstrap", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-keyframes", type=int, default=None)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    sets = []
    for d in args.dirs:
        ds = open_dataset(d)
        sets.append((from_dict(NoiseConfig, ds.config["noise"], "noise"), list(ds)))
    cfg = TableConfig(
        frames=tuple(args.frames), bootstrap=args.bootstrap, max_keyframes=args.max_keyframes
    )
    t0 = time.process_time()
    out = fusion_table(sets, np.random.default_rng(args.seed), cfg)
    out["cpu_s"] = round(time.process_time() - t0, 1)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    print("| ℓ m | law | F | variant | n | far RMSE m | all RMSE m | NLL/dim | Maha²/dim | cov95 |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in out["rows"]:
        print(
            f"| {r['length_scale']:g} | {r['law']} | {r['frames']} | {r['variant']} | "
            f"{r['n_elements']} | {cell(r['far_rmse'])} | {r['all_rmse']['value']:.3f} | "
            f"{r['nll_per_dim']['value']:.3f} | {r['maha_per_dim']['value']:.3f} | "
            f"{r['coverage95']['value']:.3f} |"
        )
    print("\n| ℓ m | F | variant | Σ_true vs diag (far RMSE gain) | Σ_true vs observation alone |")
    print("|---|---|---|---|---|")
    for g in out["gains"]:
        base = g.get("sigma_true_vs_observation")
        print(
            f"| {g['length_scale']:g} | {g['frames']} | {g['variant']} | "
            f"{cell(g['sigma_true_vs_diag'])} | {cell(base) if base else '—'} |"
        )
    print(json.dumps({"datasets": out["datasets"], "cpu_s": out["cpu_s"]}), file=sys.stderr)


if __name__ == "__main__":
    main()
