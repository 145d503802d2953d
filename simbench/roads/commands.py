"""`simbench roads show|stats`: build a road map from a source and plot or summarise it."""

from __future__ import annotations

import argparse
import json
import math
import tempfile
from pathlib import Path

import numpy as np
import shapely

from simbench.cli_args import (
    add_defaults_flag,
    add_seed,
    atomic_output,
    output_dir,
    output_path,
    params_from_args,
    parse_pose,
)
from simbench.data.pipeline import load_checked_scenario
from simbench.errors import ConfigError
from simbench.roads.patch import BevRange
from simbench.roads.source import RoadBuild, make_road_source

DEFAULT_CROP_RADIUS_M = 50.0


def _add_source_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", help="road source name (procedural, sumo, highway, nuscenes)")
    p.add_argument("--scenario", help="take the [road] table of this scenario file or preset")
    p.add_argument("--param", "-p", action="append", metavar="KEY=VALUE", help="source option")
    p.add_argument("--generator", help="sumo: netgenerate kind (grid, spider, random)")
    p.add_argument("--net", help="sumo: an existing .net.xml file")
    p.add_argument("--env", help="highway: a highway-env id, e.g. roundabout-v0")
    p.add_argument("--workdir", help="keep intermediate files (SUMO networks) here")
    add_defaults_flag(p, "--scenario")
    add_seed(p)


def build_from_args(args: argparse.Namespace, workdir: Path) -> RoadBuild:
    """Resolve the road source and its options from the command line, then build."""
    source, params = "procedural", {}
    if args.scenario is not None:
        scenario = load_checked_scenario(args.scenario, args.defaults)
        source, params = scenario.road.source, dict(scenario.road.params)
    if args.source:
        source = args.source
    elif args.net or args.generator:
        source = "sumo"  # the options only sumo has
    elif args.env:
        source = "highway"
    if args.generator:
        params["generator"] = args.generator
    if args.net:
        params["generator"] = "file"
        params["net_file"] = str(Path(args.net).resolve())
    if args.env:
        params["env"] = args.env
    params.update(params_from_args(args.param))
    road_source = make_road_source(source, params)
    rng = np.random.default_rng(np.random.SeedSequence(args.seed))
    return road_source.build(workdir, rng)


def _with_workdir(args: argparse.Namespace, fn):
    if args.workdir is not None:
        wd = output_dir(args.workdir)
        wd.mkdir(parents=True, exist_ok=True)
        return fn(wd)
    with tempfile.TemporaryDirectory(prefix="simbench-roads-") as tmp:
        return fn(Path(tmp))


def _numbers(text: str, count: int, what: str) -> tuple[float, ...]:
    """`count` finite comma-separated numbers, else a one-line `ConfigError`."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{what}, got {text!r}")
    return values


def crop_from_args(args: argparse.Namespace) -> tuple[float, float, float, float] | None:
    """The (x_min, y_min, x_max, y_max) window of `--center X,Y --radius R` or `--bbox`, in
    world metres; None for the whole map."""
    if args.bbox is not None and (args.center is not None or args.radius is not None):
        raise ConfigError("give either --bbox or --center/--radius, not both")
    if args.bbox is not None:
        x0, y0, x1, y1 = _numbers(args.bbox, 4, "--bbox must be XMIN,YMIN,XMAX,YMAX in metres")
        if not (x0 < x1 and y0 < y1):
            raise ConfigError(f"--bbox needs XMIN < XMAX and YMIN < YMAX, got {args.bbox!r}")
        return x0, y0, x1, y1
    if args.center is None:
        if args.radius is not None:
            raise ConfigError("--radius needs --center X,Y")
        return None
    x, y = _numbers(args.center, 2, "--center must be X,Y in metres")
    radius = DEFAULT_CROP_RADIUS_M if args.radius is None else args.radius
    if not (math.isfinite(radius) and radius > 0):
        raise ConfigError(f"--radius must be a positive number of metres, got {radius:g}")
    return x - radius, y - radius, x + radius, y + radius


def _show(args: argparse.Namespace) -> int:
    from simbench.roads.plot import plot_road_map

    out = output_path(args.out, ".png")
    pose = np.array(parse_pose(args.ego)) if args.ego else None
    view = crop_from_args(args)

    def run(wd: Path) -> int:
        build = build_from_args(args, wd)
        if view is not None:
            lines = [shapely.LineString(e.points) for e in build.road_map.elements]
            if not shapely.intersects(shapely.box(*view), lines).any():
                shown = ", ".join(f"{v:.1f}" for v in build.road_map.bounds())
                raise ConfigError(f"the crop holds no map element (the map's bounds: {shown})")
        with atomic_output(out) as tmp:
            plot_road_map(build.road_map, tmp, ego_pose=pose, bev=BevRange(), view=view)
        print(f"wrote {out}")
        return 0

    return _with_workdir(args, run)


def _stats(args: argparse.Namespace) -> int:
    def run(wd: Path) -> int:
        stats = build_from_args(args, wd).road_map.stats()
        if args.json:
            print(json.dumps(stats, sort_keys=True))
        else:
            for name, s in stats.items():
                print(f"{name:13s} {s['count']:6d} elements {s['length_m']:10.1f} m")
        return 0

    return _with_workdir(args, run)


def add_commands(sub: argparse._SubParsersAction) -> None:
    roads = sub.add_parser("roads", help="build, plot and summarise road maps")
    rsub = roads.add_subparsers(dest="roads_command", required=True)
    show = rsub.add_parser("show", help="PNG of a road map, elements coloured by class")
    _add_source_args(show)
    show.add_argument("--out", default="roads.png", help="output PNG (default %(default)s)")
    show.add_argument("--ego", help="draw the 60x30 m ego patch at X,Y,YAW")
    show.add_argument("--center", help="plot only a square around X,Y (world metres)")
    show.add_argument(
        "--radius",
        type=float,
        help=f"half side of the --center square, metres (default {DEFAULT_CROP_RADIUS_M:g})",
    )
    show.add_argument("--bbox", help="plot only XMIN,YMIN,XMAX,YMAX (world metres)")
    show.set_defaults(func=_show)
    stats = rsub.add_parser("stats", help="count and total length per class")
    _add_source_args(stats)
    stats.add_argument("--json", action="store_true", help="print JSON")
    stats.set_defaults(func=_stats)
