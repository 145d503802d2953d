"""nuScenes adapter: devkit loading of the fixture, MapTR-style elements, 10 Hz tracks, errors."""

from __future__ import annotations

import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import LineString, Point

from simbench.config import load_toml
from simbench.data.generate import generate_dataset
from simbench.data.reader import open_dataset
from simbench.errors import ConfigError, DataError, InputFileError, MissingDependencyError
from simbench.geometry import wrap_angle
from simbench.roads.nuscenes import centerline_chains
from simbench.roads.nuscenes_tables import quaternion_yaw, scene_tokens
from simbench.roads.patch import PatchExtractor
from simbench.roads.source import RoadBuild, make_road_source
from simbench.roads.types import LaneGraph, MapClass, RoadMap
from simbench.scenario import SCENARIO_DIR, load_scenario, scenario_from_dict
from simbench.traffic.nuscenes import (
    NuScenesTrafficBackend,
    finite_difference_velocity,
    upsample_keyframes,
)
from simbench.traffic.scene import AgentType, Scene
from tests.fixtures_nuscenes import (
    BIKE_KEYFRAMES,
    CAR_START,
    CAR_VELOCITY,
    CAR_YAW0,
    CAR_YAW_RATE,
    EGO1_START,
    EGO1_VELOCITY,
    LOCATION,
    ORIGIN,
    PED_KEYFRAMES,
    RIGHT_TURN_RADIUS,
    VERSION,
    token,
    write_nuscenes_fixture,
)

OX, OY = ORIGIN
RNG = np.random.default_rng(0)


@pytest.fixture(scope="module")
def dataroot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("nuscenes", reason="nuscenes-devkit is not installed")
    return write_nuscenes_fixture(tmp_path_factory.mktemp("nuscenes"))


def road(dataroot: Path, **params: object) -> RoadMap:
    params = {"dataroot": str(dataroot), "scene": "scene-0001", **params}
    return make_road_source("nuscenes", params).build(dataroot, RNG).road_map


@pytest.fixture(scope="module")
def full_map(dataroot: Path) -> RoadMap:
    return road(dataroot, margin=500.0)  # the whole invented map lies within 500 m


@pytest.fixture(scope="module")
def scene(dataroot: Path) -> Scene:
    build = make_road_source("nuscenes", {"dataroot": str(dataroot), "scene": 0}).build(
        dataroot, RNG
    )
    return NuScenesTrafficBackend.from_params({}).simulate(build, dataroot, RNG)


def lengths(road_map: RoadMap, cls: MapClass) -> list[float]:
    return sorted(round(e.length, 3) for e in road_map.by_class(cls))


def signed_area(points: np.ndarray) -> float:
    x, y = points[:, 0], points[:, 1]
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


# --- the devkit reads the fixture unchanged -------------------------------------------------------
def test_devkit_loads_fixture(dataroot: Path) -> None:
    import matplotlib
    from nuscenes import NuScenes

    with matplotlib.rc_context():
        from nuscenes.map_expansion.map_api import NuScenesMap

    nusc = NuScenes(version=VERSION, dataroot=str(dataroot), verbose=False)
    assert [s["name"] for s in nusc.scene] == ["scene-0001", "scene-0002"]
    assert (len(nusc.sample), len(nusc.sample_annotation), len(nusc.instance)) == (14, 41, 6)
    first = nusc.get("sample", nusc.scene[0]["first_sample_token"])
    assert set(first["data"]) == {"LIDAR_TOP"}
    assert nusc.get("log", nusc.scene[0]["log_token"])["map_token"] == nusc.map[0]["token"]

    nmap = NuScenesMap(dataroot=str(dataroot), map_name=LOCATION)
    counts = [len(getattr(nmap, layer)) for layer in nmap.non_geometric_layers]
    # drivable_area, road_segment, road_block, lane, ped_crossing, walkway, stop_line,
    # carpark_area, road_divider, lane_divider, traffic_light
    assert counts == [1, 5, 4, 5, 3, 1, 1, 1, 1, 1, 1]
    assert len(nmap.lane_connector) == 3
    c2 = token("lane", "C2")
    arc = np.array(nmap.discretize_lanes([c2], 0.5)[c2])
    r = RIGHT_TURN_RADIUS
    np.testing.assert_allclose(arc[0], [OX + 100, OY - 1.75, 0.0], atol=1e-9)
    np.testing.assert_allclose(arc[-1], [OX + 100 + r, OY - 10, -math.pi / 2], atol=1e-9)
    centre = np.array([OX + 100, OY - 10])
    np.testing.assert_allclose(np.linalg.norm(arc[:, :2] - centre, axis=1), r, atol=1e-9)
    assert nmap.get_outgoing_lane_ids(token("lane", "E1")) == [token("lane", "C1"), c2]
    assert nmap.layers_on_point(OX + 93, OY)["ped_crossing"] != ""


