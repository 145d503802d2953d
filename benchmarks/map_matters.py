"""Experiment: does the map matter to the predictor? Table II's reference rows with oracle maps.

Trains the lane-segment predictor (`models/predictor-segments*.toml`) with every seed on one
dataset and evaluates it on a held-out one (another root seed), for the maps

=============  ======================================  ==========================================
variant        config                                  maps (training and held-out)
=============  ======================================  ==========================================
none           predictor-segments.toml                 no map: what history alone predicts
gt             predictor-segments.toml                 the ground-truth map
obs            predictor-segments-invariant.toml       the corruptor's observation with Σ_true
obs-diag       predictor-segments-invariant.toml       the same means with diag(Σ_true)
obs-mean       predictor-segments.toml                 the same means, no uncertainty
=============  ======================================  ==========================================

and tests whether the GT-map predictor reads the map: the same held-out keyframes with the
GT map moved left by a lane width (`--shift`, 3.5 m) and with another scene's GT map.
Prints a markdown table and one JSON object: mean ± std over seeds of minADE6 / minFDE6 /
minADE1 / MR / forecast NLL for the ego, all agents and the map-dependent subset `turning`
(heading change > 20° over the 3 s), and the gain of the GT map over no map.

Runs go to ``<out>/runs/<variant>-s<seed>`` (reused when finished), seed-major so that an
interrupted run has whole seeds; one torch thread each, ``--jobs`` at once.

    python benchmarks/map_matters.py --train DIR --heldout DIR --out DIR \\
        [--seeds 0,1,2] [--epochs 10] [--variants none,gt,obs,obs-diag] [--jobs 1]
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from _experiment import cached_json, run, spread, write_config

ROOT = Path(__file__).resolve().parent.parent
VARIANTS: dict[str, tuple[str, str]] = {
    "none": ("predictor-segments.toml", "none"),
    "gt": ("predictor-segments.toml", "gt"),
    "obs": ("predictor-segments-invariant.toml", "observation"),
    "obs-diag": ("predictor-segments-invariant.toml", "observation-diag"),
    "obs-mean": ("predictor-segments.toml", "observation"),
}
LABELS = {
    "none": "no map",
    "gt": "GT map",
    "obs": "observation, Σ_true",
    "obs-diag": "observation, diag Σ_true",
    "obs-mean": "observation, means only",
    "gt-shift": "GT map shifted by a lane width (eval only)",
    "gt-wrong": "another scene's GT map (eval only)",
}
METRICS = ("minADE6", "minFDE6", "minADE1", "MR", "NLL")
SETS = ("ego", "all", "turning")


def one_run(job: dict[str, Any]) -> dict[str, Any]:
    out = Path(job["out"])
    out.parent.mkdir(parents=True, exist_ok=True)

    def evaluate(*extra: str) -> dict[str, Any]:
        text = run(["simbench", "eval", "predictor", str(out), "--data", job["heldout"],
                    "--maps", job["maps"], "--json", *extra])  # fmt: skip
        return json.loads(text)

    def train_and_eval() -> dict[str, Any]:
        run(["simbench", "train", "predictor", "--config", job["config"], "--data", job["train"],
             "--maps", job["maps"], "--out", str(out), "--seed", str(job["seed"]),
             "--quiet"])  # fmt: skip
        return evaluate()

    res = {"heldout": cached_json(Path(f"{out}-heldout.json"), train_and_eval)}
    if job["variant"] == "gt":
        res["shift"] = cached_json(
            Path(f"{out}-shift.json"), lambda: evaluate("--map-shift", str(job["shift"]))
        )
        res["wrong"] = cached_json(Path(f"{out}-wrong.json"), lambda: evaluate("--wrong-map"))
    return res


def summarise(results: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """mean and std (ddof 1) over seeds per variant, metric and agent set."""
    table: dict[str, Any] = {}
    for variant, runs in results.items():
        table[variant] = {"seeds": len(runs)}
        for key in METRICS:
            for who in SETS:
                table[variant][f"{key}/{who}"] = spread([r[key][who] for r in runs])
    cv = next(iter(results.values()))[0]["constant_velocity"]
    table["constant_velocity"] = {"seeds": 0}
    for key in ("minADE6", "minFDE6", "MR"):
        for who in SETS:
            table["constant_velocity"][f"{key}/{who}"] = spread([cv[key][who]])
    return table


def gains(table: dict[str, Any]) -> dict[str, float]:
    """Relative improvement of the GT map over no map, (none − gt) / none, on the means."""
    out = {}
    if "gt" in table and "none" in table:
        for key in ("minADE6", "minFDE6", "minADE1"):
            for who in SETS:
                none, gt = (
                    table["none"][f"{key}/{who}"]["mean"],
                    table["gt"][f"{key}/{who}"]["mean"],
                )
                out[f"{key}/{who}"] = (none - gt) / none
    return out


def markdown(table: dict[str, Any], count: dict[str, int], who: str) -> str:
    keys = [k for k in METRICS]
    lines = [f"| map ({who}) | " + " | ".join(keys) + " |", "|---" * (1 + len(keys)) + "|"]
    for variant, row in table.items():
        cells = []
        for k in keys:
            m = row.get(f"{k}/{who}")
            if m is None:
                cells.append("–")
            elif row["seeds"] > 1:
                cells.append(f"{m['mean']:.3f} ± {m['std']:.3f}")
            else:
                cells.append(f"{m['mean']:.3f}")
        label = LABELS.get(variant, "constant velocity (1 mode)")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append(f"\nagents scored ({who}): {count[who]}; mean ± std over seeds.")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", required=True, help="training dataset directory")
    parser.add_argument("--heldout", required=True, help="held-out dataset (another seed)")
    parser.add_argument("--out", required=True, help="experiment directory")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--epochs", type=int, default=10, help="train.epochs")
    parser.add_argument("--variants", default="none,gt,obs,obs-diag")
    parser.add_argument("--shift", type=float, default=3.5, help="metres, the map-shift test")
    parser.add_argument("--jobs", type=int, default=1, help="parallel runs (one thread each)")
    args = parser.parse_args()

    out = Path(args.out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = args.variants.split(",")
    for name in {VARIANTS[v][0] for v in variants}:
        write_config(
            ROOT / "models" / name, out / "configs" / name, {"train": {"epochs": args.epochs}}
        )
    jobs = [
        {
            "variant": v,
            "seed": seed,
            "config": str(out / "configs" / VARIANTS[v][0]),
            "maps": VARIANTS[v][1],
            "train": args.train,
            "heldout": args.heldout,
            "shift": args.shift,
            "out": str(out / "runs" / f"{v}-s{seed}"),
        }
        for seed in seeds
        for v in variants
    ]
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(one_run, jobs))
    results: dict[str, list[dict[str, Any]]] = {}
    for job, res in zip(jobs, done):
        results.setdefault(job["variant"], []).append(res["heldout"])
        if job["variant"] == "gt":
            results.setdefault("gt-shift", []).append(res["shift"])
            results.setdefault("gt-wrong", []).append(res["wrong"])
    table = summarise(results)
    count = done[0]["heldout"]["count"]
    report = {
        "table": table,
        "gain_gt_over_no_map": gains(table),
        "count": count,
        "seeds": seeds,
        "epochs": args.epochs,
        "train": str(Path(args.train).resolve()),
        "heldout": str(Path(args.heldout).resolve()),
    }
    (out / "results.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    for who in SETS:
        print(markdown(table, count, who) + "\n")
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
