"""Experiment: the LRPD recipe ablation, over training seeds, against its references.

On one noise preset, trains the LRPD mapper with each loss recipe (and det / iid-laplace with
the default recipe as references) for every seed on the same data, evaluates each on held-out
scenes and prints mean ± std over seeds of mAP, the GT's NLL, the covariance-only NLL at the
observation's mean, coverage, the KS statistic of the Mahalanobis² against χ²(2N), the energy
score and the ratio of mean error to sensor noise; then the observation's reference rows (the
sensor as a mapper: mAP and its densities N(obs, Σ_true), N(obs, diag Σ_true), the rank-R fit).

Variants (overrides of ``models/mapper-<head>.toml``, every one with the experiment's
``--model`` / ``--train`` overrides):

- ``det``, ``iid-laplace``, ``lrpd``: the shipped recipe (faithful NLL, separate clip);
- ``lrpd plain``: the NLL into everything, one shared clip;
- ``lrpd detach-mean``: the NLL into head and trunk, not the mean;
- ``lrpd beta-nll``: plain with β-NLL (β = 0.5);
- ``lrpd nll_weight 0.1``: plain with the NLL weighted 0.1;
- ``lrpd separate-clip``: plain but with the uncertainty head clipped on its own.

    python benchmarks/mapper_ablation.py --out DIR [--preset correlated] [--seeds 0,1,2]
        [--train-scenes 16] [--val-scenes 4] [--epochs 1] [--model KEY=VALUE ...]
        [--train KEY=VALUE ...] [--variants NAME,...] [--jobs 2]

Runs go to ``<out>/runs/<variant>-s<seed>`` and are reused when their evaluation exists.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from _experiment import cached_json, dataset, spread, train_and_eval_mapper, write_config

from simbench.cli_args import parse_param

ROOT = Path(__file__).resolve().parent.parent
PLAIN = {"loss": {"nll_gradient": "full"}, "train": {"grad_clip_uncertainty": 0.0}}
VARIANTS: dict[str, tuple[str, dict[str, dict[str, Any]]]] = {
    "det": ("det", {}),
    "iid-laplace": ("iid-laplace", {}),
    "lrpd": ("lrpd", {}),
    "lrpd plain": ("lrpd", PLAIN),
    "lrpd detach-mean": (
        "lrpd",
        {"loss": {"nll_gradient": "detach_mean"}, "train": {"grad_clip_uncertainty": 0.0}},
    ),
    "lrpd beta-nll": ("lrpd", {**PLAIN, "loss": {"nll_gradient": "full", "beta_nll": 0.5}}),
    "lrpd nll_weight 0.1": ("lrpd", {**PLAIN, "loss": {"nll_gradient": "full", "nll_weight": 0.1}}),
    "lrpd separate-clip": ("lrpd", {"loss": {"nll_gradient": "full"}}),
}
COLUMNS = ("mAP", "nll", "cov_only_nll", "coverage90", "ks", "energy_score", "mean_error_to_noise")


def one_run(job: dict[str, Any]) -> dict[str, Any]:
    return train_and_eval_mapper(job, "--no-reference")


def values(result: dict[str, Any]) -> dict[str, float | None]:
    cov = result.get("coverage") or {}
    return {**{k: result.get(k) for k in COLUMNS if k != "coverage90"}, "coverage90": cov.get("90")}


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    rows = [values(r) for r in results]
    return {k: None if rows[0][k] is None else spread([r[k] for r in rows]) for k in COLUMNS}


def markdown(table: dict[str, dict[str, Any]], seeds: int) -> str:
    head = f"| variant ({seeds} seeds, mean ± std) | " + " | ".join(COLUMNS) + " |"
    lines = [head, "|---" * (1 + len(COLUMNS)) + "|"]
    for name, row in table.items():
        cells = [
            "—" if row[k] is None else f"{row[k]['mean']:.4g} ± {row[k]['std']:.2g}"
            for k in COLUMNS
        ]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="experiment directory")
    parser.add_argument("--preset", default="correlated")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--train-scenes", type=int, default=16)
    parser.add_argument("--val-scenes", type=int, default=4)
    parser.add_argument("--train-seed", type=int, default=101)
    parser.add_argument("--val-seed", type=int, default=202)
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--model", action="append", default=[], help="[model] KEY=VALUE")
    parser.add_argument("--train", action="append", default=[], help="[train] KEY=VALUE")
    parser.add_argument("--jobs", type=int, default=2, help="parallel runs (one thread each)")
    args = parser.parse_args()

    out = Path(args.out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    model = dict(parse_param(p) for p in args.model)
    train_overrides = {"epochs": args.epochs, **dict(parse_param(p) for p in args.train)}
    names = args.variants.split(",")
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; choose from {list(VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",")]
    train = dataset(args.preset, out / "data" / f"{args.preset}-train", args.train_scenes,
                    args.train_seed, args.jobs)  # fmt: skip
    val = dataset(args.preset, out / "data" / f"{args.preset}-val", args.val_scenes,
                  args.val_seed, args.jobs)  # fmt: skip
    configs = {}
    for name in names:
        head, overrides = VARIANTS[name]
        merged = {"model": dict(model), "train": dict(train_overrides), "loss": {}}
        for table, vals in overrides.items():
            merged[table].update(vals)
        configs[name] = out / "configs" / f"{name.replace(' ', '_')}.toml"
        write_config(ROOT / "models" / f"mapper-{head}.toml", configs[name], merged)
    # Seed-major order: an interrupted experiment has every variant for its first seeds.
    jobs = []
    for seed in seeds:
        for name in names:
            run_dir = out / "runs" / f"{name.replace(' ', '_')}-s{seed}"
            jobs.append({"variant": name, "seed": seed, "train": train, "val": val,
                         "config": str(configs[name]), "out": str(run_dir)})  # fmt: skip
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(one_run, jobs))
    by_variant: dict[str, list[dict[str, Any]]] = {}
    for job, res in zip(jobs, done):
        by_variant.setdefault(job["variant"], []).append(res)
    table = {name: summarise(res) for name, res in by_variant.items()}
    reference = cached_json(out / "observation.json", lambda: observation_rows(val))
    report = {
        "table": table,
        "observation": reference,
        "seeds": seeds,
        "data": {"train": train, "val": val},
        "model": model,
        "train": train_overrides,
    }
    (out / "results.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(markdown(table, len(seeds)))
    print(json.dumps(report, sort_keys=True))


def observation_rows(val: str) -> dict[str, Any]:
    from simbench.data.reader import open_dataset
    from simbench.models.mapper.observation_reference import evaluate_observation

    return evaluate_observation(open_dataset(val))


if __name__ == "__main__":
    main()
