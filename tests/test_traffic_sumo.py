"""SUMO traffic backend: real libsumo runs on a netgenerate grid and a hand-built cross."""

from pathlib import Path

import numpy as np
import pytest
import shapely

from simbench.errors import ConfigError
from simbench.roads import RoadBuild, make_road_source
from simbench.roads.sumo import read_net
from simbench.traffic import AgentType, Scene, make_traffic_backend
from simbench.traffic.sumo import choose_ego, sumo_angle_to_heading

TINY_CROSS = Path(__file__).parent / "data" / "tiny_cross.net.xml"


@pytest.fixture(scope="module")
def grid_build(tmp_path_factory) -> RoadBuild:
    workdir = tmp_path_factory.mktemp("grid")
    # Two lanes per direction, so that lane changes are part of what the tracks must survive.
    return make_road_source("sumo", {"generator": "grid", "grid_number": 3, "lanes": 2}).build(
        workdir, np.random.default_rng(11)
    )


@pytest.fixture(scope="module")
def grid_scene(grid_build, tmp_path_factory) -> Scene:
    # Teleports enabled (after 30 s of standing), so that "no teleports" means something.
    backend = make_traffic_backend("sumo", {"duration_s": 60.0, "time_to_teleport": 30.0})
    return backend.simulate(grid_build, tmp_path_factory.mktemp("sim"), np.random.default_rng(5))


def test_grid_scene_has_continuous_tracks_on_the_road(grid_scene):
    tr = grid_scene.tracks
    assert tr.dt == 0.1 and tr.num_steps == 600
    assert tr.num_agents >= 10
    assert grid_scene.metadata["teleports"] == 0 and grid_scene.metadata["collisions"] == 0
    assert (tr.agent_type == AgentType.VEHICLE).all()
    np.testing.assert_allclose(tr.size[0], [5.0, 1.8])  # SUMO's default passenger car
    # No jumps: between consecutive valid steps a vehicle moves at most v_max * dt.
    speed = np.linalg.norm(tr.velocity, axis=-1)
    both = tr.valid[:, 1:] & tr.valid[:, :-1]
    step = np.linalg.norm(np.diff(tr.position, axis=1), axis=-1)[both]
    assert step.max() <= speed.max() * tr.dt + 0.3
    # Lane changes are gradual: no lateral jump of a lane width (3.5 m) between steps, and the
    # heading turns smoothly, also where SUMO's lane direction has a kink.
    move = np.diff(tr.position, axis=1)
    h = tr.heading[:, :-1]
    lateral = np.abs(-np.sin(h) * move[..., 0] + np.cos(h) * move[..., 1])[both]
    assert lateral.max() < 0.5
    turn = np.abs(np.angle(np.exp(1j * np.diff(tr.heading, axis=1))))[both]
    assert np.degrees(turn.max()) < 15.0
    # Tracks have no holes: each agent is valid over one contiguous stretch.
    starts = np.diff(tr.valid.astype(np.int8), axis=1, prepend=0) == 1
    assert (starts.sum(axis=1) == 1).all()
    # Vehicle centres are on the drivable area; invalid states are zero.
    xy = tr.position[tr.valid]
    area = grid_scene.road_map.drivable_area
    assert shapely.contains_xy(area.buffer(0.2), xy[:, 0], xy[:, 1]).all()
    assert not tr.position[~tr.valid].any() and not tr.velocity[~tr.valid].any()
    # Headings agree with the direction of motion of moving vehicles.
    moving = both & (np.linalg.norm(move, axis=-1) > 0.5)
    motion = np.arctan2(move[..., 1], move[..., 0])[moving]
    diff = np.abs(np.angle(np.exp(1j * (motion - tr.heading[:, :-1][moving]))))
    assert np.mean(diff < 0.1) > 0.95 and diff.max() < 0.3
    # The ego is present throughout (the long chained trip guarantees one such vehicle).
    assert tr.valid[grid_scene.ego_index].all()
    assert grid_scene.metadata["long_trip"] == 1


def test_same_seed_same_bytes_other_seed_other_scene(grid_build, grid_scene, tmp_path):
    backend = make_traffic_backend("sumo", {"duration_s": 60.0, "time_to_teleport": 30.0})
    again = backend.simulate(grid_build, tmp_path, np.random.default_rng(5))
    grid_scene.save(tmp_path / "a.npz")
    again.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    loaded = Scene.load(tmp_path / "a.npz")
    np.testing.assert_array_equal(loaded.tracks.position, grid_scene.tracks.position)
    short = make_traffic_backend("sumo", {"duration_s": 10.0, "warmup_s": 5.0})
    other = short.simulate(grid_build, tmp_path, np.random.default_rng(6))
    assert other.tracks.num_steps == 100
    assert other.metadata["sumo_seed"] != grid_scene.metadata["sumo_seed"]


def test_centre_is_half_a_length_behind_the_front():
    # On the cross, eastbound cars end on lane ce_1 (y = -1.75), whose dead end is at x = 60:
    # SUMO stops the front bumper there, so the centre never passes 60 - length / 2.
    build = RoadBuild(read_net(TINY_CROSS), sumo_net_file=TINY_CROSS)
    backend = make_traffic_backend("sumo", {"duration_s": 40.0, "warmup_s": 0.0})
    tr = backend.simulate(build, Path("."), np.random.default_rng(3)).tracks
    east = tr.valid & (np.abs(tr.heading) < 0.05) & (tr.position[..., 0] > 10)
    assert east.any()
    np.testing.assert_allclose(tr.position[..., 1][east], -1.75, atol=1e-6)
    x_max = tr.position[..., 0][east].max()
    assert 60 - 2.5 - 2.0 <= x_max <= 60 - 2.5 + 1e-6


def test_angle_conversion_and_ego_choice():
    np.testing.assert_allclose(
        sumo_angle_to_heading(np.array([0.0, 90.0, 180.0, 45.0])),
        [np.pi / 2, 0.0, -np.pi / 2, np.pi / 4],
        atol=1e-12,
    )
    assert sumo_angle_to_heading(np.array(270.0)) == pytest.approx(-np.pi)
    from simbench.traffic.scene import Tracks

    valid = np.array([[False, True, True], [True, True, True], [True, True, True]])
    pos = np.zeros((3, 3, 2))
    pos[1, :, 0] = [0, 1, 2]  # travels 2 m
    pos[2, :, 0] = [0, 3, 6]  # travels 6 m: the ego
    pos[0, :, 0] = [0, 0, 50]
    tracks = Tracks(
        ("a", "b", "c"),
        pos,
        np.zeros((3, 3)),
        np.zeros((3, 3, 2)),
        np.ones((3, 2)),
        np.zeros(3, np.int8),
        valid,
    )
    assert choose_ego(tracks) == 2


def test_bad_traffic_config_and_build(tmp_path):
    for params, match in [
        ({"duration_s": 0.0}, "duration_s"),
        ({"insertion_rate": -1.0}, "insertion_rate"),
        ({"time_to_teleport": -5.0}, "time_to_teleport"),
        ({"step_length": 0.2}, "unknown key"),
        ({"lane_change_duration": 20.0}, "lane_change_duration"),
    ]:
        with pytest.raises(ConfigError, match=match):
            make_traffic_backend("sumo", params)
    no_net = RoadBuild(read_net(TINY_CROSS))
    with pytest.raises(ConfigError, match="needs a road source with a SUMO network"):
        make_traffic_backend("sumo", {}).simulate(no_net, tmp_path, np.random.default_rng(0))
