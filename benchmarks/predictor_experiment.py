"""Experiment: the predictor fed with different maps, in the manner of Table II of the LRPD paper.

Trains every variant with every seed on the same training dataset, evaluates each on a
held-out dataset (generated with another seed), and prints a markdown table and one JSON
object with mean ± standard deviation over seeds of minADE6 / minFDE6 / MR (2 m), for the
ego and for all agents, plus the constant-velocity baseline on the same agents.

Variants (each trained on maps of its own kind, and evaluated on the held-out maps of the
same kind):

=============  ================================  ===============================
variant        predictor config                  maps
=============  ================================  ===============================
gt             models/predictor-det.toml         the ground-truth map
det            models/predictor-det.toml         export of a det mapper
iid-film       models/predictor-iid.toml         export of an iid-laplace mapper
iid-concat     models/predictor-iid-concat.toml  export of an iid-laplace mapper
lrpd           models/predictor-lrpd.toml        export of an lrpd mapper
=============  ================================  ===============================

Exports are looked up as ``<exports>/<head>-train`` and ``<exports>/<head>-heldout`` (made
with ``simbench export mapper RUN --data DIR --out ...``); variants whose exports are missing
are skipped and listed. ``--model KEY=VALUE`` overrides [model] keys of every config (e.g. a
smaller model for a CPU budget) and ``--epochs`` the training length. Runs go to
``<out>/runs/<variant>-s<seed>`` and are reused when finished; ``--jobs`` runs go in
parallel, one torch thread each. Every command run is printed to stderr.

    python benchmarks/predictor_experiment.py --train DIR --heldout DIR --exports DIR \\
        --out DIR [--seeds 0,1,2] [--epochs 12] [--jobs 2] [--model embed_dim=32 ...]
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from _experiment import cached_json, run, spread, write_config

from simbench.cli_args import parse_param

ROOT = Path(__file__).resolve().parent.parent
VARIANTS: dict[str, tuple[str, str | None]] = {
    "gt": ("predictor-det.toml", None),
    "det": ("predictor-det.toml", "det"),
    "iid-film": ("predictor-iid.toml", "iid-laplace"),
    "iid-concat": ("predictor-iid-concat.toml", "iid-laplace"),
    "lrpd": ("predictor-lrpd.toml", "lrpd"),
}
LABELS = {
    "gt": "GT map",
    "det": "det (means only)",
    "iid-film": "iid-laplace, FiLM",
    "iid-concat": "iid-laplace, concat",
    "lrpd": "LRPD, FiLM",
}
METRICS = ("minADE6", "minFDE6", "MR")


def one_run(job: dict[str, Any]) -> dict[str, Any]:
    out = Path(job["out"])

    def train_and_eval() -> dict[str, Any]:
        run(["simbench", "train", "predictor", "--config", job["config"], "--data", job["train"],
             "--maps", job["maps_train"], "--out", str(out), "--seed", str(job["seed"]),
             "--quiet"])  # fmt: skip
        text = run(["simbench", "eval", "predictor", str(out), "--data", job["heldout"],
                    "--maps", job["maps_heldout"], "--json"])  # fmt: skip
        return json.loads(text)

    return cached_json(out / "heldout_eval.json", train_and_eval)


def summarise(results: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """mean and std (ddof 1) over seeds per variant, metric and agent set."""
    table: dict[str, Any] = {}
    for variant, runs in results.items():
        row: dict[str, Any] = {"seeds": len(runs)}
        for key in METRICS:
            for who in ("ego", "all"):
                row[f"{key}/{who}"] = spread([r[key][who] for r in runs])
        table[variant] = row
    first = next(iter(results.values()))[0]
    cv = first["constant_velocity"]
    table["constant_velocity"] = {
        f"{key}/{who}": {"mean": cv[key][who], "std": 0.0, "values": [cv[key][who]]}
        for key in METRICS
        for who in ("ego", "all")
    }
    table["constant_velocity"]["seeds"] = 0
    return table


def markdown(table: dict[str, Any], count: dict[str, int]) -> str:
    head = "| map input | " + " | ".join(f"{k} {w}" for k in METRICS for w in ("ego", "all"))
    lines = [head + " |", "|---" * (1 + 2 * len(METRICS)) + "|"]
    cv_ade = table["constant_velocity"]["minADE6/all"]["mean"]
    for variant, row in table.items():
        label = LABELS.get(variant, "constant velocity (1 mode)")
        cells = []
        for k in METRICS:
            for w in ("ego", "all"):
                m = row[f"{k}/{w}"]
                cells.append(
                    f"{m['mean']:.3f} ± {m['std']:.3f}" if row["seeds"] else f"{m['mean']:.3f}"
                )
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(
        f"mean ± std over seeds; held-out agents scored: ego {count['ego']}, all {count['all']}; "
        f"constant-velocity minADE6 (all) {cv_ade:.3f} m."
    )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", required=True, help="training dataset directory")
    parser.add_argument("--heldout", required=True, help="held-out dataset (another seed)")
    parser.add_argument("--exports", required=True, help="directory of <head>-train|heldout")
    parser.add_argument("--out", required=True, help="experiment directory")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--epochs", type=int, help="override train.epochs")
    parser.add_argument("--jobs", type=int, default=2, help="parallel runs (one thread each)")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--model", action="append", default=[], help="[model] KEY=VALUE")
    args = parser.parse_args()

    out = Path(args.out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    overrides = dict(parse_param(p) for p in args.model)
    exports = Path(args.exports)
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs, skipped = [], []
    for variant in args.variants.split(","):
        config, head = VARIANTS[variant]
        maps = {"train": "gt", "heldout": "gt"}
        if head is not None:
            maps = {k: str(exports / f"{head}-{k}") for k in maps}
            if not all(Path(p, "manifest.json").is_file() for p in maps.values()):
                skipped.append(variant)
                continue
        cfg = out / "configs" / f"{variant}.toml"
        train = {} if args.epochs is None else {"epochs": args.epochs}
        write_config(ROOT / "models" / config, cfg, {"model": overrides, "train": train})
        for seed in seeds:
            jobs.append(
                {
                    "variant": variant,
                    "seed": seed,
                    "config": str(cfg),
                    "train": args.train,
                    "heldout": args.heldout,
                    "maps_train": maps["train"],
                    "maps_heldout": maps["heldout"],
                    "out": str(out / "runs" / f"{variant}-s{seed}"),
                }
            )
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(one_run, jobs))
    results: dict[str, list[dict[str, Any]]] = {}
    for job, res in zip(jobs, done):
        results.setdefault(job["variant"], []).append(res)
    table = summarise(results)
    count = next(iter(results.values()))[0]["count"]
    report = {
        "table": table,
        "count": count,
        "skipped_variants": skipped,
        "seeds": seeds,
        "model_overrides": overrides,
        "epochs": args.epochs,
        "train": str(Path(args.train).resolve()),
        "heldout": str(Path(args.heldout).resolve()),
    }
    (out / "results.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(markdown(table, count))
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
