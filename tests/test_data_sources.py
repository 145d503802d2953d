"""A small road source and traffic backend for the dataset tests, registered on import.

`test-straight` is a straight four-lane road with pedestrian crossings; `test-cv` puts the ego
and a few agents on it at constant velocity. Both are fast and fully determined by their rng,
so generation tests run in well under a second per scene. Spawned generation workers import
this module through `plugins=[__name__]`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import box

from simbench.config import check_range
from simbench.data.agents import agent_window
from simbench.roads import Lane, LaneGraph, MapClass, MapElement, RoadMap
from simbench.roads.source import ROAD_SOURCES, RoadBuild, RoadSource
from simbench.scenario import Scenario, scenario_from_dict
from simbench.traffic.backend import TRAFFIC_BACKENDS, TrafficBackend
from simbench.traffic.scene import AgentType, Scene, Tracks

PLUGIN = __name__
LANE_W = 3.5


@dataclass(frozen=True)
class StraightRoadConfig:
    length: float = 300.0
    crossings: int = 2

    def __post_init__(self) -> None:
        check_range("road.test-straight.length", self.length, 50.0, 5000.0)
        check_range("road.test-straight.crossings", self.crossings, 0, 20)


class StraightRoad(RoadSource):
    name = "test-straight"
    Config = StraightRoadConfig

    def build(self, workdir: Path, rng: np.random.Generator) -> RoadBuild:
        half = self.config.length / 2
        xs = [-half, half]
        els = [
            MapElement(MapClass.BOUNDARY, [[-half, -2 * LANE_W], [half, -2 * LANE_W]], id="b-"),
            MapElement(MapClass.BOUNDARY, [[-half, 2 * LANE_W], [half, 2 * LANE_W]], id="b+"),
            MapElement(MapClass.DIVIDER, [[-half, 0.0], [half, 0.0]], id="d0"),
            MapElement(MapClass.DIVIDER, [[-half, -LANE_W], [half, -LANE_W]], id="d-"),
            MapElement(MapClass.DIVIDER, [[-half, LANE_W], [half, LANE_W]], id="d+"),
        ]
        lanes = []
        for i, y in enumerate((-1.5 * LANE_W, -0.5 * LANE_W, 0.5 * LANE_W, 1.5 * LANE_W)):
            pts = [[xs[0], y], [xs[1], y]] if y < 0 else [[xs[1], y], [xs[0], y]]
            els.append(MapElement(MapClass.CENTERLINE, pts, id=f"c{i}"))
            lanes.append(Lane(f"lane{i}", np.array(pts), LANE_W))
        for j, x in enumerate(rng.uniform(-half + 20, half - 20, self.config.crossings)):
            ring = [
                [x - 2, -2 * LANE_W],
                [x + 2, -2 * LANE_W],
                [x + 2, 2 * LANE_W],
                [x - 2, 2 * LANE_W],
            ]
            els.append(MapElement(MapClass.PED_CROSSING, ring, closed=True, id=f"x{j}"))
        area = box(-half, -2 * LANE_W, half, 2 * LANE_W)
        return RoadBuild(RoadMap(tuple(els), LaneGraph(tuple(lanes)), area, source=self.name))


@dataclass(frozen=True)
class ConstantVelocityConfig:
    duration_s: float = 6.0
    agents: int = 5

    def __post_init__(self) -> None:
        check_range("traffic.test-cv.duration_s", self.duration_s, 0.1, 600.0)
        check_range("traffic.test-cv.agents", self.agents, 0, 100)


class ConstantVelocity(TrafficBackend):
    name = "test-cv"
    Config = ConstantVelocityConfig

    def simulate(self, build: RoadBuild, workdir: Path, rng: np.random.Generator) -> Scene:
        t = round(self.config.duration_s / 0.1)
        a = self.config.agents + 1  # the ego is agent 0
        lane_y = np.array([-1.5, -0.5, 0.5, 1.5]) * LANE_W
        lane = np.concatenate([[0], rng.integers(0, 4, a - 1)])
        y = lane_y[lane]
        direction = np.where(y < 0, 1.0, -1.0)
        speed = np.concatenate([[10.0], rng.uniform(5.0, 15.0, a - 1)])
        x0 = np.concatenate([[-40.0], rng.uniform(-70.0, 20.0, a - 1)])
        time = np.arange(t) * 0.1
        x = x0[:, None] + (direction * speed)[:, None] * time
        position = np.stack([x, np.broadcast_to(y[:, None], x.shape)], -1)
        heading = np.broadcast_to(np.where(direction > 0, 0.0, np.pi)[:, None], x.shape).copy()
        velocity = np.zeros_like(position)
        velocity[..., 0] = (direction * speed)[:, None]
        valid = np.ones((a, t), bool)
        valid[1:, : rng.integers(0, t // 2)] = False  # late arrivals: a gap in the history
        position[~valid] = 0.0
        velocity[~valid] = 0.0
        heading[~valid] = 0.0
        types = np.full(a, AgentType.VEHICLE, np.int8)
        types[-1] = AgentType.CYCLIST
        tracks = Tracks(
            ids=tuple(f"v{i}" for i in range(a)),
            position=position,
            heading=heading,
            velocity=velocity,
            size=np.tile([4.5, 1.9], (a, 1)),
            agent_type=types,
            valid=valid,
        )
        return Scene(build.road_map, tracks, ego_index=0)


for _cls, _registry in ((StraightRoad, ROAD_SOURCES), (ConstantVelocity, TRAFFIC_BACKENDS)):
    if _cls.name not in _registry:
        _registry.add(_cls.name, _cls)


def tiny_scenario(
    scenes: int = 4,
    per_shard: int = 2,
    duration_s: float = 6.0,
    noise: dict[str, Any] | None = None,
    seed: int = 0,
) -> Scenario:
    """A scenario on the test road: keyframes at 2 Hz from 2.0 s to duration − 3 s."""
    return scenario_from_dict(
        {
            "name": "tiny",
            "seed": seed,
            "road": {"source": "test-straight"},
            "traffic": {"backend": "test-cv", "test-cv": {"duration_s": duration_s}},
            "dataset": {"scenes": scenes, "scenes_per_shard": per_shard},
            "noise": noise if noise is not None else {"rigid": {"enabled": True}},
        }
    )


# --- tests of the fixtures and of the agent windows cut from them --------------------------


def _scene(seed: int = 0) -> Scene:
    rng = np.random.default_rng(seed)
    build = StraightRoad(StraightRoadConfig()).build(Path("."), rng)
    return ConstantVelocity(ConstantVelocityConfig()).simulate(build, Path("."), rng)


def test_agent_window_is_in_the_ego_frame_with_history_and_future():
    scene = _scene()
    tr = scene.tracks
    step = 20
    w = agent_window(tr, scene.ego_index, step, history_steps=20, future_steps=30)
    assert w.history.shape[1:] == (21, 5) and w.future.shape[1:] == (30, 5)
    ego = w.ego_index
    assert tr.agent_type[w.track_index[ego]] == AgentType.VEHICLE and w.track_index[ego] == 0
    # The ego sits at the origin heading +x at the current step and moves forward at 10 m/s.
    np.testing.assert_allclose(w.history[ego, -1], [0, 0, 0, 10, 0], atol=1e-5)
    np.testing.assert_allclose(w.future[ego, :, 0], 1.0 * np.arange(1, 31), atol=1e-4)
    np.testing.assert_allclose(w.future[ego, :, 1:], np.tile([0, 0, 10, 0], (30, 1)), atol=1e-4)
    np.testing.assert_allclose(w.history[ego, 0, 0], -20.0, atol=1e-4)
    # Every other agent's current position is its world offset from the ego (yaw 0).
    for a, ti in enumerate(w.track_index):
        np.testing.assert_allclose(
            w.history[a, -1, :2], tr.position[ti, step] - tr.position[0, step], atol=1e-4
        )
        assert np.linalg.norm(w.history[a, -1, :2]) <= 50.0
    # Opposite-direction agents have yaw ±π and negative forward speed.
    opp = w.history[:, -1, 1] > 0
    np.testing.assert_allclose(np.abs(w.history[opp, -1, 2]), np.pi, atol=1e-5)
    assert (w.history[opp, -1, 3] < 0).all()
    # Invalid history steps are zero and flagged.
    assert (w.history[~w.history_valid] == 0).all()
    assert w.history_valid[:, -1].all()


def test_agent_window_marks_steps_outside_the_scene_invalid():
    scene = _scene(1)
    tr = scene.tracks
    w = agent_window(tr, 0, 2, history_steps=20, future_steps=30)
    assert not w.history_valid[:, :18].any()
    last = tr.num_steps - 1
    w = agent_window(tr, 0, last, history_steps=20, future_steps=30)
    assert not w.future_valid.any() and (w.future == 0).all()
