"""Road source `procedural`: seeded block-grammar maps (MetaDrive-style) with a SUMO network.

The grammar in `simbench.roads.blocks` lays out straights, curves, S-curves, T- and
X-intersections, roundabouts and on/off-ramps as SUMO plain XML (`simbench.roads.plain_xml`),
which `write_plain_xml` writes (.nod.xml, .edg.xml with curve shapes and roundabouts, .con.xml
with ramp lane connections, forbidden turns and pedestrian crossings). netconvert turns that into
a .net.xml in the same frame (no offset normalisation), and `read_net` turns the network into
the `RoadMap`, so traffic simulated on the net runs on exactly the mapped geometry.

Randomness comes only from the build's rng: the same seed gives the same plain XML, the same
.net.xml bytes (netconvert's timestamp is dropped) and the same `RoadMap` arrays.
"""

from __future__ import annotations

import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from simbench.config import check_range, to_dict
from simbench.errors import ConfigError, SimbenchError
from simbench.io import atomic_write_bytes
from simbench.roads.blocks import BLOCK_TYPES, Grammar, PlainNetwork, grow
from simbench.roads.source import ROAD_SOURCES, RoadBuild, RoadSource
from simbench.roads.sumo_net import read_net
from simbench.sumo_install import sumo_tool

NETCONVERT_TIMEOUT_S = 120.0
NETCONVERT_OPTIONS: tuple[str, ...] = (
    "--no-turnarounds",
    "true",
    "--junctions.corner-detail",
    "5",
    "--offset.disable-normalization",
    "true",
)
# With sidewalks: walking areas at every junction, so that the drivable area (junctions less
# walking areas) ends at the kerb also where there is no crossing. Without sidewalks the
# roads themselves are walkable and would become one.
WALKINGAREA_OPTIONS: tuple[str, ...] = ("--walkingareas", "true")


@dataclass(frozen=True)
class ProceduralRoadConfig:
    """The `[road.procedural]` table. Ranges are (min, max); one value per map is drawn from
    `lanes` and `lane_width`, one per block from the geometric ranges.

    num_blocks: blocks to place, 1–30.
    block_types: the blocks to draw from, uniformly: straight, curve, s_curve,
        t_intersection, x_intersection, roundabout, on_ramp, off_ramp.
    lanes: lanes per direction, within [1, 4]. lane_width: metres, within [3.0, 3.75].
    speed_limit: m/s. crossings: pedestrian crossings on intersection and roundabout arms,
        and 2 m sidewalks on every road (SUMO builds crossings only between sidewalks).
    straight_length: metres (also the length of acceleration and deceleration lanes).
    curve_radius: metres, of curves and S-curves; raised to the road half width + 5 m where
        smaller. curve_angle: radians turned by a curve and by each half of an S-curve.
    roundabout_radius: metres, of the ring's centre line; raised where the ring would be too
        small for its central island or for the arms of a wide road.
    ramp_length: metres, of the one-way, one-lane ramp of on- and off-ramps.
    Roundabout rings have min(lanes, 2) lanes. The map's metadata records the drawn lanes and
    lane_width, the placed blocks in order, the netconvert seed and the net file name.
    """

    num_blocks: int = 5
    block_types: tuple[str, ...] = BLOCK_TYPES
    lanes: tuple[int, int] = (1, 3)
    lane_width: tuple[float, float] = (3.0, 3.75)
    speed_limit: float = 13.89
    crossings: bool = True
    straight_length: tuple[float, float] = (40.0, 100.0)
    curve_radius: tuple[float, float] = (30.0, 80.0)
    curve_angle: tuple[float, float] = (0.5, 1.6)
    roundabout_radius: tuple[float, float] = (15.0, 30.0)
    ramp_length: tuple[float, float] = (60.0, 100.0)

    def __post_init__(self) -> None:
        p = "road.procedural"
        check_range(f"{p}.num_blocks", self.num_blocks, 1, 30)
        if isinstance(self.block_types, str) or not self.block_types:
            raise ConfigError(
                f"{p}.block_types must be a non-empty list of {', '.join(BLOCK_TYPES)}, "
                f"got {self.block_types!r}"
            )
        object.__setattr__(self, "block_types", tuple(self.block_types))
        for name in self.block_types:
            if name not in BLOCK_TYPES:
                raise ConfigError(
                    f"{p}.block_types: unknown block type {name!r}; "
                    f"allowed: {', '.join(BLOCK_TYPES)}"
                )
        if len(set(self.block_types)) != len(self.block_types):
            raise ConfigError(f"{p}.block_types lists a block type twice: {list(self.block_types)}")
        check_range(f"{p}.speed_limit", self.speed_limit, 0.0, 70.0, lo_open=True)
        for key, lo, hi, lo_open in (
            ("lanes", 1, 4, False),
            ("lane_width", 3.0, 3.75, False),
            ("straight_length", 10.0, 1000.0, False),
            ("curve_radius", 5.0, 1000.0, False),
            ("curve_angle", 0.0, np.pi, True),
            ("roundabout_radius", 8.0, 200.0, False),
            ("ramp_length", 30.0, 500.0, False),
        ):
            object.__setattr__(
                self, key, _checked_pair(f"{p}.{key}", getattr(self, key), lo, hi, lo_open)
            )
        if not all(isinstance(n, int) and not isinstance(n, bool) for n in self.lanes):
            raise ConfigError(f"{p}.lanes must be integers, got {list(self.lanes)}")


