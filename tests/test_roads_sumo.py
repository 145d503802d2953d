"""SUMO road source: hand-checked tiny networks, netgenerate maps, determinism, bad input,
and how `PatchExtractor` clips the boundary rings these maps have."""

import gzip
from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import box

from simbench.errors import ConfigError, InputFileError
from simbench.roads import (
    BevRange,
    LaneGraph,
    MapClass,
    MapElement,
    PatchExtractor,
    RoadMap,
    make_road_source,
)
from simbench.roads.sumo import SumoRoadConfig, read_net, run_netgenerate

DATA = Path(__file__).parent / "data"
TINY_ROAD = DATA / "tiny_road.net.xml"  # a--b, 100 m, 2 lanes each way, 3.5 m lanes
TINY_CROSS = DATA / "tiny_cross.net.xml"  # 4 arms of 60 m, 1 lane each way, sidewalks


def _by_id(road_map: RoadMap, cls: MapClass) -> dict[str, np.ndarray]:
    return {e.id: e.points for e in road_map.by_class(cls)}


def test_tiny_road_elements_by_hand():
    rm = read_net(TINY_ROAD)
    stats = rm.stats()
    # Lanes of a->b lie right of the node line (y < 0): centres at -5.25 and -1.75.
    centers = _by_id(rm, MapClass.CENTERLINE)
    assert sorted(centers) == ["ab_0", "ab_1", "ba_0", "ba_1"]
    np.testing.assert_allclose(centers["ab_0"], [[0, -5.25], [100, -5.25]])
    np.testing.assert_allclose(centers["ba_1"], [[100, 1.75], [0, 1.75]])
    # Two lane dividers (one per direction) and one direction divider on the node line.
    dividers = _by_id(rm, MapClass.DIVIDER)
    assert stats["divider"]["count"] == 3
    np.testing.assert_allclose(dividers["ab_0|ab_1"], [[0, -3.5], [100, -3.5]])
    np.testing.assert_allclose(dividers["ba_0|ba_1"], [[100, 3.5], [0, 3.5]])
    np.testing.assert_allclose(dividers["ab|ba"], [[0, 0], [100, 0]])
    # One boundary ring: the 100 x 14 m carriageway.
    (ring,) = rm.by_class(MapClass.BOUNDARY)
    assert ring.closed and np.array_equal(ring.points[0], ring.points[-1])
    assert shapely.Polygon(ring.points).symmetric_difference(box(0, -7, 100, 7)).area < 1e-6
    assert ring.length == pytest.approx(228.0, abs=1e-6)
    assert rm.drivable_area.area == pytest.approx(1400.0, abs=1e-6)
    assert stats["ped_crossing"]["count"] == 0
    assert len(rm.lane_graph) == 4
    lane = rm.lane_graph["ab_1"]
    assert lane.width == 3.5 and lane.speed_limit == pytest.approx(13.89) and not lane.internal


def test_tiny_cross_crossings_dividers_and_lane_graph():
    rm = read_net(TINY_CROSS)
    # One crossing per arm: 7 m across the two 3.5 m lanes, 4 m wide, 3.5..7.5 m from the
    # centre, where the 7.5 m junction begins.
    crossings = rm.by_class(MapClass.PED_CROSSING)
    assert len(crossings) == 4
    centres = set()
    for c in crossings:
        poly = shapely.Polygon(c.points)
        assert c.closed and poly.area == pytest.approx(28.0, abs=1e-6)
        centres.add(tuple(np.round(poly.centroid.coords[0], 6) + 0.0))  # + 0.0: no -0.0
    assert centres == {(0.0, 5.5), (5.5, 0.0), (0.0, -5.5), (-5.5, 0.0)}
    # Sidewalks are not lanes: only the direction dividers, on the arm axes, from the junction.
    dividers = _by_id(rm, MapClass.DIVIDER)
    assert sorted(dividers) == ["ce|ec", "cn|nc", "cs|sc", "cw|wc"]
    np.testing.assert_allclose(dividers["ce|ec"], [[7.5, 0], [60, 0]])
    np.testing.assert_allclose(dividers["cs|sc"], [[0, -7.5], [0, -60]])
    # Centrelines: 8 arm lanes + junction-internal lanes (every turn, some split in two).
    lanes = rm.lane_graph.lanes
    assert sum(not ln.internal for ln in lanes) == 8
    assert len(rm.by_class(MapClass.CENTERLINE)) == len(lanes)
    # From the west arm a car reaches east (straight), north (left), south (right) through
    # internal lanes, and never a sidewalk or a turnaround.
    reached, frontier = set(), ["wc_1"]
    while frontier:
        for nxt in rm.lane_graph[frontier.pop()].successors:
            if rm.lane_graph[nxt].internal:
                frontier.append(nxt)
            else:
                reached.add(nxt)
    assert reached == {"ce_1", "cn_1", "cs_1"}
    for ln in lanes:
        for s in ln.successors:
            assert ln.id in rm.lane_graph[s].predecessors
    # The drivable area is the cross without its sidewalks: one ring, no holes.
    area = rm.drivable_area
    assert len(rm.by_class(MapClass.BOUNDARY)) == 1
    assert area.contains(shapely.Point(30, 3.0)) and not area.contains(shapely.Point(30, 4.5))
    assert area.contains(shapely.Point(0, 0)) and area.contains(shapely.Point(0, -55))