def test_scene_tokens(dataroot: Path) -> None:
    assert scene_tokens(dataroot, VERSION) == [
        token("scene", "scene-0001"),
        token("scene", "scene-0002"),
    ]


# --- map elements ---------------------------------------------------------------------------------
def test_element_counts_and_lengths(full_map: RoadMap) -> None:
    stats = full_map.stats()
    assert {k: v["count"] for k, v in stats.items()} == {
        "divider": 2,
        "ped_crossing": 2,
        "boundary": 3,
        "centerline": 4,
    }
    assert lengths(full_map, MapClass.DIVIDER) == [80.0, 100.0]
    # P1 and P2 overlap and merge into one 6 m x 7 m crossing; P3 is 3.5 m x 4 m.
    assert lengths(full_map, MapClass.PED_CROSSING) == [15.0, 26.0]
    # Road outline: 567 m; the ring's exterior 160 m and its hole 80 m.
    assert lengths(full_map, MapClass.BOUNDARY) == [80.0, 160.0, 567.0]
    arc = 70.0 + math.pi / 2 * RIGHT_TURN_RADIUS
    np.testing.assert_allclose(
        lengths(full_map, MapClass.CENTERLINE), [arc, 100.0, 100.0, 200.0], atol=5e-3
    )
    assert full_map.source == "nuscenes"
    assert full_map.drivable_area.area == pytest.approx(1775.0 + 1200.0)


def test_element_coordinates_and_orientation(full_map: RoadMap) -> None:
    (merged,) = [e for e in full_map.by_class(MapClass.PED_CROSSING) if "+" in e.id]
    assert merged.closed
    assert sorted(merged.id.split("+")) == sorted(
        [token("ped_crossing", "P1"), token("ped_crossing", "P2")]
    )
    lo, hi = merged.points.min(0), merged.points.max(0)
    np.testing.assert_allclose([*lo, *hi], [OX + 90, OY - 3.5, OX + 96, OY + 3.5])
    assert signed_area(merged.points) > 0  # MapTR: crossings counter-clockwise

    bounds = {e.id: e for e in full_map.by_class(MapClass.BOUNDARY)}
    assert not any(e.closed for e in bounds.values())
    ring_ext = next(e for k, e in bounds.items() if k.endswith("exterior") and e.length < 200)
    hole = next(e for k, e in bounds.items() if "interior" in k)
    assert signed_area(ring_ext.points) == pytest.approx(-1600.0)  # exterior clockwise
    assert signed_area(hole.points) == pytest.approx(400.0)  # interior counter-clockwise
    np.testing.assert_allclose(hole.points.min(0), [OX + 50, OY + 30])

    road_div = next(
        e for e in full_map.by_class(MapClass.DIVIDER) if e.id == token("road_divider", 0)
    )
    np.testing.assert_allclose(road_div.points, [[OX, OY], [OX + 50, OY], [OX + 100, OY]])

    # Centerline chains: E1 forks, so it ends there; C1+E2, C2+S1 and W2+CW+W1 are joined.
    chains = {e.id: e for e in full_map.by_class(MapClass.CENTERLINE)}
    lane = {n: token("lane", n) for n in ("E1", "E2", "C1", "C2", "S1", "W1", "W2", "CW")}
    assert set(chains) == {
        lane["E1"],
        f"{lane['C1']}+{lane['E2']}",
        f"{lane['C2']}+{lane['S1']}",
        f"{lane['W2']}+{lane['CW']}+{lane['W1']}",
    }
    south = chains[f"{lane['C2']}+{lane['S1']}"].points
    np.testing.assert_allclose(south[0], [OX + 100, OY - 1.75])
    np.testing.assert_allclose(south[-1], [OX + 100 + RIGHT_TURN_RADIUS, OY - 80])
    west = chains[f"{lane['W2']}+{lane['CW']}+{lane['W1']}"].points
    np.testing.assert_allclose(west[[0, -1]], [[OX + 200, OY + 1.75], [OX, OY + 1.75]])