def _checked_pair(key: str, pair: Any, lo: float, hi: float, lo_open: bool) -> tuple[float, float]:
    """`pair` as a (min, max) tuple within [lo, hi] (lo open if `lo_open`), else ConfigError."""
    if isinstance(pair, (str, bytes)) or len(pair) != 2:
        raise ConfigError(f"{key} must be a (min, max) pair, got {pair!r}")
    for value in pair:
        check_range(key, value, lo, hi, lo_open=lo_open)
    if pair[0] > pair[1]:
        raise ConfigError(f"{key} = {list(pair)} must have min <= max")
    return tuple(pair)


def run_netconvert(
    inputs: dict[str, Path],
    out_file: Path,
    seed: int,
    options: tuple[str, ...] = NETCONVERT_OPTIONS,
) -> None:
    """Convert the plain XML `inputs` into `out_file` (.net.xml) with netconvert `options`.

    netconvert runs in the output's directory with relative file names and its timestamp is
    dropped, so equal inputs give equal bytes wherever they are written. A failure raises a
    one-line `SimbenchError` with netconvert's first error line.
    """
    workdir = out_file.parent
    tmp = workdir / f".{out_file.name}.netconvert"
    cmd = [sumo_tool("netconvert")]
    for option, path in inputs.items():
        cmd += [f"--{option}", path.name]
    cmd += [*options, "--seed", str(seed), "--output-file", tmp.name]
    try:
        proc = subprocess.run(
            cmd, cwd=workdir, capture_output=True, text=True, timeout=NETCONVERT_TIMEOUT_S
        )
    except subprocess.TimeoutExpired:
        raise SimbenchError(
            f"netconvert took longer than {NETCONVERT_TIMEOUT_S:g} s on {out_file.name}"
        ) from None
    if proc.returncode != 0 or not tmp.is_file():
        lines = [ln.strip() for ln in (proc.stderr + proc.stdout).splitlines()]
        errors = [ln for ln in lines if ln.startswith("Error")] or [ln for ln in lines if ln]
        detail = errors[0] if errors else f"exit status {proc.returncode}"
        tmp.unlink(missing_ok=True)
        raise SimbenchError(f"netconvert failed on {out_file.name}: {detail}")
    data = re.sub(rb"generated on \S+ by", b"generated by", tmp.read_bytes(), count=1)
    atomic_write_bytes(out_file, data)
    tmp.unlink()


