"""Road source `sumo`: SUMO networks made by netgenerate (grid, spider, random) or read from a
.net.xml file, turned into a `RoadMap` by `read_net`.

Generated networks get sidewalks and pedestrian crossings (netgenerate's ``--sidewalks.guess``
and ``--crossings.guess``), so their maps have ped_crossing elements. Crossings are only
guessed at uncontrolled junctions on roads up to 13.89 m/s, SUMO's default threshold.
"""

from __future__ import annotations

import dataclasses
import hashlib
import subprocess
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simbench.config import check_choice, check_range
from simbench.errors import ConfigError, InputFileError
from simbench.roads.source import ROAD_SOURCES, RoadBuild, RoadSource
from simbench.roads.sumo_net import read_net
from simbench.roads.types import RoadMap
from simbench.sumo_install import sumo_tool

GENERATORS = ("grid", "spider", "random", "file")
JUNCTION_TYPES = (
    "allway_stop",
    "priority",
    "priority_stop",
    "right_before_left",
    "traffic_light",
)
NETGENERATE_TIMEOUT_S = 120.0


@dataclass(frozen=True)
class SumoRoadConfig:
    """The `[road.sumo]` table.

    generator: "grid" | "spider" | "random" (netgenerate) or "file" (read `net_file`).
    net_file: path of a .net.xml (.gz) network, for generator "file"; in a scenario file, a
        relative path is relative to the scenario file's directory.
    grid_number: junctions per direction; grid_x_number / grid_y_number override it per axis.
    grid_length: street length, metres; grid_x_length / grid_y_length override it per axis.
    spider_arm_number / spider_circle_number: axes and rings; spider_space_radius: ring
        spacing, metres.
    rand_iterations: edge-growing iterations; rand_bidi_probability: probability that a
        random road is two-way; rand_min_distance / rand_max_distance: edge length, metres.
    lanes: lanes per direction; lane_width: metres; speed: speed limit, m/s.
    junction_type: SUMO node type of every junction. The default, all-way stop, keeps random
        traffic flowing: on single-lane grids "priority" and "right_before_left" junctions
        deadlock (a left-turner waiting inside the junction for oncoming traffic that waits
        for it) and netgenerate's default traffic lights queue half the vehicles.
    sidewalks / crossings: add sidewalks / pedestrian crossings (crossings need sidewalks).
    The netgenerate seed is drawn from the build's rng.
    """

    generator: str = "grid"
    net_file: str = ""
    grid_number: int = 3
    grid_x_number: int | None = None
    grid_y_number: int | None = None
    grid_length: float = 100.0
    grid_x_length: float | None = None
    grid_y_length: float | None = None
    spider_arm_number: int = 5
    spider_circle_number: int = 3
    spider_space_radius: float = 100.0
    rand_iterations: int = 50
    rand_bidi_probability: float = 1.0
    rand_min_distance: float = 60.0
    rand_max_distance: float = 200.0
    lanes: int = 1
    lane_width: float = 3.5
    speed: float = 13.89
    junction_type: str = "allway_stop"
    sidewalks: bool = True
    crossings: bool = True

    def __post_init__(self) -> None:
        p = "road.sumo"
        check_choice(f"{p}.generator", self.generator, GENERATORS)
        if self.generator == "file" and not self.net_file:
            raise ConfigError(f"{p}.net_file is required when {p}.generator = 'file'")
        if self.generator != "file" and self.net_file:
            raise ConfigError(f"{p}.net_file is only used with {p}.generator = 'file'")
        for key in ("grid_number", "grid_x_number", "grid_y_number"):
            if getattr(self, key) is not None:
                check_range(f"{p}.{key}", getattr(self, key), 2, 50)
        for key in ("grid_length", "grid_x_length", "grid_y_length"):
            if getattr(self, key) is not None:
                check_range(f"{p}.{key}", getattr(self, key), 20.0, 2000.0)
        check_range(f"{p}.spider_arm_number", self.spider_arm_number, 3, 32)
        check_range(f"{p}.spider_circle_number", self.spider_circle_number, 1, 20)
        check_range(f"{p}.spider_space_radius", self.spider_space_radius, 20.0, 2000.0)
        check_range(f"{p}.rand_iterations", self.rand_iterations, 1, 10_000)
        check_range(f"{p}.rand_bidi_probability", self.rand_bidi_probability, 0.0, 1.0)
        check_range(f"{p}.rand_min_distance", self.rand_min_distance, 20.0, 2000.0)
        check_range(f"{p}.rand_max_distance", self.rand_max_distance, 20.0, 2000.0)
        if self.rand_max_distance < self.rand_min_distance:
            raise ConfigError(
                f"{p}.rand_max_distance = {self.rand_max_distance} must be >= "
                f"{p}.rand_min_distance = {self.rand_min_distance}"
            )
        check_range(f"{p}.lanes", self.lanes, 1, 4)
        check_range(f"{p}.lane_width", self.lane_width, 3.0, 3.75)
        check_range(f"{p}.speed", self.speed, 2.0, 40.0)
        check_choice(f"{p}.junction_type", self.junction_type, JUNCTION_TYPES)
        if self.crossings and not self.sidewalks:
            raise ConfigError(f"{p}.crossings = true needs {p}.sidewalks = true")