def test_lane_graph(full_map: RoadMap) -> None:
    graph: LaneGraph = full_map.lane_graph
    assert len(graph) == 8
    e1 = graph[token("lane", "E1")]
    assert set(e1.successors) == {token("lane", "C1"), token("lane", "C2")}
    assert not e1.internal and graph[token("lane", "C2")].internal
    assert e1.width == pytest.approx(3.5)
    assert graph[token("lane", "C2")].width == pytest.approx(3.5, abs=0.05)
    assert e1.length == pytest.approx(100.0)


def test_margin_clips_to_ego_trajectory(dataroot: Path) -> None:
    margin = 29.0
    rm = road(dataroot, margin=margin)
    x0, y0 = OX + EGO1_START[0], OY + EGO1_START[1]
    ego = LineString([(x0, y0), (x0 + 40.0, y0)])  # 9 keyframes at 10 m/s
    for e in rm.elements:
        far = max(ego.distance(Point(p)) for p in e.points)
        assert far <= margin + 1e-6, e.id
    # The road divider (y = 0) is cut where the region's end cap (a circle around the last
    # ego pose, drawn with chords that sag at most r (1 - cos(pi / 64)) = 3.5 cm) crosses it.
    (div,) = rm.by_class(MapClass.DIVIDER)
    cut = 60.0 + math.sqrt(margin**2 - 1.75**2)
    np.testing.assert_allclose(div.points[0], [OX, OY])
    np.testing.assert_allclose(div.points[-1], [OX + cut, OY], atol=0.04)
    assert rm.by_class(MapClass.PED_CROSSING) == []  # the crossings at x >= 90 are outside
    assert rm.stats()["centerline"]["count"] == 2  # E1 and the westbound chain
    assert rm.metadata["nuscenes"]["scene_name"] == "scene-0001"


def test_patch_from_nuscenes_map(full_map: RoadMap) -> None:
    patch = PatchExtractor(full_map).extract(np.array([OX + 60, OY - 1.75, 0.0]))
    counts = np.bincount(patch.classes, minlength=4).tolist()
    assert counts == [1, 0, 2, 2]  # divider, ped_crossing, boundary (y = +-3.5), centerlines
    assert np.abs(patch.points[..., 0]).max() <= 30 + 1e-9


# --- scene selection ------------------------------------------------------------------------------
def test_scene_selection(dataroot: Path) -> None:
    def name(rng: np.random.Generator = RNG, **params: object) -> str:
        src = make_road_source("nuscenes", {"dataroot": str(dataroot), **params})
        return src.build(dataroot, rng).road_map.metadata["nuscenes"]["scene_name"]

    assert name(scene=1) == "scene-0002"
    assert name(scene=token("scene", "scene-0002")) == "scene-0002"
    assert name(scenes=["scene-0002"]) == "scene-0002"
    drawn = [name(rng=np.random.default_rng(seed)) for seed in range(8)]
    assert set(drawn) == {"scene-0001", "scene-0002"}
    assert drawn == [name(rng=np.random.default_rng(seed)) for seed in range(8)]


