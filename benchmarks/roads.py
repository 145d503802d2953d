"""Patch extraction throughput on a SUMO netgenerate grid.

Builds a 6 x 6 grid (150 m streets, 2 lanes per direction, sidewalks and crossings: about
30 km of lanes), then cuts 60 m x 30 m patches with `PatchExtractor` at random poses on its
lanes. Prints JSON: {"patches_per_s": float, "lane_km": float}.

    python benchmarks/roads.py [--patches 2000] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from simbench.roads.patch import BevRange, PatchExtractor
from simbench.roads.source import make_road_source
from simbench.roads.types import RoadMap

GRID = {"generator": "grid", "grid_number": 6, "grid_length": 150.0, "lanes": 2}


def random_lane_poses(road_map: RoadMap, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) poses (x, y, yaw) on non-internal lanes, uniform in lane arclength."""
    lanes = [ln for ln in road_map.lane_graph.lanes if not ln.internal]
    lengths = np.array([ln.length for ln in lanes])
    pick = rng.choice(len(lanes), size=count, p=lengths / lengths.sum())
    s = rng.uniform(0.0, 1.0, count) * lengths[pick]
    poses = np.empty((count, 3))
    for i in np.unique(pick):
        rows = np.flatnonzero(pick == i)
        poses[rows, :2] = lanes[i].position(s[rows])
        poses[rows, 2] = lanes[i].heading_at(s[rows])
    return poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--patches", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        road_map = make_road_source("sumo", GRID).build(Path(tmp), rng).road_map
    lane_km = sum(ln.length for ln in road_map.lane_graph.lanes) / 1000.0
    extractor = PatchExtractor(road_map, BevRange())
    poses = random_lane_poses(road_map, args.patches, rng)
    for pose in poses[:20]:  # warm-up
        extractor.extract(pose)
    start = time.perf_counter()
    for pose in poses:
        extractor.extract(pose)
    elapsed = time.perf_counter() - start
    print(
        json.dumps({"patches_per_s": round(len(poses) / elapsed, 1), "lane_km": round(lane_km, 2)})
    )


if __name__ == "__main__":
    main()
