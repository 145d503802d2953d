"""Dataset generation and reading throughput on a scenario preset.

Generates `--scenes` scenes of `--scenario` (real procedural roads and SUMO traffic for the
presets) into a temporary directory, then reads every keyframe in random order, collates
batches of 8 and runs the inspect pass. Prints JSON: {"scenes", "keyframes",
"generate_s_per_scene", "generate_keyframes_per_s", "bytes_per_keyframe",
"read_keyframes_per_s", "collate_ms_per_batch8", "inspect_keyframes_per_s", "exactness"}.

    python benchmarks/generate.py [--scenario correlated] [--scenes 4] [--workers 1]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from simbench.data import collate_keyframes, generate_dataset, open_dataset, with_overrides
from simbench.data.stats import inspect_dataset
from simbench.scenario import load_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="correlated")
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scenario = with_overrides(load_scenario(args.scenario), scenes=args.scenes, seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        start = time.perf_counter()
        generate_dataset(scenario, root, workers=args.workers, progress=False)
        gen_s = time.perf_counter() - start
        ds = open_dataset(root, verify=True)
        n = len(ds)
        size = sum(p.stat().st_size for p in root.glob("shard-*.npz"))

        order = np.random.default_rng(args.seed).permutation(n)
        start = time.perf_counter()
        keyframes = [ds[int(i)] for i in order]
        read_s = time.perf_counter() - start

        batches = [keyframes[i : i + 8] for i in range(0, n - 7, 8)]
        start = time.perf_counter()
        for batch in batches:
            collate_keyframes(batch)
        collate_s = time.perf_counter() - start

        start = time.perf_counter()
        report = inspect_dataset(ds)
        inspect_s = time.perf_counter() - start
    e = report["exactness"]
    print(
        json.dumps(
            {
                "scenario": scenario.name,
                "workers": args.workers,
                "scenes": args.scenes,
                "keyframes": n,
                "generate_s_per_scene": round(gen_s / args.scenes, 3),
                "generate_keyframes_per_s": round(n / gen_s, 1),
                "bytes_per_keyframe": round(size / n),
                "read_keyframes_per_s": round(n / read_s, 1),
                "collate_ms_per_batch8": round(1e3 * collate_s / max(len(batches), 1), 2),
                "inspect_keyframes_per_s": round(n / inspect_s, 1),
                "exactness": {k: e[k] for k in ("status", "elements", "ks_pvalue", "chi2_mean")},
            }
        )
    )


if __name__ == "__main__":
    main()