# --- tracks ---------------------------------------------------------------------------------------
def test_scene_tracks_match_analytic_motion(scene: Scene) -> None:
    tr = scene.tracks
    assert tr.dt == 0.1 and tr.num_steps == 41  # 9 keyframes at 2 Hz -> 41 steps at 10 Hz
    assert tr.ids[0] == "ego" and scene.ego_index == 0
    t = 0.1 * np.arange(41)
    np.testing.assert_allclose(scene.metadata["timestamps_s"], t, atol=1e-9)

    ego_xy = np.array([OX, OY]) + np.array(EGO1_START) + t[:, None] * np.array(EGO1_VELOCITY)
    np.testing.assert_allclose(tr.position[0], ego_xy, atol=1e-9)  # keyframe sweeps only
    np.testing.assert_allclose(tr.velocity[0], np.tile(EGO1_VELOCITY, (41, 1)), atol=1e-9)

    types = dict(zip(tr.ids, tr.agent_type.tolist()))
    # car, truck, pedestrian, cyclist and the ego; the traffic cone is not an agent
    assert sorted(types.values()) == [0, 0, 0, AgentType.PEDESTRIAN, AgentType.CYCLIST]
    car = tr.ids.index(token("instance", "scene-0001", "car"))
    assert tr.valid[car].all()
    want = np.array([OX, OY]) + np.array(CAR_START) + t[:, None] * np.array(CAR_VELOCITY)
    np.testing.assert_allclose(tr.position[car], want, atol=1e-9)
    np.testing.assert_allclose(tr.velocity[car], np.tile(CAR_VELOCITY, (41, 1)), atol=1e-9)
    yaw = CAR_YAW0 + CAR_YAW_RATE * t  # crosses +pi at t = 1 s
    np.testing.assert_allclose(wrap_angle(tr.heading[car] - yaw), 0.0, atol=1e-9)
    assert tr.heading[car, 5] > 3.0 and tr.heading[car, 15] < -3.0
    assert np.all((tr.heading[car] >= -math.pi) & (tr.heading[car] < math.pi))
    np.testing.assert_allclose(tr.size[car], [4.5, 1.9])  # (length, width) from wlh


def test_tracks_validity(scene: Scene) -> None:
    tr = scene.tracks
    ped = tr.ids.index(token("instance", "scene-0001", "ped"))
    assert np.flatnonzero(tr.valid[ped]).tolist() == list(
        range(5 * PED_KEYFRAMES[0], 5 * PED_KEYFRAMES[1] + 1)
    )
    assert np.all(tr.position[ped][~tr.valid[ped]] == 0.0)
    np.testing.assert_allclose(tr.velocity[ped][tr.valid[ped]], [[0.0, 1.0]] * 21, atol=1e-9)
    bike = tr.ids.index(token("instance", "scene-0001", "bike"))
    # Annotated at keyframes 0, 1, 3, 4: not between 1 and 3.
    assert BIKE_KEYFRAMES == (0, 1, 3, 4)
    assert np.flatnonzero(tr.valid[bike]).tolist() == [*range(0, 6), *range(15, 21)]
    np.testing.assert_allclose(tr.velocity[bike][tr.valid[bike]], [[4.0, 0.0]] * 12, atol=1e-9)


def test_scene_roundtrip(scene: Scene, tmp_path: Path) -> None:
    scene.save(tmp_path / "s.npz")
    back = Scene.load(tmp_path / "s.npz")
    np.testing.assert_array_equal(back.tracks.position, scene.tracks.position)
    assert back.metadata["scene_name"] == "scene-0001"
    assert back.road_map.stats() == scene.road_map.stats()


# --- the scenario file and the data API -----------------------------------------------------------
def test_scenario_file() -> None:
    sc = load_scenario("nuscenes")
    assert (sc.road.source, sc.traffic.backend) == ("nuscenes", "nuscenes")
    assert sc.noise == load_scenario("correlated").noise  # the same corruptor
    src = make_road_source("nuscenes", sc.road.params)
    assert (src.config.version, src.config.margin) == ("v1.0-mini", 50.0)


