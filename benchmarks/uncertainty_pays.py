"""Experiment: does reading the map's uncertainty pay, on data whose noise varies per scene?

Per-scene noise: unless ``--no-rescale`` (data already varied, e.g. the `varied` scenario),
both datasets are copied with the observation noise of scene s multiplied by an amplitude A_s,
log-uniform in ``--amplitudes LOW,HIGH`` (`simbench.data.rescale`: obs' = gt + A·(obs − gt),
Σ' = A²·Σ_true, exact). Then every variant is trained with every seed on the training copy
with its maps and evaluated on the held-out copy:

===============  ====================================  ===================================
variant          model                                 maps
===============  ====================================  ===================================
gate             segments + invariant + precision gate  observation, Σ_true
                 + map dropout 0.1
gate-tail        gate with the heavy-tailed form        observation, Σ_true
                 ("precision-tail")
gate-corr        gate, the tokens reading only the      observation, Σ_true
                 scale-free invariant features (the
                 scale of Σ enters through the gate)
gate-only        means + precision gate + dropout       observation, Σ_true
means            segments, means only, map dropout 0.1  observation (Σ not read)
                 (the same network with its
                 uncertainty inputs removed: a gate
                 at Σ = 0 is the identity)
film             segments + invariant (today, FiLM)     observation, Σ_true
film-drop        film + map dropout 0.1                 observation, Σ_true
samples          means + K = 4 draws of N(μ, Σ)         observation, Σ_true (principal factor)
gate-samples     samples + precision gate               observation, Σ_true
gate-diag        gate                                   observation, diag Σ_true
film-diag        film                                   observation, diag Σ_true
gate-corr-diag   gate-corr                              observation, diag Σ_true
none / gt        segments, means only                  no map / the GT map
===============  ====================================  ===================================

Reported (JSON on stdout, also ``<out>/results.json``): per variant and seed minADE6 of all
agents and of the agents whose map is in the noisiest quartile (`agent_map_noise`: RMS point
standard deviation within 30 m, quartile over the held-out agents); for every variant against
``means`` the paired difference on those agents (per seed: mean and a 95 % cluster-bootstrap
interval over scenes; over seeds: mean ± std and a t-interval when ≥ 2 seeds) and the relative
gain; for the variants that read Σ, `uncertainty_response` (Σ × 0.01 … 100) against the same
network fed no map / the GT map, and against the separately trained ``none`` / ``gt`` predictors
of the same seed when those variants run.

    python benchmarks/uncertainty_pays.py --train SRC --heldout SRC --out DIR \\
        [--seeds 0] [--epochs 6] [--variants gate,means,none,gt] [--amplitudes 0.5,3] \\
        [--model key=value ...] [--jobs 1]
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _experiment import cached_json, run, spread, write_config
from scipy import stats

from simbench.data.reader import open_dataset
from simbench.data.rescale import log_uniform_amplitudes, rescale_dataset
from simbench.models.predictor.run import load_predictor
from simbench.models.predictor.uncertainty_response import (
    agent_map_noise,
    forecast_agents,
    uncertainty_response,
)
from simbench.train.predictor import predictor_dataset

ROOT = Path(__file__).resolve().parent.parent
INV, MEANS = "predictor-segments-invariant.toml", "predictor-segments.toml"
GATE = {"map_gate": "precision", "map_dropout": 0.1}
DROP = {"map_dropout": 0.1}
VARIANTS: dict[str, tuple[str, str, dict[str, Any]]] = {
    "gate": (INV, "observation", GATE),
    "gate-tail": (INV, "observation", {**GATE, "map_gate": "precision-tail"}),
    "gate-corr": (INV, "observation", {**GATE, "map_uncertainty": "correlations"}),
    "gate-only": (MEANS, "observation", GATE),
    "means": (MEANS, "observation", DROP),
    "film": (INV, "observation", {}),
    "film-drop": (INV, "observation", DROP),
    "samples": (MEANS, "observation", {**DROP, "map_samples": 4}),
    "gate-samples": (MEANS, "observation", {**GATE, "map_samples": 4}),
    "gate-diag": (INV, "observation-diag", GATE),
    "film-diag": (INV, "observation-diag", {}),
    "gate-corr-diag": (INV, "observation-diag", {**GATE, "map_uncertainty": "correlations"}),
    "none": (MEANS, "none", {}),
    "gt": (MEANS, "gt", {}),
}
READS_SIGMA = tuple(v for v in VARIANTS if v not in ("means", "none", "gt"))
BASELINE = "means"
BOOTSTRAP = 2000


def _value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def varied_data(args: argparse.Namespace, out: Path) -> tuple[str, str]:
    """The training and held-out datasets with per-scene noise (made once, then reused)."""
    if args.no_rescale:
        return args.train, args.heldout
    low, high = (float(x) for x in args.amplitudes.split(","))
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(args.amp_seed).spawn(2)]
    made = []
    for name, src, rng in (("train", args.train, rngs[0]), ("heldout", args.heldout, rngs[1])):
        dst = out / "data" / name
        amps = log_uniform_amplitudes(open_dataset(src).num_scenes, low, high, rng)
        if not (dst / "manifest.json").is_file():
            rescale_dataset(src, dst, amps)
        made.append(str(dst))
    return made[0], made[1]


def train_run(job: dict[str, Any]) -> float:
    """Train one (variant, seed) with the CLI (skipped when finished); wall seconds."""
    out = Path(job["out"])
    if (out / "model.safetensors").is_file():
        return 0.0
    start = time.perf_counter()
    run(["simbench", "train", "predictor", "--config", job["config"], "--data", job["train"],
         "--maps", job["maps"], "--out", str(out), "--seed", str(job["seed"]),
         "--quiet"])  # fmt: skip
    return time.perf_counter() - start


def cluster_interval(diff: np.ndarray, scene: np.ndarray, rng: np.random.Generator) -> list[float]:
    """95 % percentile interval of mean(diff) under a bootstrap that resamples whole scenes
    (agents of one scene are not independent)."""
    groups = [diff[scene == s] for s in np.unique(scene)]
    sums = np.array([g.sum() for g in groups])
    sizes = np.array([len(g) for g in groups])
    pick = rng.integers(0, len(groups), (BOOTSTRAP, len(groups)))
    means = sums[pick].sum(1) / np.maximum(sizes[pick].sum(1), 1)
    return [float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))]


def _model(run: Path) -> tuple[Any, Any]:
    model, cfg, _ = load_predictor(run)
    return model, cfg.model


def evaluate(job: dict[str, Any], heldout: str, refs: dict[str, Any] | None) -> dict[str, Any]:
    """Held-out per-agent minADE6 (and for variants reading Σ, the uncertainty response)."""
    model, cfg, _ = load_predictor(job["out"])
    ds = predictor_dataset(cfg, heldout, job["maps"])
    fc = forecast_agents(model, cfg.model, ds.items)
    res: dict[str, Any] = {"min_ade": fc.min_ade().tolist()}
    if job["variant"] in READS_SIGMA:
        gt = predictor_dataset(cfg, heldout, "gt")
        res["response_self"] = uncertainty_response(model, cfg.model, ds.items, gt.items)
        if refs is not None:
            res["response_separate"] = uncertainty_response(
                model, cfg.model, ds.items, gt.items, no_map=refs["none"], gt_map=refs["gt"]
            )
    return res


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", required=True, help="training dataset (covering patch)")
    parser.add_argument("--heldout", required=True, help="held-out dataset (another seed)")
    parser.add_argument("--out", required=True, help="experiment directory")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--epochs", type=int, default=6, help="train.epochs")
    parser.add_argument("--variants", default="gate,means,none,gt")
    parser.add_argument("--amplitudes", default="0.5,3", help="LOW,HIGH of the per-scene law")
    parser.add_argument("--amp-seed", type=int, default=0, help="seed of the amplitudes")
    parser.add_argument("--no-rescale", action="store_true", help="data already vary per scene")
    parser.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                        help="[model] override for every variant (repeatable)")  # fmt: skip
    parser.add_argument("--jobs", type=int, default=1, help="parallel trainings (1 thread each)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()

    out = Path(args.out)
    (out / "configs").mkdir(parents=True, exist_ok=True)
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    model_over = dict(kv.split("=", 1) for kv in args.model)
    train, heldout = varied_data(args, out)
    jobs = []
    for v in variants:
        base, maps, over = VARIANTS[v]
        config = out / "configs" / f"{v}.toml"
        model = {**over, **{k: _value(x) for k, x in model_over.items()}}
        over_all = {"model": model, "train": {"epochs": args.epochs}}
        write_config(ROOT / "models" / base, config, over_all)
        for seed in seeds:
            jobs.append({"variant": v, "seed": seed, "config": str(config), "maps": maps,
                         "train": train, "out": str(out / "runs" / f"{v}-s{seed}")})  # fmt: skip
    with ThreadPoolExecutor(args.jobs) as pool:
        train_s = list(pool.map(train_run, jobs))

    # the agents whose map is noisiest: the observation's Σ on the held-out copy
    model0, cfg, _ = load_predictor(jobs[0]["out"])
    obs = predictor_dataset(cfg, heldout, "observation")
    fc0 = forecast_agents(model0, cfg.model, obs.items)  # (which agents are forecast)
    noise = agent_map_noise(obs.items, fc0)
    scene = np.array([obs.items[k][0].frame_id.split("-")[0] for k in fc0.keyframe])
    scored = fc0.future_valid.all(-1)
    cut = float(np.quantile(noise[scored], 0.75))
    noisy = scored & (noise >= cut)

    results: dict[str, dict[int, dict[str, Any]]] = {v: {} for v in variants}
    for seed in seeds:
        refs = None
        if "none" in variants and "gt" in variants:
            refs = {r: _model(out / "runs" / f"{r}-s{seed}") for r in ("none", "gt")}
        for job in (j for j in jobs if j["seed"] == seed):
            path = Path(f"{job['out']}-heldout.json")
            results[job["variant"]][seed] = cached_json(
                path, lambda job=job, refs=refs: evaluate(job, heldout, refs)
            )

    rng = np.random.default_rng(0)
    table: dict[str, Any] = {}
    for v in variants:
        ade = {s: np.asarray(results[v][s]["min_ade"], float) for s in seeds}
        row: dict[str, Any] = {
            "minADE6_all": spread([float(np.nanmean(a[scored])) for a in ade.values()]),
            "minADE6_noisiest_quartile": spread([float(a[noisy].mean()) for a in ade.values()]),
        }
        if v != BASELINE and BASELINE in variants:
            per_seed = []
            for s in seeds:
                diff = ade[s][noisy] - np.asarray(results[BASELINE][s]["min_ade"], float)[noisy]
                base = float(np.mean(np.asarray(results[BASELINE][s]["min_ade"])[noisy]))
                per_seed.append({
                    "seed": s,
                    "mean_diff": float(diff.mean()),
                    "cluster_bootstrap_95": cluster_interval(diff, scene[noisy], rng),
                    "gain_percent": float(-100.0 * diff.mean() / base),
                })  # fmt: skip
            diffs = [p["mean_diff"] for p in per_seed]
            paired = {"per_seed": per_seed, "mean_diff": spread(diffs)}
            if len(diffs) > 1:
                n, mid = len(diffs), float(np.mean(diffs))
                half = float(stats.t.ppf(0.975, n - 1) * np.std(diffs, ddof=1) / np.sqrt(n))
                paired["t_interval_95"] = [mid - half, mid + half]
            row[f"vs_{BASELINE}_noisiest_quartile"] = paired
        for key in ("response_self", "response_separate"):
            if key in results[v][seeds[0]]:
                row[key] = {s: results[v][s][key] for s in seeds}
        table[v] = row
    report = {
        "table": table,
        "noisiest_quartile": {
            "agents": int(noisy.sum()),
            "scored_agents": int(scored.sum()),
            "noise_cut_m": cut,
            "noise_median_m": float(np.median(noise[scored])),
        },
        "seeds": seeds,
        "epochs": args.epochs,
        "variants": variants,
        "amplitudes": None if args.no_rescale else args.amplitudes,
        "train": str(Path(train).resolve()),
        "heldout": str(Path(heldout).resolve()),
        "train_seconds": {
            f"{j['variant']}-s{j['seed']}": round(t, 1) for j, t in zip(jobs, train_s)
        },
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    (out / "results.json").write_text(json.dumps(report, indent=2, sort_keys=True))
    print(json.dumps(report, sort_keys=True))


if __name__ == "__main__":
    main()