def test_left_hand_traffic_and_gzip(tmp_path):
    # The same road driven on the left: lanes mirror, the dividers stay on y = 0 and +-3.5.
    rm = read_net(DATA / "tiny_road_lefthand.net.xml")
    dividers = _by_id(rm, MapClass.DIVIDER)
    np.testing.assert_allclose(dividers["ab|ba"], [[0, 0], [100, 0]])
    np.testing.assert_allclose(dividers["ab_0|ab_1"], [[0, 3.5], [100, 3.5]])
    packed = tmp_path / "tiny_road.net.xml.gz"
    packed.write_bytes(gzip.compress(TINY_ROAD.read_bytes()))
    assert read_net(packed).stats() == read_net(TINY_ROAD).stats()


def test_read_net_metadata_and_source_name():
    rm = read_net(TINY_ROAD, source="procedural", metadata={"seed": 3})
    assert rm.source == "procedural" and rm.metadata == {"seed": 3}
    assert read_net(TINY_ROAD).metadata == {"net_file": "tiny_road.net.xml"}
    again = RoadMap.from_arrays(rm.to_arrays())
    assert again.stats() == rm.stats()


@pytest.mark.parametrize(
    "params",
    [
        {"generator": "grid", "grid_number": 3, "lanes": 2},
        {"generator": "spider", "spider_arm_number": 4, "spider_circle_number": 2},
        {"generator": "random", "rand_iterations": 15},
    ],
)
def test_generators_make_every_class_and_are_deterministic(params, tmp_path):
    source = make_road_source("sumo", params)
    a = source.build(tmp_path / "a", np.random.default_rng(7))
    b = source.build(tmp_path / "b", np.random.default_rng(7))
    stats = a.road_map.stats()
    for name, s in stats.items():
        assert s["count"] > 0 and s["length_m"] > 0, (name, stats)
    assert a.sumo_net_file is not None and a.sumo_net_file.is_file()
    assert a.road_map.metadata["generator"] == params["generator"]
    arr_a, arr_b = a.road_map.to_arrays(), b.road_map.to_arrays()
    assert sorted(arr_a) == sorted(arr_b)
    for key in arr_a:
        assert arr_a[key].tobytes() == arr_b[key].tobytes(), key
    # Every centreline is in the lane graph and lies on the drivable area.
    area = a.road_map.drivable_area.buffer(0.05)
    for el in a.road_map.by_class(MapClass.CENTERLINE):
        assert el.id in a.road_map.lane_graph
        assert area.contains(shapely.LineString(el.points))


def test_random_seed_changes_the_map(tmp_path):
    source = make_road_source("sumo", {"generator": "random", "rand_iterations": 15})
    a = source.build(tmp_path / "a", np.random.default_rng(1)).road_map
    b = source.build(tmp_path / "b", np.random.default_rng(2)).road_map
    assert a.metadata["netgenerate_seed"] != b.metadata["netgenerate_seed"]
    assert a.to_arrays()["map/el_points"].tobytes() != b.to_arrays()["map/el_points"].tobytes()


def test_file_generator_reads_the_given_net(tmp_path):
    build = make_road_source("sumo", {"generator": "file", "net_file": str(TINY_CROSS)}).build(
        tmp_path, np.random.default_rng(0)
    )
    assert build.sumo_net_file == TINY_CROSS
    assert build.road_map.stats()["ped_crossing"]["count"] == 4


