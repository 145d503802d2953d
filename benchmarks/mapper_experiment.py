"""Experiment: the mapper's uncertainty heads under correlated and iid noise (Table I style).

For each noise preset, generates a training dataset and a validation dataset from another
root seed (reused when present), trains every head on the same data with the same seed,
evaluates each on the validation keyframes and prints a markdown table and one JSON object
with mAP (MapTR protocol), the GT's NLL, the covariance-only NLL at the observation's mean,
the family floors, coverage of the 90 % region, KS and the energy score, with the
observation's reference rows (the sensor as a mapper) from `simbench eval mapper`.

Configs are ``models/mapper-<head>.toml`` with ``--train KEY=VALUE`` overrides of [train]
(e.g. a smaller warm-up), written to ``<out>/configs``. Runs go to
``<out>/runs/<preset>-<head>`` and are reused when their evaluation exists; ``--jobs`` runs
go in parallel, one torch thread each. Every command run is printed to stderr.

    python benchmarks/mapper_experiment.py --out DIR [--presets correlated,iid]
        [--heads det,iid-laplace,blockdiag,lrpd] [--train-scenes 42] [--val-scenes 8]
        [--epochs 8] [--train KEY=VALUE ...] [--jobs 2]
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from _experiment import dataset, train_and_eval_mapper, write_config

from simbench.cli_args import parse_param

ROOT = Path(__file__).resolve().parent.parent
METRICS = ("mAP", "nll", "cov_only_nll", "coverage90", "ks", "energy_score")


def one_run(job: dict[str, Any]) -> dict[str, Any]:
    return train_and_eval_mapper(job)


def row(result: dict[str, Any]) -> dict[str, Any]:
    cov = result.get("coverage") or {}
    return {
        "mAP": result["mAP"],
        "nll": result.get("nll"),
        "cov_only_nll": result.get("cov_only_nll"),
        "floors": result.get("floors"),
        "ks": result.get("ks"),
        "coverage90": cov.get("90"),
        "coverage": cov or None,
        "energy_score": result.get("energy_score"),
    }


def markdown(table: dict[str, dict[str, dict[str, Any]]]) -> str:
    lines = []
    for preset, heads in table.items():
        lines += [f"### noise preset `{preset}`", "", "| head | " + " | ".join(METRICS) + " |"]
        lines.append("|---" * (1 + len(METRICS)) + "|")
        for head, r in heads.items():
            cells = ["—" if r[k] is None else f"{r[k]:.4g}" for k in METRICS]
            lines.append(f"| {head} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="experiment directory")
    parser.add_argument("--presets", default="correlated,iid")
    parser.add_argument("--heads", default="det,iid-laplace,blockdiag,lrpd")
    parser.add_argument("--train-scenes", type=int, default=42)
    parser.add_argument("--val-scenes", type=int, default=8)
    parser.add_argument("--train-seed", type=int, default=101)
    parser.add_argument("--val-seed", type=int, default=202)
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--train", action="append", default=[], help="[train] KEY=VALUE")
    parser.add_argument("--jobs", type=int, default=2, help="parallel runs (one thread each)")
    args = parser.parse_args()

    out = Path(args.out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    train_overrides = {"epochs": args.epochs, **dict(parse_param(p) for p in args.train)}
    heads = args.heads.split(",")
    for head in heads:
        write_config(
            ROOT / "models" / f"mapper-{head}.toml",
            out / "configs" / f"{head}.toml",
            {"train": train_overrides},
        )
    jobs, data = [], {}
    for preset in args.presets.split(","):
        train = dataset(preset, out / "data" / f"{preset}-train", args.train_scenes,
                        args.train_seed, args.jobs)  # fmt: skip
        val = dataset(preset, out / "data" / f"{preset}-val", args.val_scenes, args.val_seed,
                      args.jobs)  # fmt: skip
        data[preset] = {"train": train, "val": val}
        for head in heads:
            jobs.append({"preset": preset, "head": head, "seed": args.seed, "train": train,
                         "val": val, "config": str(out / "configs" / f"{head}.toml"),
                         "out": str(out / "runs" / f"{preset}-{head}")})  # fmt: skip
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(one_run, jobs))
    table: dict[str, dict[str, dict[str, Any]]] = {}
    for job, res in zip(jobs, done):
        table.setdefault(job["preset"], {})[job["head"]] = row(res)
    report = {"table": table, "data": data, "seed": args.seed, "train_overrides": train_overrides}
    (out / "results.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(markdown(table))
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
