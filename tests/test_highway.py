"""highway-env road source and traffic backend, on real highway-env environments."""

from __future__ import annotations

import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import shapely

pytest.importorskip("highway_env")

from simbench.errors import ConfigError, MissingDependencyError
from simbench.roads.highway import (
    HighwayRoadSource,
    make_highway_env,
    to_world_xy,
)
from simbench.roads.source import RoadBuild, make_road_source
from simbench.roads.types import MapClass, RoadMap
from simbench.traffic.backend import make_traffic_backend
from simbench.traffic.scene import Scene

ENVS = ("roundabout-v0", "highway-v0", "merge-v0", "intersection-v0", "racetrack-v0")


@cache
def build(env: str, seed: int = 0, **env_config: int) -> RoadBuild:
    source = make_road_source("highway", {"env": env, "env_config": env_config})
    return source.build(Path("."), np.random.default_rng(seed))


def counts(road_map: RoadMap) -> dict[str, int]:
    return {name: int(v["count"]) for name, v in road_map.stats().items()}


def follow_first_successors(road_map: RoadMap, start: str, steps: int) -> list[str]:
    path = [start]
    for _ in range(steps):
        path.append(road_map.lane_graph[path[-1]].successors[0])
    return path


# --- road source --------------------------------------------------------------------------


def test_highway_v0_hand_checked() -> None:
    b = build("highway-v0", lanes_count=4)
    m = b.road_map
    assert b.highway_env_id == "highway-v0"
    assert counts(m) == {"divider": 3, "ped_crossing": 0, "boundary": 2, "centerline": 4}
    # highway-env puts lane i at its y = 4 i (default width 4 m); mirrored to y = -4 i.
    center_y = sorted(float(e.points[:, 1].mean()) for e in m.by_class(MapClass.CENTERLINE))
    assert center_y == pytest.approx([-12.0, -8.0, -4.0, 0.0])
    divider_y = sorted(float(e.points[:, 1].mean()) for e in m.by_class(MapClass.DIVIDER))
    assert divider_y == pytest.approx([-10.0, -6.0, -2.0])
    boundary_y = sorted(float(e.points[:, 1].mean()) for e in m.by_class(MapClass.BOUNDARY))
    assert boundary_y == pytest.approx([-14.0, 2.0])
    for e in m.elements:  # all straight and horizontal
        assert np.ptp(e.points[:, 1]) == pytest.approx(0.0, abs=1e-9)
    assert [lane.width for lane in m.lane_graph.lanes] == pytest.approx([4.0] * 4)
    # The 10 km lanes are cut at max_lane_length_m (2 km by default).
    assert m.lane_graph["0:1:0"].length == pytest.approx(2000.0)
    assert m.drivable_area.area == pytest.approx(2000.0 * 16.0, rel=1e-6)
    assert len(m.metadata["truncated_lanes"]) == 4
    assert all(not lane.successors for lane in m.lane_graph.lanes)


@pytest.mark.parametrize("env", ENVS)
def test_maps_have_all_classes_and_a_consistent_lane_graph(env: str) -> None:
    m = build(env).road_map
    c = counts(m)
    assert c["divider"] > 0 and c["boundary"] > 0
    assert c["centerline"] == len(m.lane_graph) > 0
    assert c["ped_crossing"] == 0  # highway-env has no pedestrian crossings
    graph = m.lane_graph
    for lane in graph.lanes:
        for succ in lane.successors:
            assert lane.id in graph[succ].predecessors
        for pred in lane.predecessors:
            assert lane.id in graph[pred].successors
    # Boundaries lie on the outline of the drivable area; dividers inside it.
    outline = m.drivable_area.boundary
    for e in m.by_class(MapClass.BOUNDARY):
        assert shapely.distance(outline, shapely.points(e.points)).max() < 0.1
    inner = m.drivable_area.buffer(-1.0)
    for e in m.by_class(MapClass.DIVIDER):
        mid = e.points[1:-1] if len(e.points) > 2 else e.points.mean(0, keepdims=True)
        assert shapely.contains_xy(inner, mid[:, 0], mid[:, 1]).all()
    for lane in graph.lanes:
        pts = lane.centerline
        assert shapely.contains_xy(m.drivable_area.buffer(1e-6), pts[:, 0], pts[:, 1]).all()


@pytest.mark.parametrize("env", ENVS)
def test_points_of_a_sampled_centerline_have_zero_lateral_offset(env: str) -> None:
    m = build(env).road_map
    for lane in m.lane_graph.lanes:
        s = np.linspace(0.0, lane.length, 7)
        got_s, got_r = lane.local_coordinates(lane.position(s))
        assert np.abs(got_r).max() < 1e-6
        assert got_s == pytest.approx(s, abs=1e-6)