def netgenerate_args(config: SumoRoadConfig, seed: int) -> list[str]:
    """The netgenerate options (without binary and output file) for `config`."""
    c = config
    if c.generator == "grid":
        args = ["--grid", "--grid.number", str(c.grid_number), "--grid.length", f"{c.grid_length}"]
        for key, value in (
            ("x-number", c.grid_x_number),
            ("y-number", c.grid_y_number),
            ("x-length", c.grid_x_length),
            ("y-length", c.grid_y_length),
        ):
            if value is not None:
                args += [f"--grid.{key}", str(value)]
    elif c.generator == "spider":
        args = [
            "--spider",
            "--spider.arm-number",
            str(c.spider_arm_number),
            "--spider.circle-number",
            str(c.spider_circle_number),
            "--spider.space-radius",
            f"{c.spider_space_radius}",
        ]
    elif c.generator == "random":
        args = [
            "--rand",
            "--rand.iterations",
            str(c.rand_iterations),
            "--bidi-probability",
            f"{c.rand_bidi_probability}",
            "--rand.min-distance",
            f"{c.rand_min_distance}",
            "--rand.max-distance",
            f"{c.rand_max_distance}",
        ]
    else:
        raise ConfigError(f"generator {c.generator!r} does not run netgenerate")
    args += [
        "--default.lanenumber",
        str(c.lanes),
        "--default.lanewidth",
        f"{c.lane_width}",
        "--default.speed",
        f"{c.speed}",
        "--default.junctions.type",
        c.junction_type,
        "--seed",
        str(seed),
        "--no-turnarounds.except-deadend",
    ]
    if c.sidewalks:
        args.append("--sidewalks.guess")
    if c.crossings:
        args.append("--crossings.guess")
    return args


def run_netgenerate(config: SumoRoadConfig, out_file: Path, seed: int) -> None:
    """Write the network of `config` to `out_file`; failures raise `ConfigError`."""
    cmd = [
        sumo_tool("netgenerate"),
        *netgenerate_args(config, seed),
        "--output-file",
        str(out_file),
    ]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=NETGENERATE_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired:
        raise ConfigError(
            f"netgenerate took longer than {NETGENERATE_TIMEOUT_S:g} s; make road.sumo smaller"
        ) from None
    if proc.returncode != 0 or not out_file.is_file():
        lines = [ln for ln in (proc.stderr + proc.stdout).splitlines() if "rror" in ln]
        detail = lines[0].strip() if lines else f"exit status {proc.returncode}"
        raise ConfigError(f"netgenerate failed for road.sumo ({config.generator}): {detail}")


# Parsed file networks by (resolved path, sha256), least recently used last: a city-sized net
# takes seconds to parse, and every scene and episode on it reads the same file.
FILE_NET_CACHE_SIZE = 4
_file_nets: OrderedDict[tuple[str, str], RoadMap] = OrderedDict()


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    try:
        with path.open("rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
    except OSError as exc:
        raise InputFileError(f"cannot read SUMO network {path}: {exc.strerror or exc}") from None
    return digest.hexdigest()


def read_net_file_cached(path: Path) -> RoadMap:
    """`read_net(path)` for generator "file" (metadata {"generator": "file", "net_file":
    name}), memoised per process by resolved path and content: a changed file is read again.
    Each call returns its own `RoadMap` (sharing the immutable elements and lane graph)."""
    if not path.is_file():
        raise InputFileError(f"SUMO network file not found: {path}")
    key = (str(path.resolve()), _sha256(path))
    road_map = _file_nets.get(key)
    if road_map is None:
        road_map = read_net(path, "sumo", {"generator": "file", "net_file": path.name})
        # Cached only if the file did not change while it was parsed.
        if _sha256(path) == key[1]:
            _file_nets[key] = road_map
            while len(_file_nets) > FILE_NET_CACHE_SIZE:
                _file_nets.popitem(last=False)
    else:
        _file_nets.move_to_end(key)
    return dataclasses.replace(road_map, metadata=dict(road_map.metadata))


@ROAD_SOURCES.register("sumo")
class SumoRoadSource(RoadSource):
    """SUMO networks: generated by netgenerate into `workdir`, or read from `net_file`."""

    name = "sumo"
    Config = SumoRoadConfig
    path_params = ("net_file",)

    def input_files(self) -> dict[str, Path]:
        c: SumoRoadConfig = self.config
        return {"net_file": Path(c.net_file)} if c.generator == "file" else {}

    def build(self, workdir: Path, rng: np.random.Generator) -> RoadBuild:
        c: SumoRoadConfig = self.config
        if c.generator == "file":
            path = Path(c.net_file)
            return RoadBuild(read_net_file_cached(path), sumo_net_file=path)
        seed = int(rng.integers(0, 2**31 - 1))
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        path = workdir / f"sumo_{c.generator}_{seed}.net.xml"
        run_netgenerate(c, path, seed)
        meta = {"generator": c.generator, "netgenerate_seed": seed, "net_file": path.name}
        return RoadBuild(read_net(path, "sumo", meta), sumo_net_file=path)


__all__ = [
    "SumoRoadConfig",
    "SumoRoadSource",
    "netgenerate_args",
    "read_net",
    "read_net_file_cached",
    "run_netgenerate",
]