def test_bad_files(tmp_path):
    with pytest.raises(InputFileError, match="not found"):
        read_net(tmp_path / "missing.net.xml")
    broken = tmp_path / "broken.net.xml"
    broken.write_text('<net version="1.20"><edge id="a"')
    with pytest.raises(InputFileError, match="malformed XML"):
        read_net(broken)
    no_version = tmp_path / "no_version.net.xml"
    no_version.write_text("<net><edge id='a'/></net>")
    with pytest.raises(InputFileError, match="cannot read"):
        read_net(no_version)
    walk_only = tmp_path / "walk.net.xml"
    walk_only.write_text(
        TINY_ROAD.read_text().replace('speed="13.89"', 'allow="pedestrian" speed="13.89"')
    )
    with pytest.raises(InputFileError, match="no lanes that allow passenger"):
        read_net(walk_only)


@pytest.mark.parametrize(
    ("params", "match"),
    [
        ({"generator": "hexagon"}, "generator"),
        ({"lanes": 5}, "lanes"),
        ({"lane_width": 4.0}, "lane_width"),
        ({"grid_number": 1}, "grid_number"),
        ({"junction_type": "zipper"}, "junction_type"),
        ({"generator": "file"}, "net_file is required"),
        ({"net_file": "x.net.xml"}, "only used"),
        ({"sidewalks": False}, "crossings"),
        ({"generator": "random", "rand_min_distance": 300.0}, "rand_max_distance"),
        ({"spider_arm_number": 2}, "spider_arm_number"),
        ({"rand_bidi_probability": 1.5}, "rand_bidi_probability"),
        ({"grid_lenght": 100.0}, "unknown key"),
        ({"lanes": "two"}, "integer"),
    ],
)
def test_bad_config(params, match):
    with pytest.raises(ConfigError, match=match):
        make_road_source("sumo", params)


def test_netgenerate_failure_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="netgenerate failed"):
        run_netgenerate(SumoRoadConfig(), tmp_path / "no" / "such" / "dir" / "x.net.xml", 1)


# --- PatchExtractor on boundary rings -------------------------------------------------------


def test_patch_clips_boundary_rings_as_lines():
    rm = read_net(TINY_CROSS)
    (ring,) = rm.by_class(MapClass.BOUNDARY)
    outline = shapely.LinearRing(ring.points)
    patch = PatchExtractor(rm, BevRange()).extract(np.array([0.0, 0.0, 0.0]))
    pieces = patch.points[patch.classes == MapClass.BOUNDARY]
    # The ring crosses the 60 x 30 m patch: 4 open corner pieces around the junction, each
    # lying on the true outline (no patch edges added), none closed.
    assert len(pieces) == 4 and not patch.closed[patch.classes == MapClass.BOUNDARY].any()
    dist = shapely.distance(shapely.points(pieces.reshape(-1, 2)), outline)
    assert dist.max() < 1e-6
    # Crossings are areas: clipped as polygons and closed.
    assert patch.closed[patch.classes == MapClass.PED_CROSSING].all()
    assert (patch.classes == MapClass.PED_CROSSING).sum() == 4


def test_patch_keeps_whole_rings_closed_and_joins_the_ring_seam():
    rm = read_net(TINY_ROAD)
    wide = BevRange(x_min=-80.0, x_max=80.0, y_min=-40.0, y_max=40.0)
    patch = PatchExtractor(rm, wide).extract(np.array([50.0, 0.0, 0.0]))
    (k,) = np.flatnonzero(patch.classes == MapClass.BOUNDARY)
    assert patch.closed[k] and np.allclose(patch.points[k, 0], patch.points[k, -1])
    # A ring whose start vertex is inside the patch comes back as one piece, not two.
    ring = MapElement(MapClass.BOUNDARY, [[0, -5], [100, -5], [100, 5], [0, 5]], closed=True)
    road = RoadMap((ring,), LaneGraph(()), box(0, -5, 100, 5), "test")
    patch = PatchExtractor(road).extract(np.array([0.0, 0.0, 0.0]))
    assert len(patch) == 1 and not patch.closed[0]
    np.testing.assert_allclose(sorted([patch.points[0, 0, 0], patch.points[0, -1, 0]]), [30, 30])
    assert patch.points[0, :, 0].min() == pytest.approx(0.0)
