"""Road maps of real-city style networks (issue 15), on the self-built nets of
tests/sumo_nets.py: lanes with gaps between them, caching of file networks, crops."""

import shutil
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import pytest
import shapely

from simbench.cli import main
from simbench.data.generate import generate_dataset, plan_shards, run_shard_job
from simbench.data.manifest import fingerprint
from simbench.data.pipeline import ScenePipeline
from simbench.data.shard import file_sha256
from simbench.errors import DataError
from simbench.roads import MapClass, make_road_source, sumo
from simbench.roads.sumo import read_net
from simbench.scenario import load_scenario
from tests.sumo_nets import (
    LANE_WIDTH_M,
    OLD_LANE_WIDTH_M,
    build_plain,
    cached_net,
    narrow_lanes,
)
from tests.test_data_sources import PLUGIN

REPO = Path(__file__).resolve().parent.parent


def _counts(road_map) -> dict[str, int]:
    return {name: s["count"] for name, s in road_map.stats().items()}


def _assert_dividers_on_the_road(road_map) -> None:
    """Dividers lie in the gaps between lanes: a gap left open shows as a divider off the
    drivable area (up to the 0.01 m rounding of the lane ends)."""
    area = road_map.drivable_area.buffer(0.01)
    for el in road_map.by_class(MapClass.DIVIDER):
        assert area.contains(shapely.LineString(el.points)), el.id


def test_lane_gaps_leave_no_boundary_inside_a_carriageway(tmp_path_factory):
    plain = read_net(cached_net("plain", tmp_path_factory))
    gaps = read_net(cached_net("lane_gaps", tmp_path_factory))
    assert _counts(gaps) == _counts(plain)
    # One ring around the whole junction, no holes: no sliver between lanes.
    assert len(gaps.by_class(MapClass.BOUNDARY)) == 1
    assert shapely.get_num_interior_rings(gaps.drivable_area) == 0
    # The area is the gapless one less the 0.05 m that each outer lane border moved in.
    outer = plain.drivable_area.difference(gaps.drivable_area)
    assert gaps.drivable_area.difference(plain.drivable_area).area < 0.5
    assert outer.area == pytest.approx(0.05 * plain.drivable_area.exterior.length, rel=0.15)
    _assert_dividers_on_the_road(gaps)


@pytest.mark.parametrize("width", [3.25, 3.1, 3.05])
def test_gaps_up_to_the_divider_tolerance_are_closed(width, tmp_path):
    plain = build_plain(tmp_path)
    road_map = read_net(narrow_lanes(plain, tmp_path / "narrow.net.xml", width))
    assert _counts(road_map) == _counts(read_net(plain))
    assert len(shapely.get_parts(road_map.drivable_area)) == 1
    assert road_map.drivable_area.contains(shapely.Point(-40.0, 0.0))
    _assert_dividers_on_the_road(road_map)
    assert shapely.get_num_interior_rings(road_map.drivable_area) == 0


def test_lane_gaps_are_closed_on_left_hand_nets_too(tmp_path, tmp_path_factory):
    lefthand = cached_net("lefthand", tmp_path_factory)
    gaps = read_net(narrow_lanes(lefthand, tmp_path / "gaps.net.xml", OLD_LANE_WIDTH_M))
    assert _counts(gaps) == _counts(read_net(lefthand))
    assert shapely.get_num_interior_rings(gaps.drivable_area) == 0
    assert gaps.drivable_area.contains(shapely.Point(-40.0, 0.0))
    _assert_dividers_on_the_road(gaps)


def test_a_median_wider_than_the_tolerance_stays_outlined(tmp_path):
    # 0.6 m between the two directions' 2.7 m lanes is a median strip: the boundary outlines
    # it and no direction divider is drawn (the lane dividers of each edge stay).
    plain = build_plain(tmp_path)
    wide = read_net(narrow_lanes(plain, tmp_path / "median.net.xml", LANE_WIDTH_M - 0.6))
    ids = {el.id for el in wide.by_class(MapClass.DIVIDER)}
    assert ids == {el.id for el in read_net(plain).by_class(MapClass.DIVIDER) if "_" in el.id}
    # The west arm runs along y = 0, between its two directions.
    assert not wide.drivable_area.contains(shapely.Point(-40.0, 0.0))
    assert read_net(plain).drivable_area.contains(shapely.Point(-40.0, 0.0))