def test_lane_coordinates_match_highway_env_with_mirrored_lateral_axis() -> None:
    env = make_highway_env("roundabout-v0", {})
    env.reset(seed=0)
    m = build("roundabout-v0").road_map
    # Circular and straight lanes: highway-env's s is the arclength, as simbench's (its
    # SineLane measures s along the chord instead).
    for index in [("se", "ex", 1), ("ex", "ee", 0), ("ser", "ses", 0)]:
        he_lane = env.unwrapped.road.network.get_lane(index)
        lane = m.lane_graph[":".join(map(str, index))]
        s, r = 0.4 * he_lane.length, 1.0
        got_s, got_r = lane.local_coordinates(to_world_xy(he_lane.position(s, r)))
        assert got_s == pytest.approx(s, abs=0.01)
        assert got_r == pytest.approx(-r, abs=0.01)  # highway-env's lateral points right
    env.close()


def test_roundabout_ring_is_a_loop_and_the_island_a_closed_boundary() -> None:
    m = build("roundabout-v0").road_map
    ring = ["se", "ex", "ee", "nx", "ne", "wx", "we", "sx"]
    for i in (0, 1):
        lane = m.lane_graph[f"se:ex:{i}"]
        loop = [lane.id]
        for _ in range(len(ring)):
            ring_succ = [s for s in m.lane_graph[loop[-1]].successors if s.split(":")[1] in ring]
            loop.append(ring_succ[0])
        assert loop[-1] == lane.id
    # every exit is reachable from the outer ring lane
    assert "ex:exs:0" in m.lane_graph["se:ex:1"].successors
    closed = [e for e in m.by_class(MapClass.BOUNDARY) if e.closed]
    island = max(closed, key=lambda e: e.length)
    # highway-env's inner ring lane has radius 20 m and width 4 m: island radius 18 m.
    assert np.linalg.norm(island.points, axis=1) == pytest.approx(18.0, abs=0.01)
    # Counter-clockwise circulation (right-hand traffic once mirrored): the heading of the
    # ring lane turns left.
    center = m.lane_graph["se:ex:0"].centerline
    d = np.diff(center, axis=0)
    assert (d[:-1, 0] * d[1:, 1] - d[:-1, 1] * d[1:, 0] > 0).all()


def test_racetrack_is_a_loop_with_two_closed_boundaries() -> None:
    m = build("racetrack-v0").road_map
    path = follow_first_successors(m, "a:b:0", 9)
    assert path[-1] == "a:b:0" and len(set(path[:-1])) == 9
    boundaries = m.by_class(MapClass.BOUNDARY)
    assert len(boundaries) == 2 and all(e.closed for e in boundaries)
    assert [lane.width for lane in m.lane_graph.lanes] == pytest.approx([5.0] * 18)


def test_merge_lane_joins_the_highway() -> None:
    m = build("merge-v0").road_map
    assert m.lane_graph["j:k:0"].successors == ("k:b:0",)
    assert m.lane_graph["k:b:0"].successors == ("b:c:2",)
    # The merge lane ends; highway-env lets its vehicles continue on the nearest lane.
    assert m.lane_graph["b:c:2"].successors == ("c:d:1",)
    assert set(m.lane_graph["c:d:1"].predecessors) == {"b:c:1", "b:c:2"}


def test_intersection_dividers_stop_at_the_junction() -> None:
    m = build("intersection-v0").road_map
    # Each approach lane turns left, goes straight or turns right.
    for k in range(4):
        assert len(m.lane_graph[f"o{k}:ir{k}:0"].successors) == 3
    dividers = m.by_class(MapClass.DIVIDER)
    assert len(dividers) == 4
    for e in dividers:  # the junction is the square |x|, |y| < 11 m
        inside = (np.abs(e.points) < 10.9).all(axis=1)
        assert not inside.any()
    # The four curb corners are boundaries, each one piece.
    assert len(m.by_class(MapClass.BOUNDARY)) == 4


def test_same_rng_gives_the_same_map_and_it_round_trips(tmp_path: Path) -> None:
    a = build("roundabout-v0", seed=3).road_map
    src = make_road_source("highway", {"env": "roundabout-v0"})
    b = src.build(tmp_path, np.random.default_rng(3)).road_map
    a.save(tmp_path / "a.npz")
    b.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    loaded = RoadMap.load(tmp_path / "a.npz")
    assert counts(loaded) == counts(a)
    assert loaded.lane_graph["se:ex:0"].successors == a.lane_graph["se:ex:0"].successors


def test_bad_road_config() -> None:
    with pytest.raises(ConfigError, match=r"not a highway-env environment.*highway-v0"):
        make_road_source("highway", {"env": "highwya-v0"})
    with pytest.raises(ConfigError, match=r"unknown key 'lanes_cnt'.*lanes_count"):
        make_road_source("highway", {"env": "highway-v0", "env_config": {"lanes_cnt": 3}})
    with pytest.raises(ConfigError, match="unknown key 'lanes_count'"):
        make_road_source("highway", {"env": "merge-v0", "env_config": {"lanes_count": 3}})
    with pytest.raises(ConfigError, match="max_lane_length_m"):
        make_road_source("highway", {"max_lane_length_m": 0.0})
    with pytest.raises(ConfigError, match="unknown key 'lanes'"):
        make_road_source("highway", {"lanes": 3})


