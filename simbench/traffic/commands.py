"""`simbench scenes simulate`: run traffic on a road source and write a scene file."""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from simbench.cli_args import output_dir, output_path, params_from_args
from simbench.data.pipeline import load_checked_scenario
from simbench.roads.commands import _add_source_args, build_from_args
from simbench.traffic.backend import make_traffic_backend
from simbench.traffic.scene import Scene


def scene_summary(scene: Scene) -> dict:
    """Counts that tell whether a scene is usable: agents, steps, track coverage."""
    tr = scene.tracks
    steps_valid = tr.valid.sum(axis=1)
    return {
        "agents": tr.num_agents,
        "steps": tr.num_steps,
        "duration_s": round(tr.num_steps * tr.dt, 3),
        "ego": tr.ids[scene.ego_index] if tr.num_agents else None,
        "mean_track_s": round(float(steps_valid.mean() * tr.dt), 3) if tr.num_agents else 0.0,
        "road_elements": scene.road_map.stats(),
        **{k: v for k, v in scene.metadata.items() if isinstance(v, (int, float, str))},
    }


def _simulate(args: argparse.Namespace) -> int:
    out = output_path(args.out)
    backend, params = "sumo", {}
    if args.scenario is not None:
        scenario = load_checked_scenario(args.scenario, args.defaults)
        backend, params = scenario.traffic.backend, dict(scenario.traffic.params)
    if args.backend:
        backend = args.backend
    if args.duration is not None:
        params["duration_s"] = args.duration
    params.update(params_from_args(args.traffic_param))
    traffic = make_traffic_backend(backend, params)

    def run(wd: Path) -> int:
        build = build_from_args(args, wd)
        rng = np.random.default_rng(np.random.SeedSequence([args.seed, 1]))
        scene = traffic.simulate(build, wd, rng)
        scene.save(out)
        print(json.dumps({"scene": str(out), **scene_summary(scene)}, sort_keys=True))
        return 0

    if args.workdir is not None:
        wd = output_dir(args.workdir)
        wd.mkdir(parents=True, exist_ok=True)
        return run(wd)
    with tempfile.TemporaryDirectory(prefix="simbench-scene-") as tmp:
        return run(Path(tmp))


def add_commands(sub: argparse._SubParsersAction) -> None:
    scenes = sub.add_parser("scenes", help="simulate traffic scenes")
    ssub = scenes.add_subparsers(dest="scenes_command", required=True)
    sim = ssub.add_parser("simulate", help="run traffic on a road and write a scene .npz")
    _add_source_args(sim)
    sim.add_argument("--backend", help="traffic backend (sumo, highway)")
    sim.add_argument("--duration", type=float, help="simulated seconds")
    sim.add_argument(
        "--traffic-param", "-t", action="append", metavar="KEY=VALUE", help="backend option"
    )
    sim.add_argument("--out", default="scene.npz", help="output scene file (default %(default)s)")
    sim.set_defaults(func=_simulate)