def test_junctions_without_walking_areas_end_at_the_kerb(tmp_path_factory):
    # SUMO's junction shapes span the sidewalks; with walking areas the reader cuts them off,
    # without them it keeps the part the lanes through the junction drive on.
    bare = read_net(cached_net("sidewalks_no_walkingareas", tmp_path_factory))
    marked = read_net(cached_net("sidewalks_walkingareas", tmp_path_factory))
    assert _counts(bare) == _counts(marked)
    assert bare.drivable_area.symmetric_difference(marked.drivable_area).area < 2.0
    lanes = shapely.union_all(
        [shapely.LineString(ln.centerline).buffer(ln.width / 2) for ln in bare.lane_graph.lanes]
    )
    (ring,) = bare.by_class(MapClass.BOUNDARY)
    assert shapely.distance(shapely.points(ring.points), lanes).max() < 0.2
    # The junction's centre and every junction lane are still drivable.
    assert bare.drivable_area.contains(shapely.Point(0.0, 0.0))
    area = bare.drivable_area.buffer(0.01)
    for ln in bare.lane_graph.lanes:
        assert area.contains(shapely.LineString(ln.centerline)), ln.id


# --- file networks in scenarios: relative paths, the network's sha256 in the fingerprint --


def _file_scenario_toml(net_file: str, scenes: int = 2) -> str:
    return f"""
name = "file-net"
seed = 1
[road]
source = "sumo"
[road.sumo]
generator = "file"
net_file = "{net_file}"
[traffic]
backend = "test-cv"
[traffic.test-cv]
duration_s = 6.0
[dataset]
scenes = {scenes}
scenes_per_shard = 1
"""


def _scenario_with_net(tmp_path, tmp_path_factory, name: str = "plain") -> Path:
    """tmp_path/scenarios/file.toml naming nets/net.net.xml relative to itself."""
    nets = tmp_path / "scenarios" / "nets"
    nets.mkdir(parents=True)
    shutil.copy(cached_net(name, tmp_path_factory), nets / "net.net.xml")
    toml = tmp_path / "scenarios" / "file.toml"
    toml.write_text(_file_scenario_toml("nets/net.net.xml"))
    return toml


def test_a_relative_net_file_is_relative_to_the_scenario_file(
    tmp_path, tmp_path_factory, monkeypatch
):
    toml = _scenario_with_net(tmp_path, tmp_path_factory)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    scenario = load_scenario(Path("..") / "scenarios" / "file.toml")
    net_file = Path(scenario.road.params["net_file"])
    assert net_file.is_absolute() and net_file == (tmp_path / "scenarios/nets/net.net.xml")
    build = make_road_source("sumo", scenario.road.params).build(tmp_path, np.random.default_rng(0))
    assert build.sumo_net_file == net_file
    # Absolute paths are kept; other sources' params are left alone.
    toml.write_text(_file_scenario_toml(str(net_file)))
    assert load_scenario(toml).road.params["net_file"] == str(net_file)
    assert load_scenario("correlated").road.params == {"num_blocks": 6}


def test_the_example_city_scenario_builds_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scenario = load_scenario(REPO / "scenarios" / "examples" / "city_net.toml")
    examples = (REPO / "scenarios" / "examples").resolve()  # a link into simbench/resources
    assert Path(scenario.road.params["net_file"]).parent == examples
    pipeline = ScenePipeline(scenario)
    road_map = pipeline.road_source.build(tmp_path, np.random.default_rng(0)).road_map
    assert all(s["count"] > 0 for k, s in road_map.stats().items() if k != "ped_crossing")
    assert list(pipeline.input_digests()) == ["road.sumo.net_file"]


def test_built_in_scenarios_read_no_files_so_their_fingerprint_is_unchanged():
    for name in ("correlated", "iid", "harsh", "calibration"):
        pipeline = ScenePipeline(load_scenario(name))
        assert pipeline.input_digests() == {}
        fp = fingerprint(pipeline.resolved_config(), 0, pipeline.input_digests())
        assert sorted(fp) == [
            "config",
            "root_seed",
            "schema_version",
            "simbench_version",
            "sumo_version",
        ]


def test_the_fingerprint_holds_the_nets_sha256_and_a_changed_net_is_refused(
    tmp_path, tmp_path_factory, capsys
):
    toml = _scenario_with_net(tmp_path, tmp_path_factory)
    net = tmp_path / "scenarios" / "nets" / "net.net.xml"
    out = tmp_path / "data"
    scenario = load_scenario(toml)
    report = generate_dataset(scenario, out, plugins=[PLUGIN], progress=False)
    assert report.manifest["inputs"] == {"road.sumo.net_file": file_sha256(net)}
    # Same file: the rerun reuses every shard. Another city under the same name: refused.
    again = generate_dataset(scenario, out, plugins=[PLUGIN], progress=False)
    assert again.reused == 2 and again.written == 0
    cli_out = tmp_path / "cli-data"  # the CLI records the net relative to its scenario
    args = ["generate", "--scenario", str(toml), "--out", str(cli_out), "--plugin", PLUGIN]
    assert main(args) == 0
    capsys.readouterr()
    shutil.copy(cached_net("lane_gaps", tmp_path_factory), net)
    with pytest.raises(DataError, match=r"different inputs\.road\.sumo\.net_file \(the file's"):
        generate_dataset(load_scenario(toml), out, plugins=[PLUGIN], progress=False)
    code = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "net_file (the file's sha256)" in err[0]