def test_missing_highway_env_is_a_one_line_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "highway_env", None)
    with pytest.raises(MissingDependencyError, match=r"pip install simbench\[highway\]"):
        HighwayRoadSource.from_params({"env": "highway-v0"})


# --- traffic backend ----------------------------------------------------------------------


def simulate(b: RoadBuild, seed: int, **params: object) -> Scene:
    return make_traffic_backend("highway", params).simulate(
        b, Path("."), np.random.default_rng(seed)
    )


def test_highway_traffic_scene() -> None:
    b = build("highway-fast-v0", vehicles_count=8)
    scene = simulate(b, 0, duration_s=3.0)
    tr = scene.tracks
    assert tr.num_agents == 9 and tr.num_steps == 30 and tr.dt == pytest.approx(0.1)
    assert scene.ego_index == 0 and tr.ids[0] == "ego" and tr.valid.all()
    assert tr.size == pytest.approx(np.tile([5.0, 2.0], (9, 1)))
    # Continuous tracks: no step longer than the speed allows.
    step = np.linalg.norm(np.diff(tr.position, axis=1), axis=-1)
    speed = np.linalg.norm(tr.velocity, axis=-1)
    assert (step <= np.maximum(speed[:, 1:], speed[:, :-1]) * tr.dt + 0.05).all()
    assert speed.min() > 10.0  # highway speeds
    # Every vehicle drives on the mapped road, along the lanes (world frame = map frame).
    area = scene.road_map.drivable_area
    pts = tr.position.reshape(-1, 2)
    assert shapely.contains_xy(area, pts[:, 0], pts[:, 1]).all()
    assert np.abs(np.cos(tr.heading)).min() > 0.9
    assert scene.metadata["crashed_vehicles"] >= 0 and scene.metadata["env"] == "highway-fast-v0"


def test_intersection_traffic_spawns_vehicles_and_tracks_stay_continuous() -> None:
    scene = simulate(build("intersection-v0"), 1, duration_s=4.0, warmup_s=1.0)
    tr = scene.tracks
    assert tr.num_agents >= 5
    assert tr.valid[0].all()  # the ego is kept
    appear = (~tr.valid[:, :-1] & tr.valid[:, 1:]).any()
    leave = (tr.valid[:, :-1] & ~tr.valid[:, 1:]).any()
    assert appear or leave
    both = tr.valid[:, :-1] & tr.valid[:, 1:]
    step = np.linalg.norm(np.diff(tr.position, axis=1), axis=-1)
    speed = np.linalg.norm(tr.velocity, axis=-1)
    bound = np.maximum(speed[:, 1:], speed[:, :-1]) * tr.dt + 0.05
    assert (step[both] <= bound[both]).all()
    assert (tr.position[~tr.valid] == 0).all()
    # The ego starts on a lane of the map.
    start = tr.position[0, 0]
    lane = scene.road_map.lane_graph.nearest_lane(start, float(tr.heading[0, 0]))
    assert abs(float(lane.local_coordinates(start)[1])) < 0.5


def test_traffic_is_deterministic(tmp_path: Path) -> None:
    b = build("roundabout-v0")
    simulate(b, 7, duration_s=2.0).save(tmp_path / "a.npz")
    simulate(b, 7, duration_s=2.0).save(tmp_path / "b.npz")
    simulate(b, 8, duration_s=2.0).save(tmp_path / "c.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    assert (tmp_path / "a.npz").read_bytes() != (tmp_path / "c.npz").read_bytes()
    loaded = Scene.load(tmp_path / "a.npz")
    assert loaded.tracks.num_steps == 20 and loaded.metadata["backend"] == "highway"


def test_bad_traffic_config() -> None:
    b = build("highway-v0", lanes_count=4)
    with pytest.raises(ConfigError, match="unknown key 'vehicle_count'"):
        simulate(b, 0, env_config={"vehicle_count": 3})
    with pytest.raises(ConfigError, match="changes the road"):
        simulate(b, 0, duration_s=1.0, env_config={"lanes_count": 3})
    with pytest.raises(ConfigError, match="simulation_frequency is set by the backend"):
        simulate(b, 0, env_config={"simulation_frequency": 15})
    with pytest.raises(ConfigError, match="duration_s"):
        simulate(b, 0, duration_s=0.0)
    with pytest.raises(ConfigError, match="needs a road from the 'highway' road source"):
        simulate(RoadBuild(b.road_map), 0)
