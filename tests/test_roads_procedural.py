"""Procedural road source: every block type alone, a seed-7 multi-block map, determinism, bad
input, netconvert failures, and libsumo traffic on the generated network."""

import re
from itertools import combinations
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from simbench.errors import ConfigError, SimbenchError
from simbench.roads import MapClass, RoadBuild, make_road_source
from simbench.roads.blocks import BLOCK_TYPES, CROSSING_BLOCKS
from simbench.roads.procedural import ProceduralRoadConfig, run_netconvert
from simbench.traffic import make_traffic_backend

# Crossings per block: one over every arm of an intersection or roundabout.
ARMS = {"t_intersection": 3, "x_intersection": 4, "roundabout": 4}


def _build(workdir: Path, seed: int, **params) -> RoadBuild:
    return make_road_source("procedural", params).build(workdir, np.random.default_rng(seed))


@pytest.fixture(scope="module")
def single_blocks(tmp_path_factory) -> dict[str, RoadBuild]:
    """Each block type alone, 2 lanes per direction, 3.5 m lanes."""
    root = tmp_path_factory.mktemp("blocks")
    return {
        kind: _build(
            root / kind, 1, num_blocks=1, block_types=[kind], lanes=[2, 2], lane_width=[3.5, 3.5]
        )
        for kind in BLOCK_TYPES
    }


@pytest.fixture(scope="module")
def seed7(tmp_path_factory) -> RoadBuild:
    return _build(tmp_path_factory.mktemp("seed7"), 7, num_blocks=12)


def _block_of(lane_id: str) -> int:
    return int(re.match(r"-?b(\d+)e", lane_id).group(1))


def _vehicle_lanes(build: RoadBuild, edge: str) -> list[str]:
    """Vehicle lane ids of a normal edge, right to left."""
    ids = [ln.id for ln in build.road_map.lane_graph.lanes if ln.id.rsplit("_", 1)[0] == edge]
    return sorted(ids, key=lambda i: int(i.rsplit("_", 1)[1]))


def _through(build: RoadBuild, lane_id: str) -> set[str]:
    """Normal lanes reached from `lane_id` through the junction's internal lanes."""
    graph = build.road_map.lane_graph
    out, todo = set(), list(graph[lane_id].successors)
    while todo:
        lane = graph[todo.pop()]
        if lane.internal:
            todo.extend(lane.successors)
        else:
            out.add(lane.id)
    return out


@pytest.mark.parametrize("kind", BLOCK_TYPES)
def test_each_block_alone_builds_a_valid_network(single_blocks, kind):
    build = single_blocks[kind]
    rm = build.road_map
    assert build.sumo_net_file.is_file() and build.sumo_net_file.suffix == ".xml"
    assert rm.source == "procedural" and rm.metadata["blocks"] == [kind]
    counts = {cls: len(rm.by_class(cls)) for cls in MapClass}
    assert counts[MapClass.CENTERLINE] > 0 and counts[MapClass.BOUNDARY] > 0
    assert counts[MapClass.DIVIDER] > 0  # two-way roads: lane and direction dividers
    assert counts[MapClass.PED_CROSSING] == ARMS.get(kind, 0)
    # One connected road, every centerline on it, in our frame: the map starts at the origin.
    assert isinstance(rm.drivable_area, Polygon)
    area = rm.drivable_area.buffer(0.05)
    for ln in rm.lane_graph.lanes:
        assert shapely.contains_xy(area, ln.centerline[:, 0], ln.centerline[:, 1]).all(), ln.id
        assert ln.width == pytest.approx(3.5)
    assert shapely.contains_xy(rm.drivable_area, 1.0, 0.0)
    assert rm.bounds()[0] == pytest.approx(0.0, abs=0.05)
    # Crossings lie on the road, across the arms.
    for crossing in rm.by_class(MapClass.PED_CROSSING):
        poly = Polygon(crossing.points)
        assert poly.intersection(rm.drivable_area).area > 0.9 * poly.area


def test_lane_counts_follow_the_grammar(single_blocks):
    b = single_blocks["straight"]
    # 2 vehicle lanes each way behind a sidewalk (lane 0), 3.5 m each side of the divider.
    assert _vehicle_lanes(b, "b0e0") == ["b0e0_1", "b0e0_2"]
    assert _vehicle_lanes(b, "-b0e0") == ["-b0e0_1", "-b0e0_2"]
    y = sorted(float(b.road_map.lane_graph[i].centerline[0, 1]) for i in ("b0e0_1", "-b0e0_1"))
    np.testing.assert_allclose(y, [-5.25, 5.25], atol=0.01)
    xs = [e.points[:, 0] for e in b.road_map.by_class(MapClass.CENTERLINE)]
    assert max(x.max() for x in xs) - min(x.min() for x in xs) >= 40.0  # straight_length min