def test_a_net_that_changes_during_generation_fails_its_shard(tmp_path, tmp_path_factory):
    toml = _scenario_with_net(tmp_path, tmp_path_factory)
    scenario = load_scenario(toml)
    (job, _) = plan_shards(scenario, tmp_path / "out", {"road.sumo.net_file": "0" * 64})
    with pytest.raises(DataError, match="changed while the dataset was generated"):
        run_shard_job(job)


def test_a_file_network_is_parsed_once_per_content(tmp_path, tmp_path_factory, monkeypatch):
    net = tmp_path / "net.net.xml"
    shutil.copy(cached_net("plain", tmp_path_factory), net)
    calls = []
    real = sumo.read_net
    monkeypatch.setattr(sumo, "read_net", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    source = make_road_source("sumo", {"generator": "file", "net_file": str(net)})
    first = source.build(tmp_path, np.random.default_rng(0)).road_map
    second = source.build(tmp_path, np.random.default_rng(1)).road_map
    assert len(calls) == 1 and second is not first
    assert second.elements is first.elements and second.metadata == first.metadata
    second.metadata["changed"] = True
    assert "changed" not in source.build(tmp_path, np.random.default_rng(2)).road_map.metadata
    # Other contents under the same path: read again, and the new map.
    shutil.copy(cached_net("uturn_dead_end", tmp_path_factory), net)
    third = source.build(tmp_path, np.random.default_rng(3)).road_map
    assert len(calls) == 2 and _counts(third) != _counts(first)
    assert _counts(third) == _counts(read_net(cached_net("uturn_dead_end", tmp_path_factory)))


# --- `roads show` crops ---------------------------------------------------------------------


def test_roads_show_crops_to_a_square_or_a_box(tmp_path, tmp_path_factory, capsys):
    net = str(cached_net("traffic_light", tmp_path_factory))
    square, wide = tmp_path / "square.png", tmp_path / "wide.png"
    base = ["roads", "show", "--net", net]
    # A negative number after an option needs "=", or argparse takes it for an option.
    assert main([*base, "--center=-40,0", "--radius", "15", "--out", str(square)]) == 0
    assert main([*base, "--bbox", "0,-10,100,15", "--out", str(wide)]) == 0
    # The figure has the crop's proportions (10 in wide at 120 dpi, height >= 0.3 of it).
    assert plt.imread(square).shape[:2] == (1200, 1200)
    assert plt.imread(wide).shape[:2] == (360, 1200)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["square.png", "wide.png"]
    capsys.readouterr()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--center", "1,2,3"], "--center must be X,Y"),
        (["--center", "a,b"], "--center must be X,Y"),
        (["--center", "0,nan"], "--center must be X,Y"),
        (["--center", "0,0", "--radius", "-5"], "--radius must be a positive"),
        (["--center", "0,0", "--radius", "nan"], "--radius must be a positive"),
        (["--radius", "5"], "--radius needs --center"),
        (["--bbox", "0,0,10"], "--bbox must be XMIN,YMIN,XMAX,YMAX"),
        (["--bbox", "10,0,0,10"], "XMIN < XMAX"),
        (["--bbox", "0,0,1,1", "--center", "0,0"], "either --bbox or --center"),
        (["--center", "5000,5000", "--radius", "10"], "the crop holds no map element"),
        # Inside the map's bounding box, between the arms: nothing to show either.
        (["--center", "60,-60", "--radius", "5"], "the crop holds no map element"),
        (["--radius", "x"], "invalid float value"),
    ],
)
def test_roads_show_rejects_bad_crops_in_one_line(
    args, message, tmp_path, tmp_path_factory, capsys
):
    out = tmp_path / "crop.png"
    net = str(cached_net("plain", tmp_path_factory))
    try:
        code = main(["roads", "show", "--net", net, *args, "--out", str(out)])
    except SystemExit as exc:  # argparse's own errors (a --radius that is no number)
        code = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err
    assert not list(tmp_path.iterdir())