def test_dataset_through_data_api(dataroot: Path, tmp_path: Path) -> None:
    data = load_toml(SCENARIO_DIR / "nuscenes.toml")
    data["road"]["nuscenes"].update(dataroot=str(dataroot), scenes=["scene-0001"])
    data["dataset"].update(scenes=2, history_s=1.0, future_s=1.0, scenes_per_shard=2)
    report = generate_dataset(scenario_from_dict(data), tmp_path / "ds", progress=False)
    assert report.manifest["totals"]["scenes"] == 2
    ds = open_dataset(tmp_path / "ds", verify=True)
    # 41 steps, 10 of history and 10 of future: keyframes at steps 10, 15, ..., 30.
    assert len(ds) == 10 and [ds[i].step for i in range(5)] == [10, 15, 20, 25, 30]
    kf = ds[2]  # t = 2 s: the patch spans x in [10, 70], clear of the road's dead end at x = 0
    ego = [OX + EGO1_START[0] + EGO1_VELOCITY[0] * 2.0, OY + EGO1_START[1], 0.0]
    np.testing.assert_allclose(kf.ego_pose, ego, atol=1e-9)
    assert np.bincount(kf.gt_classes, minlength=4).tolist() == [1, 0, 2, 2]
    assert kf.obs_points.shape[1:] == (20, 2)


# --- pure helpers (no devkit needed) --------------------------------------------------------------
def test_upsample_irregular_keyframes_and_heading_wrap() -> None:
    times = np.array([0.0, 0.45, 1.0])  # nuScenes keyframes are only roughly 0.5 s apart
    v = np.array([3.0, -2.0])
    xy = (np.array([5.0, 1.0]) + times[:, None] * v)[None]
    yaw = np.array([[3.0, -3.0, -2.9]])  # 3.0 -> -3.0 is +0.283 rad through +-pi
    fine_t, fxy, fyaw, valid = upsample_keyframes(times, xy, yaw, np.ones((1, 3), bool))
    assert fine_t.shape == (11,) and valid.all()
    np.testing.assert_allclose(fine_t[[0, 5, 10]], times)
    np.testing.assert_allclose(fxy[0], np.array([5.0, 1.0]) + fine_t[:, None] * v, atol=1e-12)
    step = 2 * math.pi - 6.0
    want = wrap_angle(3.0 + step * np.arange(6) / 5)
    np.testing.assert_allclose(fyaw[0, :6], want, atol=1e-12)
    assert np.all(np.abs(np.diff(np.unwrap(fyaw[0, :6]))) < 0.06)  # never the long way round
    vel = finite_difference_velocity(fine_t, fxy, valid)
    np.testing.assert_allclose(vel[0], np.tile(v, (11, 1)), atol=1e-9)