@ROAD_SOURCES.register("procedural")
class ProceduralRoadSource(RoadSource):
    """Block-grammar maps with a matching SUMO network, written into `workdir`."""

    name = "procedural"
    Config = ProceduralRoadConfig

    def grammar(self, rng: np.random.Generator) -> Grammar:
        """Draw the per-map lane count and lane width."""
        c: ProceduralRoadConfig = self.config
        return Grammar(
            lanes=int(rng.integers(c.lanes[0], c.lanes[1] + 1)),
            lane_width=float(rng.uniform(*c.lane_width)),
            speed=c.speed_limit,
            crossings=c.crossings,
            straight_length=c.straight_length,
            curve_radius=c.curve_radius,
            curve_angle=c.curve_angle,
            roundabout_radius=c.roundabout_radius,
            ramp_length=c.ramp_length,
        )

    def build(self, workdir: Path, rng: np.random.Generator) -> RoadBuild:
        c: ProceduralRoadConfig = self.config
        grammar = self.grammar(rng)
        network = grow(grammar, c.block_types, c.num_blocks, rng)
        seed = int(rng.integers(0, 2**31 - 1))
        workdir = Path(workdir)
        workdir.mkdir(parents=True, exist_ok=True)
        stem = f"procedural_{seed}"
        net_file = workdir / f"{stem}.net.xml"
        options = NETCONVERT_OPTIONS + (WALKINGAREA_OPTIONS if c.crossings else ())
        run_netconvert(write_plain_xml(network, workdir, stem), net_file, seed, options)
        metadata = {
            "config": to_dict(c),
            "lanes": grammar.lanes,
            "lane_width": grammar.lane_width,
            "blocks": [b.kind for b in network.blocks],
            "netconvert_seed": seed,
            "net_file": net_file.name,
        }
        road_map = read_net(net_file, source="procedural", metadata=metadata)
        return RoadBuild(road_map, sumo_net_file=net_file)


def _fmt(points: np.ndarray) -> str:
    return " ".join(f"{x:.3f},{y:.3f}" for x, y in points)


def write_plain_xml(network: PlainNetwork, workdir: Path, stem: str) -> dict[str, Path]:
    """Write `stem`.nod.xml, .edg.xml and (for lane connections, forbidden turns and
    crossings) .con.xml into `workdir`.

    Returns {"node-files": path, "edge-files": path[, "connection-files": path]}.
    """
    nodes = [
        f'    <node id="{n.id}" x="{n.x:.3f}" y="{n.y:.3f}" type="{n.kind}"/>'
        for n in network.nodes
    ]
    edges = []
    for e in network.edges:
        sidewalk = f' sidewalkWidth="{e.sidewalk:.2f}"' if e.sidewalk > 0 else ""
        edges.append(
            f'    <edge id="{e.id}" from="{e.src}" to="{e.dst}" numLanes="{e.lanes}" '
            f'width="{e.width:.3f}" speed="{e.speed:.2f}" spreadType="{e.spread}"{sidewalk} '
            f'shape="{_fmt(e.shape)}"/>'
        )
    for r in network.roundabouts:
        edges.append(f'    <roundabout nodes="{" ".join(r.nodes)}" edges="{" ".join(r.edges)}"/>')
    files = {
        "node-files": (workdir / f"{stem}.nod.xml", "nodes", nodes),
        "edge-files": (workdir / f"{stem}.edg.xml", "edges", edges),
    }
    connections = [
        f'    <connection from="{c.src}" to="{c.dst}" fromLane="{c.src_lane}" '
        f'toLane="{c.dst_lane}"/>'
        for c in network.connections
    ]
    connections += [f'    <delete from="{f.src}" to="{f.dst}"/>' for f in network.forbidden]
    connections += [
        f'    <crossing node="{c.node}" edges="{" ".join(c.edges)}" priority="true" '
        f'width="{c.width:.2f}"/>'
        for c in network.crossings
    ]
    if connections:
        files["connection-files"] = (workdir / f"{stem}.con.xml", "connections", connections)
    out = {}
    for option, (path, root, lines) in files.items():
        text = "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', f"<{root}>", *lines])
        atomic_write_bytes(path, f"{text}\n</{root}>\n".encode())
        out[option] = path
    return out


__all__ = [
    "ProceduralRoadConfig",
    "ProceduralRoadSource",
    "run_netconvert",
    "write_plain_xml",
]
