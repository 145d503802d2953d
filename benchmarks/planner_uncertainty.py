"""Mechanism: does the built-in planner read the *structure* of map uncertainty, and how?

Drives episodes on the corruptor's observation with its exact Σ_true (``observation-lrpd``);
at every step, for the planner's own candidate set, the lane-departure risk
(`simbench.planning.risk.departure_risk`) is evaluated three times on the *same* means and
the same random draws (one seed per step): with Σ_true (low rank + diagonal), with diag Σ_true
(the per-coordinate variances kept, the correlation dropped: what the iid variant sees) and
with no uncertainty. Reported per cell (ℓ, amplitude):

- the mean departure risk of every candidate and of the one the planner chose, per variant;
- how often the lowest-risk candidate differs between Σ_true and diag Σ_true;
- how often diag Σ_true gives the higher risk (over candidate-steps where they differ).

A planner that reads uncertainty must separate "none" from the other two; one that reads the
structure must separate Σ_true from diag Σ_true. The ratio diag/Σ_true says which way: with
the same marginals, iid samples wiggle point by point and come within reach of the ego's
discs somewhere along a boundary more often than a rigidly shifted correlated sample does.

    python benchmarks/planner_uncertainty.py [--episodes 4] [--episode-s 10]
        [--length-scales 0,10] [--amplitudes 1,4] [--seed 0]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import simbench.env  # noqa: E402, F401  (registers the ids)
from simbench.bench.structure import cell_noise  # noqa: E402
from simbench.planning.lane import LanePlanner  # noqa: E402
from simbench.planning.risk import departure_risk  # noqa: E402


def variants(obs: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """The observation with Σ_true, with diag Σ_true (same marginal variances) and without."""
    cov = np.asarray(obs["map_point_cov"])
    diag = dict(obs, map_point_cov=cov * np.eye(2, dtype=cov.dtype))
    diag["map_lowrank"] = np.zeros_like(obs["map_lowrank"])
    none = dict(diag, map_point_cov=np.zeros_like(cov))
    return {"lrpd": obs, "iid": diag, "none": none}


def run_cell(ell: float, amp: float, episodes: int, episode_s: float, seed: int) -> dict:
    config = {
        "scenario": "correlated",
        "noise": cell_noise("correlated", ell, amp),
        "episode_s": episode_s,
        "map_estimator": "observation",
        "map_uncertainty": "full",
    }
    env = gym.make("simbench/ClosedLoop-v0", config=config)
    risks = {v: [] for v in ("lrpd", "iid", "none")}
    chosen = {v: [] for v in risks}
    argmin_differs, iid_higher, differ = 0, 0, 0
    steps = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        planner = LanePlanner.for_env(env, rng=np.random.default_rng(seed + episode))
        done = False
        while not done:
            action = planner.act(obs)
            plan = planner.last_plan
            ego = np.asarray(obs["ego"], np.float64)
            mask = np.asarray(obs["map_mask"]) > 0
            points = np.asarray(obs["map_points"], np.float64)[mask]
            classes = np.asarray(obs["map_class"])[mask]
            cfg = planner.config
            per = {}
            for name, o in variants(obs).items():
                rng = np.random.default_rng([seed, episode, steps])  # same draws for all
                per[name] = departure_risk(
                    plan.paths, points, classes, o, mask, float(ego[5]), float(ego[6]),
                    cfg.margin_m, cfg.map_samples, rng,
                )  # fmt: skip
                risks[name].append(per[name].mean())
                chosen[name].append(per[name][plan.choice])
            argmin_differs += int(per["lrpd"].argmin() != per["iid"].argmin())
            gap = per["iid"] - per["lrpd"]
            differ += int((np.abs(gap) > 1e-9).sum())
            iid_higher += int((gap > 1e-9).sum())
            steps += 1
            obs, _, term, trunc, _ = env.step(action)
            done = term or trunc
    env.close()
    return {
        "length_scale": ell,
        "amplitude": amp,
        "episodes": episodes,
        "steps": steps,
        "mean_departure_risk": {v: float(np.mean(r)) for v, r in risks.items()},
        "chosen_departure_risk": {v: float(np.mean(r)) for v, r in chosen.items()},
        "lowest_risk_candidate_differs": argmin_differs / max(steps, 1),
        "iid_higher_where_different": iid_higher / max(differ, 1),
        "candidate_steps_different": differ,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--episode-s", type=float, default=10.0)
    parser.add_argument("--length-scales", default="0,10")
    parser.add_argument("--amplitudes", default="1,4")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cells = [
        run_cell(float(ell), float(amp), args.episodes, args.episode_s, args.seed)
        for ell in args.length_scales.split(",")
        for amp in args.amplitudes.split(",")
    ]
    print(json.dumps({"cells": cells}, indent=1))


if __name__ == "__main__":
    main()