def test_roundabout_is_round_and_one_way(single_blocks):
    b = single_blocks["roundabout"]
    holes = [Polygon(h) for h in b.road_map.drivable_area.interiors]
    assert len(holes) == 1  # the central island
    ring = np.asarray(shapely.segmentize(holes[0].exterior, 0.5).coords)
    d = np.linalg.norm(ring - np.asarray(holes[0].centroid.coords[0]), axis=1)
    assert d.mean() > 8.0 and (d.max() - d.min()) / d.mean() < 0.08
    assert "<roundabout " in b.sumo_net_file.read_text()
    # Ring edges b0e0..b0e3 have no reverse: traffic goes one way round.
    ids = {ln.id.rsplit("_", 1)[0] for ln in b.road_map.lane_graph.lanes}
    assert {"b0e0", "b0e3"} <= ids and not {"-b0e0", "-b0e3"} & ids


def test_ramps_merge_and_diverge_on_the_right(single_blocks):
    # Edges: b0e0 before, b0e1 with the extra lane, b0e2 after, b0e3 the one-way ramp.
    on = single_blocks["on_ramp"]
    before, wide, after = (_vehicle_lanes(on, e) for e in ("b0e0", "b0e1", "b0e2"))
    (ramp,) = _vehicle_lanes(on, "b0e3")
    assert len(wide) == len(before) + 1 == len(after) + 1
    assert _through(on, ramp) == {wide[0]}  # into the acceleration lane, not across the median
    assert _through(on, wide[-1]) == {after[-1]}  # the leftmost lane goes on
    assert _through(on, wide[0]) == {after[0]}  # the acceleration lane ends into the next one
    off = single_blocks["off_ramp"]
    before, wide, after = (_vehicle_lanes(off, e) for e in ("b0e0", "b0e1", "b0e2"))
    (ramp,) = _vehicle_lanes(off, "b0e3")
    assert _through(off, wide[0]) == {ramp}
    assert _through(off, before[0]) == {wide[0], wide[1]}
    reverse = _vehicle_lanes(off, "-b0e2")
    assert all(ramp not in _through(off, lane) for lane in reverse)


def test_seed7_multi_block_map(seed7):
    rm = seed7.road_map
    kinds = rm.metadata["blocks"]
    assert len(kinds) == 12 and set(kinds) <= set(BLOCK_TYPES)
    assert 1 <= rm.metadata["lanes"] <= 3 and 3.0 <= rm.metadata["lane_width"] <= 3.75
    # No gaps: the blocks join into one connected road.
    assert isinstance(rm.drivable_area, Polygon)
    # Crossings only at intersections and roundabouts, over each of their arms.
    assert len(rm.by_class(MapClass.PED_CROSSING)) == sum(ARMS.get(k, 0) for k in kinds)
    for crossing in rm.by_class(MapClass.PED_CROSSING):
        node = crossing.id.split("_")[0].lstrip(":")
        assert kinds[int(node[1:].split("n")[0])] in CROSSING_BLOCKS
    # No overlaps: the lanes of different blocks touch at most at the joints.
    polys: dict[int, list] = {}
    for ln in rm.lane_graph.lanes:
        if not ln.internal:
            poly = LineString(ln.centerline).buffer(ln.width / 2, cap_style="flat")
            polys.setdefault(_block_of(ln.id), []).append(poly)
    blocks = {k: shapely.union_all(v) for k, v in polys.items()}
    assert sorted(blocks) == list(range(12))
    for i, j in combinations(blocks, 2):
        assert blocks[i].intersection(blocks[j]).area < 1.0, (i, j)


def test_same_seed_same_bytes(seed7, tmp_path):
    again = _build(tmp_path / "again", 7, num_blocks=12)
    a, b = seed7.road_map.to_arrays(), again.road_map.to_arrays()
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].tobytes() == b[key].tobytes(), key
    assert seed7.sumo_net_file.name == again.sumo_net_file.name
    assert seed7.sumo_net_file.read_bytes() == again.sumo_net_file.read_bytes()
    other = _build(tmp_path / "other", 8, num_blocks=12)
    assert other.road_map.to_arrays()["map/el_points"].shape != a["map/el_points"].shape or (
        other.road_map.to_arrays()["map/el_points"].tobytes() != a["map/el_points"].tobytes()
    )


