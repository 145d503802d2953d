"""Small SUMO test networks built from plain XML with netconvert, one builder per feature of
real-city nets that the road reader must handle.

Every builder writes its plain-XML inputs and the network into `workdir` and returns the
network's path: `build_xxx(workdir: Path) -> Path`. Each calls netconvert once (about 1 s).
`cached_net(name, tmp_path_factory)` builds a network once per test session.

The base network is a four-arm junction "c" at the origin with arms of about 80 m (one of
them bent), two lanes per direction; the arms end at nodes of their own (dead ends).
"""

from __future__ import annotations

import gzip
import re
from collections.abc import Callable
from pathlib import Path

import pytest

from simbench.io import atomic_write_bytes
from simbench.roads.procedural import run_netconvert

ARM_M = 80.0
LANE_WIDTH_M = 3.3
# Old-format nets (SUMO before 0.25) space 3.2 m lanes 3.3 m apart: 0.10 m gaps.
OLD_LANE_WIDTH_M = 3.2
# Arm end nodes: not all axis-aligned, so that coordinates written to 0.01 m round, as in
# real nets; the east arm bends through the points of BENDS.
ARMS = {"e": (ARM_M, 16.0), "n": (21.0, ARM_M), "w": (-ARM_M, 0.0), "s": (-9.0, -ARM_M)}
BENDS = {"e": ((25.0, 0.8), (45.0, 3.5), (63.0, 8.6))}
# Determinism and sharp junction corners, as the project's own netconvert runs use.
_BASE_OPTIONS = ("--junctions.corner-detail", "5", "--offset.disable-normalization", "true")
NO_TURNAROUNDS = ("--no-turnarounds", "true")


def _write_xml(path: Path, root: str, lines: list[str]) -> Path:
    text = "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', f"<{root}>", *lines])
    atomic_write_bytes(path, f"{text}\n</{root}>\n".encode())
    return path


def _cross_inputs(
    workdir: Path,
    stem: str,
    center_type: str = "priority",
    lanes: int = 2,
    tl_program: list[str] | None = None,
) -> dict[str, Path]:
    """Plain-XML nodes/edges (and a traffic-light program) of the base four-arm junction."""
    workdir.mkdir(parents=True, exist_ok=True)
    nodes = [f'    <node id="c" x="0.0" y="0.0" type="{center_type}"/>']
    for n, (x, y) in ARMS.items():
        nodes.append(f'    <node id="{n}" x="{x:.1f}" y="{y:.1f}" type="priority"/>')
    edges = []
    for n in ARMS:
        bends = BENDS.get(n, ())
        for src, dst, pts in (("c", n, bends), (n, "c", bends[::-1])):
            shape = f' shape="{" ".join(f"{x:.2f},{y:.2f}" for x, y in pts)}"' if pts else ""
            edges.append(
                f'    <edge id="{src}{dst}" from="{src}" to="{dst}" numLanes="{lanes}" '
                f'speed="13.89" width="{LANE_WIDTH_M}"{shape}/>'
            )
    inputs = {
        "node-files": _write_xml(workdir / f"{stem}.nod.xml", "nodes", nodes),
        "edge-files": _write_xml(workdir / f"{stem}.edg.xml", "edges", edges),
    }
    if tl_program is not None:
        inputs["tllogic-files"] = _write_xml(workdir / f"{stem}.tll.xml", "additional", tl_program)
    return inputs


def _convert(workdir: Path, stem: str, inputs: dict[str, Path], options: tuple[str, ...]) -> Path:
    out = workdir / f"{stem}.net.xml"
    run_netconvert(inputs, out, seed=0, options=(*_BASE_OPTIONS, *options))
    return out


def build_plain(workdir: Path) -> Path:
    """The base junction as netconvert makes it today: lanes touch, no turnarounds."""
    return _convert(workdir, "plain", _cross_inputs(workdir, "plain"), NO_TURNAROUNDS)


def narrow_lanes(src: Path, out: Path, width: float) -> Path:
    """Copy the network `src` of `build_plain`'s lane width to `out` with every lane `width`
    wide and the lane shapes unchanged: gaps of LANE_WIDTH_M - width between neighbours."""
    narrowed, n = re.subn(
        rf'(<lane [^>]*?width="){LANE_WIDTH_M:.2f}(")', rf"\g<1>{width:.2f}\2", src.read_text()
    )
    if n == 0:
        raise AssertionError(f"no lane widths to narrow in {src}")
    atomic_write_bytes(out, narrowed.encode())
    return out


def build_lane_gaps(workdir: Path) -> Path:
    """The base junction in the old net format's geometry: 3.2 m lanes whose centrelines are
    3.3 m apart, leaving 0.10 m gaps between neighbouring lanes (also between the two
    directions). Made by narrowing the lanes of `build_plain` in the .net.xml: netconvert
    itself always makes lanes touch."""
    plain = build_plain(workdir / "lane_gaps_src")
    return narrow_lanes(plain, workdir / "lane_gaps.net.xml", OLD_LANE_WIDTH_M)


