"""Traffic that scales with the network (vehicles per lane-km) and the sparse-traffic warning
(issue 15: a rate per network left city-sized networks nearly empty, silently)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from simbench.env.backends.sumo import SumoEnvConfig
from simbench.errors import ConfigError
from simbench.metrics.road_context import LaneMatch
from simbench.metrics.safety.base import SafetyFrame
from simbench.metrics.safety.traffic import TrafficNearby
from simbench.roads import RoadBuild, make_road_source
from simbench.traffic import Tracks, make_traffic_backend
from simbench.traffic.density import (
    ALONE_WARN_S,
    DEFAULT_ADVICE,
    SPARSE_TRAFFIC_MESSAGE,
    SparseTrafficWarning,
)
from simbench.traffic.sumo import SumoTrafficConfig, alone_s


def _grid(tmp_path_factory: pytest.TempPathFactory, number: int) -> RoadBuild:
    params = {"generator": "grid", "grid_number": number, "grid_length": 100.0}
    workdir = tmp_path_factory.mktemp(f"grid{number}")
    return make_road_source("sumo", params).build(workdir, np.random.default_rng(3))


def _lane_km(build: RoadBuild) -> float:
    lanes = build.road_map.lane_graph.lanes
    return sum(ln.length for ln in lanes if not ln.internal) / 1000.0


@pytest.mark.parametrize("cls", [SumoTrafficConfig, SumoEnvConfig])
def test_density_and_rate_are_exclusive_and_validated(cls):
    assert cls().insertion_rate == 0.5 and cls().vehicles_per_lane_km is None
    assert cls(vehicles_per_lane_km=20.0).insertion_rate is None
    with pytest.raises(ConfigError, match="not both"):
        cls(insertion_rate=1.0, vehicles_per_lane_km=20.0)
    with pytest.raises(ConfigError, match="vehicles_per_lane_km"):
        cls(vehicles_per_lane_km=500.0)
    with pytest.raises(ConfigError, match="vehicles_per_lane_km"):
        cls(vehicles_per_lane_km=0.0)


def test_vehicles_per_lane_km_gives_the_same_density_on_a_small_and_a_large_network(
    tmp_path_factory,
):
    density = 15.0
    counts = {}
    for number in (2, 6):
        build = _grid(tmp_path_factory, number)
        backend = make_traffic_backend(
            "sumo", {"duration_s": 1.0, "warmup_s": 20.0, "vehicles_per_lane_km": density}
        )
        scene = backend.simulate(build, tmp_path_factory.mktemp("sim"), np.random.default_rng(0))
        on_net = int(scene.tracks.valid[:, 0].sum())
        counts[number] = (on_net, on_net / _lane_km(build))
        assert scene.metadata["vehicles_per_lane_km"] == density
    # ~9x the lanes, the same vehicles per lane-km: the 2x2 grid has 8 edges, the 6x6 one 120.
    (small, d_small), (large, d_large) = counts[2], counts[6]
    assert large > 5 * small
    # About the density asked for (queues at junctions make trips outlast their free-flow
    # time, so a few more accumulate), and the same on both.
    assert 0.6 * density < d_small < 1.6 * density and 0.6 * density < d_large < 1.6 * density
    assert abs(d_small - d_large) < 0.3 * density
    # The rate per network (the default) thins out on the large one.
    backend = make_traffic_backend("sumo", {"duration_s": 1.0, "warmup_s": 20.0})
    build = _grid(tmp_path_factory, 6)
    scene = backend.simulate(build, tmp_path_factory.mktemp("sim"), np.random.default_rng(0))
    assert scene.tracks.valid[:, 0].sum() / _lane_km(build) < 0.25 * density


def _tracks(others_x: np.ndarray) -> Tracks:
    """The ego (agent 0) standing at the origin heading +x, one other agent at x = others_x
    (T,) on y = 0."""
    t = len(others_x)
    pos = np.zeros((2, t, 2))
    pos[1, :, 0] = others_x
    return Tracks(
        ("ego", "other"),
        pos,
        np.zeros((2, t)),
        np.zeros((2, t, 2)),
        np.ones((2, 2)),
        np.zeros(2, np.int8),
        np.ones((2, t), bool),
        0.1,
    )


def test_alone_s_is_the_longest_stretch_without_an_agent_in_the_patch():
    x = np.full(300, 10.0)
    x[50:170] = 40.0  # 12 s beyond the patch's 30 m ahead
    x[200:220] = -31.0  # 2 s behind it
    assert alone_s(_tracks(x), 0) == pytest.approx(12.0)
    assert alone_s(_tracks(np.full(10, 29.0)), 0) == 0.0


def _frame(t: float, other_x: float | None) -> SafetyFrame:
    lane = LaneMatch(0, 0.0, 0.0, 0.0, 0.0, 10.0, 100.0, False)
    n = 0 if other_x is None else 1
    boxes = np.array([[other_x or 0.0, 5.0, 0.0, 4.0, 2.0]])[:n]
    return SafetyFrame(
        time=t,
        ego_box=np.array([0.0, 0.0, 0.0, 4.0, 2.0]),
        ego_velocity=np.zeros(2),
        ego_speed=0.0,
        agent_ids=np.arange(n),
        agent_boxes=boxes,
        agent_velocity=np.zeros((n, 2)),
        lane=lane,
    )


def test_the_traffic_metric_counts_agents_in_the_patch_and_warns_once_when_alone():
    metric = TrafficNearby()
    metric.reset(None, 0.1)  # type: ignore[arg-type]  (the metric does not use the road)
    steps = round(ALONE_WARN_S / 0.1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert metric.update(_frame(0.1, 20.0))["agents_in_patch"] == 1.0
        for k in range(steps + 50):
            assert metric.update(_frame(0.2 + 0.1 * k, 45.0))["agents_in_patch"] == 0.0
    assert [str(w.message) for w in caught if w.category is SparseTrafficWarning] == [
        SPARSE_TRAFFIC_MESSAGE.format(advice=DEFAULT_ADVICE)
    ]
    summary = metric.summary()
    assert summary["alone_max_s"] == pytest.approx(0.1 * (steps + 50))
    assert summary["agents_in_patch_mean"] == pytest.approx(1 / (steps + 51))