def test_finite_difference_edges() -> None:
    times = 0.1 * np.arange(4)
    xy = np.array([[[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [0.0, 0.0]]])
    valid = np.array([[True, True, True, False]])
    vel = finite_difference_velocity(times, xy, valid)
    np.testing.assert_allclose(vel[0, :, 0], [10.0, 15.0, 20.0, 0.0])  # fwd, central, back
    lone = finite_difference_velocity(times, xy, np.array([[False, True, False, False]]))
    assert not lone.any()


def test_quaternion_yaw() -> None:
    yaw = np.array([-3.0, -0.5, 0.0, 1.0, 3.1])
    q = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
    np.testing.assert_allclose(quaternion_yaw(q), yaw, atol=1e-12)


def test_centerline_chains() -> None:
    succ = {"a": ["b", "c"], "b": ["d"], "c": [], "d": [], "x": ["y"], "y": ["x"]}
    pred = {"a": [], "b": ["a"], "c": ["a"], "d": ["b"], "x": ["y"], "y": ["x"]}
    chains = centerline_chains(["a", "b", "c", "d", "x", "y"], succ, pred)
    assert chains == [["a"], ["b", "d"], ["c"], ["x", "y"]]  # the x-y cycle is one chain
    merge = centerline_chains(["p", "q", "r"], {"p": ["r"], "q": ["r"]}, {"r": ["p", "q"]})
    assert merge == [["p"], ["q"], ["r"]]


# --- bad input ------------------------------------------------------------------------------------
def one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_bad_config() -> None:
    with pytest.raises(ConfigError) as exc:
        make_road_source("nuscenes", {})
    assert "dataroot is not set" in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        make_road_source("nuscenes", {"dataroot": "/x", "scene": "a", "scenes": ["b"]})
    assert "not both" in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        make_road_source("nuscenes", {"dataroot": "/x", "margin": -1.0})
    assert "road.nuscenes.margin" in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        make_road_source("nuscenes", {"dataroot": "/x", "sceen": 1})
    assert "'sceen'" in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        NuScenesTrafficBackend.from_params({"agent_types": ["vehicle", "animal"]})
    assert "agent_types[1]" in one_line(exc)


def test_missing_dataroot(tmp_path: Path) -> None:
    src = make_road_source("nuscenes", {"dataroot": str(tmp_path / "nope")})
    with pytest.raises(InputFileError) as exc:
        src.build(tmp_path, RNG)
    assert "nuScenes dataroot not found" in one_line(exc)


def test_wrong_version(dataroot: Path) -> None:
    src = make_road_source("nuscenes", {"dataroot": str(dataroot), "version": "v1.0-mnii"})
    with pytest.raises(DataError) as exc:
        src.build(dataroot, RNG)
    msg = one_line(exc)
    assert "'v1.0-mnii' not found" in msg and "found: v1.0-mini" in msg


def test_unknown_scene(dataroot: Path) -> None:
    for scene, text in [
        ("scene-9999", "'scene-9999' not found in v1.0-mini"),
        ("0" * 32, "not found in v1.0-mini"),
        (7, "index 7 is out of range"),
    ]:
        with pytest.raises(ConfigError) as exc:
            road(dataroot, scene=scene)
        assert text in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        road(dataroot, scene=None, scenes=["scene-0001", "typo"])
    assert "'typo' not found" in one_line(exc)


def test_missing_map_expansion(dataroot: Path, tmp_path: Path) -> None:
    root = tmp_path / "nomap"
    shutil.copytree(dataroot, root)
    (root / "maps" / "expansion" / f"{LOCATION}.json").unlink()
    with pytest.raises(DataError) as exc:
        road(root)
    msg = one_line(exc)
    assert "map expansion not found" in msg and "unzip it into" in msg


def test_broken_tables(dataroot: Path, tmp_path: Path) -> None:
    root = tmp_path / "broken"
    shutil.copytree(dataroot, root)
    (root / VERSION / "sample.json").unlink()
    with pytest.raises(DataError) as exc:
        road(root)
    assert "cannot load nuScenes v1.0-mini" in one_line(exc)


def test_traffic_needs_nuscenes_road(full_map: RoadMap) -> None:
    other = RoadBuild(full_map.replace(source="procedural", metadata={}))
    with pytest.raises(ConfigError) as exc:
        NuScenesTrafficBackend.from_params({}).simulate(other, Path("."), RNG)
    assert "needs road source 'nuscenes'" in one_line(exc)


def test_missing_devkit_message(monkeypatch: pytest.MonkeyPatch) -> None:
    import simbench.roads.nuscenes_tables as nus

    monkeypatch.setitem(sys.modules, "nuscenes.map_expansion.map_api", None)
    with pytest.raises(MissingDependencyError) as exc:
        nus.devkit()
    assert "pip install --no-deps nuscenes-devkit" in one_line(exc)


def test_devkit_import_keeps_matplotlib_style(dataroot: Path) -> None:
    code = (
        "import sys, matplotlib, matplotlib.pyplot\n"
        "before = dict(matplotlib.rcParams)\n"
        "from simbench.roads.nuscenes_tables import devkit; devkit()\n"
        "assert 'nuscenes.map_expansion.map_api' in sys.modules\n"
        "print(dict(matplotlib.rcParams) == before)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
