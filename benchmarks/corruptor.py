"""Throughput of the simulated sensor: corrupt + rasterize one 60 m × 30 m keyframe.

Patches (30–60 elements of N = 20 points) are cut from the synthetic junction map of
`simbench.perception.demo` (a junction every 60 m) along a drive, then corrupted with a
preset noise profile (temporal state carried across the frames of a scene, reset every
`--scene-frames`) and rasterized at 0.3 m. Patch extraction is not timed. "2 workers" is a
pool of 2 processes, each with its own generator; their rates are summed.

    python benchmarks/corruptor.py [--scenario correlated] [--seconds 3]

Prints JSON with keyframes_per_s_1worker and keyframes_per_s_2workers (wall clock), the
same per CPU second of the worker processes (robust to a shared, loaded machine), the mean
elements per patch and the 1-minute load average during the run.
"""

from __future__ import annotations

import os

# One BLAS thread per process: the work is many small matrices, and extra threads only
# contend with the pool's other process.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import multiprocessing as mp
import time

import numpy as np

from simbench.config import from_dict
from simbench.perception import Corruptor, NoiseConfig, rasterize
from simbench.perception.demo import grid_road_map
from simbench.roads import PatchExtractor
from simbench.scenario import load_scenario


def _setup(scenario: str):
    sc = load_scenario(scenario)
    cfg = from_dict(NoiseConfig, sc.noise, "noise")
    road = grid_road_map(num_junctions=4, spacing=60.0)
    extractor = PatchExtractor(road, sc.patch.bev, sc.patch.num_points)
    # A drive along the main road through three junctions, 1.4 m per frame (~14 m/s at 10 Hz).
    poses = [np.array([-10.0 + 1.4 * t, -1.75, 0.0]) for t in range(140)]
    patches = [extractor.extract(p) for p in poses]
    agents = np.array([[12.0, 5.25, 3.1, 4.6, 1.9], [-9.0, -1.75, 0.0, 4.6, 1.9]])
    return sc, cfg, road, patches, agents


def _run(args: tuple[str, float, int, int]) -> tuple[int, float, float]:
    """Corrupt + rasterize for `seconds`; returns (keyframes, wall s, cpu s)."""
    scenario, seconds, scene_frames, seed = args
    sc, cfg, road, patches, agents = _setup(scenario)
    corruptor = Corruptor(cfg, sc.patch.num_points, sc.patch.bev)
    rng = np.random.default_rng(seed)
    done = 0
    wall0, cpu0 = time.perf_counter(), time.process_time()
    while time.perf_counter() - wall0 < seconds:
        if done % scene_frames == 0:
            corruptor.reset(rng, road)
        obs = corruptor.corrupt(patches[done % len(patches)], rng, agents)
        rasterize(obs, sc.patch.bev)
        done += 1
    return done, time.perf_counter() - wall0, time.process_time() - cpu0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="correlated")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--scene-frames", type=int, default=40)
    args = parser.parse_args()
    _, _, _, patches, _ = _setup(args.scenario)
    _run((args.scenario, 0.3, args.scene_frames, 0))  # warm-up
    n1, wall1, cpu1 = _run((args.scenario, args.seconds, args.scene_frames, 1))
    seeds = np.random.SeedSequence(2).generate_state(2)
    jobs = [(args.scenario, args.seconds, args.scene_frames, int(s)) for s in seeds]
    with mp.get_context("fork").Pool(2) as pool:
        results = pool.map(_run, jobs)
    out = {
        "keyframes_per_s_1worker": round(n1 / wall1, 1),
        "keyframes_per_s_2workers": round(sum(n / w for n, w, _ in results), 1),
        "keyframes_per_cpu_s_1worker": round(n1 / cpu1, 1),
        "keyframes_per_cpu_s_2workers": round(sum(n / c for n, _, c in results), 1),
        "scenario": args.scenario,
        "elements_per_patch": round(float(np.mean([len(p) for p in patches])), 1),
        "num_points": int(patches[0].num_points),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