def test_without_crossings_there_are_none(tmp_path):
    b = _build(tmp_path, 3, num_blocks=1, block_types=["x_intersection"], crossings=False)
    assert not b.road_map.by_class(MapClass.PED_CROSSING)
    net = b.sumo_net_file.read_text()
    assert 'function="crossing"' not in net and 'function="walkingarea"' not in net
    # The junction is road, not a walking area cut out of it.
    junction = Polygon([(20, -9), (48, -9), (48, 9), (20, 9)])
    assert junction.difference(b.road_map.drivable_area).area < 1.0


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"num_blocks": 0}, r"num_blocks = 0 is out of range; allowed \[1, 30\]"),
        ({"num_blocks": 31}, r"num_blocks = 31 is out of range; allowed \[1, 30\]"),
        ({"lanes": [1, 5]}, r"lanes = 5 is out of range; allowed \[1, 4\]"),
        ({"lanes": [3, 2]}, r"lanes = \[3, 2\] must have min <= max"),
        ({"lane_width": [3.0, 4.0]}, r"lane_width = 4.0 is out of range; allowed \[3, 3.75\]"),
        ({"block_types": ["straight", "loop"]}, r"unknown block type 'loop'; allowed: straight"),
        ({"block_types": []}, r"block_types must be a non-empty list"),
        ({"curve_angle": [0.0, 1.0]}, r"curve_angle = 0.0 is out of range; allowed \(0, 3.14"),
        ({"lanes": 2}, r"road.procedural.lanes must be an array"),
        ({"speed": 10.0}, r"unknown key 'speed' in \[road.procedural\]"),
    ],
)
def test_bad_config_names_key_and_range(params, message):
    with pytest.raises(ConfigError, match=message):
        make_road_source("procedural", params)


def test_config_defaults_are_valid():
    c = ProceduralRoadConfig()
    assert set(c.block_types) == set(BLOCK_TYPES) and c.lanes == (1, 3)


def test_netconvert_failure_is_one_line(tmp_path):
    nod = tmp_path / "bad.nod.xml"
    edg = tmp_path / "bad.edg.xml"
    nod.write_text('<nodes><node id="a" x="0" y="0"/></nodes>\n')
    edg.write_text('<edges><edge id="e" from="a" to="nowhere" numLanes="1"/></edges>\n')
    with pytest.raises(SimbenchError, match=r"^netconvert failed on bad\.net\.xml: Error") as exc:
        run_netconvert({"node-files": nod, "edge-files": edg}, tmp_path / "bad.net.xml", 0)
    assert "\n" not in str(exc.value) and "nowhere" in str(exc.value)
    assert not (tmp_path / "bad.net.xml").exists()


def test_sumo_traffic_runs_on_the_network(seed7, tmp_path):
    # Teleports after 60 s standing, so that "no teleports" means no jams or broken links (at
    # 30 s, vehicles from the dead-end arms sometimes still wait for a gap in the main road).
    backend = make_traffic_backend("sumo", {"duration_s": 60.0, "time_to_teleport": 60.0})
    scene = backend.simulate(seed7, tmp_path, np.random.default_rng(2))
    tr = scene.tracks
    assert tr.num_steps == 600 and tr.num_agents >= 10
    assert scene.metadata["teleports"] == 0 and scene.metadata["collisions"] == 0
    # Continuous tracks: one valid stretch per agent, no jumps between steps beyond a lane
    # change (SUMO moves a vehicle to the next lane within one step).
    starts = np.diff(tr.valid.astype(np.int8), axis=1, prepend=0) == 1
    assert (starts.sum(axis=1) == 1).all()
    both = tr.valid[:, 1:] & tr.valid[:, :-1]
    step = np.linalg.norm(np.diff(tr.position, axis=1), axis=-1)[both]
    lane_width = seed7.road_map.metadata["lane_width"]
    v_max = np.linalg.norm(tr.velocity, axis=-1).max()
    assert step.max() <= np.hypot(v_max * tr.dt, lane_width) + 0.3
    # Vehicles drive on exactly the mapped geometry.
    xy = tr.position[tr.valid]
    area = seed7.road_map.drivable_area.buffer(0.2)
    assert shapely.contains_xy(area, xy[:, 0], xy[:, 1]).all()