def build_uturn_dead_end(workdir: Path) -> Path:
    """Turnaround connections at the four dead-end arm ends (netconvert's
    --no-turnarounds.except-deadend), as city cut-outs have at their borders."""
    inputs = _cross_inputs(workdir, "uturn", lanes=1)
    return _convert(workdir, "uturn", inputs, ("--no-turnarounds.except-deadend", "true"))


def build_traffic_light(workdir: Path) -> Path:
    """The base junction controlled by a traffic light with a fixed program: 30 s green and
    3 s yellow per axis (east-west, then north-south), left turns permitted on green."""
    program = [
        '    <tlLogic id="c" type="static" programID="0" offset="0">',
        '        <phase duration="30" state="GGGgrrrrGGGgrrrr"/>',
        '        <phase duration="3" state="yyyyrrrryyyyrrrr"/>',
        '        <phase duration="30" state="rrrrGGGgrrrrGGGg"/>',
        '        <phase duration="3" state="rrrryyyyrrrryyyy"/>',
        "    </tlLogic>",
    ]
    inputs = _cross_inputs(workdir, "tls", center_type="traffic_light", tl_program=program)
    return _convert(workdir, "tls", inputs, NO_TURNAROUNDS)


def build_lefthand(workdir: Path) -> Path:
    """The base junction with left-hand traffic (--lefthand)."""
    inputs = _cross_inputs(workdir, "lefthand")
    return _convert(workdir, "lefthand", inputs, (*NO_TURNAROUNDS, "--lefthand", "true"))


def build_gzip(workdir: Path) -> Path:
    """`build_plain`'s network, gzip-compressed (.net.xml.gz)."""
    plain = build_plain(workdir / "gzip_src")
    out = workdir / "plain.net.xml.gz"
    atomic_write_bytes(out, gzip.compress(plain.read_bytes(), mtime=0))
    return out


def build_sidewalks_crossings(workdir: Path) -> Path:
    """Sidewalks and crossings guessed by netconvert (--sidewalks.guess --crossings.guess).
    Single lanes at 13.89 m/s so that crossings are guessed; the crossings make netconvert
    build walking areas at every junction (see `build_sidewalks_no_walkingareas`)."""
    inputs = _cross_inputs(workdir, "sidewalks", lanes=1)
    options = (*NO_TURNAROUNDS, "--sidewalks.guess", "true", "--crossings.guess", "true")
    return _convert(workdir, "sidewalks", inputs, options)


def build_sidewalks_no_walkingareas(workdir: Path) -> Path:
    """Sidewalks guessed by netconvert without crossings, hence without walking areas
    (netconvert builds walking areas only where crossings need them, unless --walkingareas)."""
    inputs = _cross_inputs(workdir, "sidewalks_only", lanes=1)
    options = (*NO_TURNAROUNDS, "--sidewalks.guess", "true")
    return _convert(workdir, "sidewalks_only", inputs, options)


def build_sidewalks_walkingareas(workdir: Path) -> Path:
    """`build_sidewalks_no_walkingareas` with walking areas (--walkingareas): the pavement at
    the junctions is marked, the reference for where the kerb runs."""
    inputs = _cross_inputs(workdir, "sidewalks_wa", lanes=1)
    options = (*NO_TURNAROUNDS, "--sidewalks.guess", "true", "--walkingareas", "true")
    return _convert(workdir, "sidewalks_wa", inputs, options)


def build_no_internal(workdir: Path) -> Path:
    """The base junction without junction-internal lanes (--no-internal-links)."""
    inputs = _cross_inputs(workdir, "nointernal")
    return _convert(workdir, "nointernal", inputs, (*NO_TURNAROUNDS, "--no-internal-links"))


BUILDERS: dict[str, Callable[[Path], Path]] = {
    "plain": build_plain,
    "lane_gaps": build_lane_gaps,
    "uturn_dead_end": build_uturn_dead_end,
    "traffic_light": build_traffic_light,
    "lefthand": build_lefthand,
    "gzip": build_gzip,
    "sidewalks_crossings": build_sidewalks_crossings,
    "sidewalks_no_walkingareas": build_sidewalks_no_walkingareas,
    "sidewalks_walkingareas": build_sidewalks_walkingareas,
    "no_internal": build_no_internal,
}


def cached_net(name: str, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The network of BUILDERS[name], built once per test session."""
    workdir = tmp_path_factory.getbasetemp() / "sumo_nets" / name
    done = workdir / "built.txt"
    if done.is_file():
        return Path(done.read_text())
    path = BUILDERS[name](workdir)
    done.write_text(str(path))
    return path
