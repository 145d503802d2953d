"""Issue 15 in the closed loop, on networks the tests build (tests/sumo_nets.py): turnarounds
at dead ends are the end of the road, traffic lights are observed, obeyed and scored."""

from __future__ import annotations

import itertools
import warnings

import gymnasium as gym
import numpy as np
import pytest

import simbench.env  # noqa: F401  (registers the ids)
from simbench.env.backends.route import RouteGraph
from simbench.env.backends.signals import CrossingWatch, NetworkLinks
from simbench.env.rollouts.rollout import episode_seeds
from simbench.metrics.road_context import LaneMatch, RoadContext
from simbench.metrics.safety.base import SafetyFrame
from simbench.metrics.safety.road import RedLight
from simbench.planning.lane import LanePlanner, with_stop_lines
from simbench.roads.sumo_net import read_net
from simbench.traffic.signals import GREEN, RED, YELLOW, signal_state
from tests.sumo_nets import cached_net


def _config(net, **changes) -> dict:
    return {
        "road_source": "sumo",
        "road_params": {"generator": "file", "net_file": str(net)},
        "road_seed": 0,
        "map_estimator": "oracle",
        "map_uncertainty": "none",
        "episode_s": 20.0,
        "max_agents": 8,
        "map_rank": 2,
        "num_modes": 2,
        **changes,
    }


def _episode(env: gym.Env, episode: int, planner: dict | None = None) -> list[dict]:
    """Run episode `episode` of root seed 0 with the built-in planner: the step infos."""
    env_seed, planner_seed = episode_seeds(0, episode)
    obs, _ = env.reset(seed=env_seed)
    agent = LanePlanner.for_env(env, planner or {}, np.random.default_rng(planner_seed))
    infos, done = [], False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # sparse traffic on a small net
        while not done:
            obs, _, terminated, truncated, info = env.step(agent.act(obs))
            infos.append({**info, "obs": obs})
            done = terminated or truncated
    return infos


@pytest.fixture(scope="module")
def uturn_net(tmp_path_factory):
    return cached_net("uturn_dead_end", tmp_path_factory)


@pytest.fixture(scope="module")
def tls_net(tmp_path_factory):
    return cached_net("traffic_light", tmp_path_factory)


def test_turnarounds_are_read_from_sumo_avoided_by_routes_and_end_the_road(uturn_net):
    env = gym.make("simbench/ClosedLoop-SUMO-v0", config=_config(uturn_net))
    env.reset(seed=0)
    links = env.unwrapped._backend.links
    env.close()
    # The four arm ends: SUMO's dir="t" connections onto the internal U-turn lanes.
    assert links.turnarounds == {
        ("ce_0", ":e_0_0"),
        ("cn_0", ":n_0_0"),
        ("cs_0", ":s_0_0"),
        ("cw_0", ":w_0_0"),
    }
    road = read_net(uturn_net)
    lanes = road.lane_graph.lanes
    index = {ln.id: i for i, ln in enumerate(lanes)}
    graph = RouteGraph(road, links.turnarounds)
    rng = np.random.default_rng(0)
    for start in ("wc_0", "nc_0", "ec_0", "sc_0"):
        route = [lanes[i].id for i in graph.plan(index[start], rng, 2000.0)]
        pairs = set(itertools.pairwise(route))
        assert not pairs & links.turnarounds and route[-1].startswith("c")
    # Before: the U-turn made the outbound arms look 1 km long, the way on.
    assert RouteGraph(road).reach[index["ce_0"]] > 1000.0 > graph.reach[index["ce_0"]]
    context = RoadContext(road, turnarounds=links.turnarounds)
    dead = {ln.id for ln, d in zip(lanes, context._dead_end) if d}
    assert dead == {"ce_0", "cn_0", "cs_0", "cw_0"}
    assert not RoadContext(road)._dead_end.any()


def test_oracle_map_episodes_on_the_uturn_net_end_at_the_road_end_not_off_road(uturn_net):
    env = gym.make("simbench/ClosedLoop-SUMO-v0", config=_config(uturn_net))
    ends = [_episode(env, k)[-1]["episode"] for k in range(3)]
    env.close()
    assert [e["offroad"] for e in ends] == [0.0, 0.0, 0.0]
    assert [e["reason"] for e in ends] == ["end_of_road"] * 3


def test_signals_are_observed_obeyed_and_red_light_violations_counted(tls_net):
    # Sparse traffic: the ego itself meets the red light (episode 0 of root seed 0).
    config = _config(tls_net, traffic={"insertion_rate": 0.1})
    env = gym.make("simbench/ClosedLoop-SUMO-v0", config=config)
    obeyed = _episode(env, 0)
    ignored = _episode(env, 0, {"obey_signals": False})
    env.close()
    seen = [
        (int(i["obs"]["signal_state"][0]), float(i["obs"]["signal_distance"][0])) for i in obeyed
    ]
    assert all(i["obs"]["signal_mask"][0] == 1 for i in obeyed[:50])
    assert {s for s, _ in seen[:50]} == {RED}
    # Stopped before the line, never crossed it on red.
    assert obeyed[-1]["episode"]["red_light"] == 0.0 and obeyed[-1]["obs"]["ego"][0] < 0.5
    assert 2.5 < min(d for s, d in seen if s == RED) < 6.0
    assert obeyed[-1]["episode"]["collision"] == 0.0
    # The same episode with the lights ignored: one violation, at the step the ego entered.
    assert ignored[-1]["episode"]["red_light"] == 1.0
    assert ignored[-1]["episode"]["red_light_violations"] == 1.0
    assert sum(i["metrics"]["ran_red_light"] for i in ignored) == 1.0


def test_check_env_passes_on_the_traffic_light_net(tls_net):
    from gymnasium.utils.env_checker import check_env

    env = gym.make("simbench/ClosedLoop-SUMO-v0", config=_config(tls_net, episode_s=1.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)  # raises on a space, seeding or step contract broken
    # What it checked: a network whose lights the env reads, with the signal entries in
    # every observation, inside the space (check_env's own steps are past: reset again).
    obs, _ = env.reset(seed=0)
    assert env.unwrapped._backend.links.signals
    assert {"signal_mask", "signal_state", "signal_points", "signal_distance"} <= set(obs)
    assert env.observation_space.contains(obs)
    env.close()


def test_sumo_link_states_and_the_crossing_watch():
    assert [signal_state(c) for c in "rGgyYusoO"] == [
        RED,
        GREEN,
        GREEN,
        YELLOW,
        YELLOW,
        RED,
        2,
        3,
        3,
    ]
    links = NetworkLinks(
        turnarounds=frozenset(),
        signals={("a_0", ":c_0_0"): ("c", 1), ("b_0", "d_0"): ("j", 0)},
    )
    assert links.state(("a_0", ":c_0_0"), {"c": "Gr"}) == RED
    assert links.state(("a_0", ":c_0_0"), {"c": "rG"}) == GREEN
    assert links.state(("x_0", "y_0"), {"c": "rr"}) is None
    watch = CrossingWatch(links)
    assert not watch.ran_red("a_0", {"c": "rr"})
    assert watch.ran_red(":c_0_0", {"c": "rr"})  # entered on red
    assert not watch.ran_red("e_0", {"c": "rr"})
    assert not watch.ran_red(":c_0_0", {"c": "rr"})  # counted once per episode
    watch = CrossingWatch(links)
    assert not watch.ran_red("b_1", {"j": "r"})  # the neighbouring lane: no such connection
    assert not watch.ran_red("d_0", {"j": "r"})
    watch = CrossingWatch(links)
    watch.ran_red("b_0", {"j": "G"})
    assert not watch.ran_red("d_0", {"j": "G"})  # without internal lanes, on green
    # A drifting ego matched to the neighbouring approach still enters the internal lane.
    watch = CrossingWatch(links)
    watch.ran_red("a_1", {"c": "rr"})
    assert watch.ran_red(":c_0_0", {"c": "rr"})


def test_the_red_light_metric():
    lane = LaneMatch(0, 0.0, 0.0, 0.0, 0.0, 10.0, 100.0, False)
    metric = RedLight()
    metric.reset(None, 0.1)  # type: ignore[arg-type]  (the metric does not use the road)
    for ran in (False, True, False, True):
        frame = SafetyFrame(
            0.1,
            np.zeros(5),
            np.zeros(2),
            0.0,
            np.zeros(0, np.int64),
            np.zeros((0, 5)),
            np.zeros((0, 2)),
            lane,
            ran_red_light=ran,
        )
        assert metric.update(frame) == {"ran_red_light": float(ran)}
    assert metric.summary() == {"red_light": 1.0, "red_light_violations": 2.0}


def _signal_obs(state: int, distance: float, speed: float) -> dict:
    from tests.test_env_planner import _road_obs

    obs = _road_obs()
    obs["ego"][0] = speed
    obs["signal_mask"] = np.array([1, 0], np.int8)
    obs["signal_state"] = np.array([state, 0], np.int64)
    obs["signal_points"] = np.array([[distance, 0.0], [0.0, 0.0]], np.float32)
    obs["signal_distance"] = np.array([distance, 0.0], np.float32)
    return obs


def test_the_planner_stops_at_red_goes_on_green_and_when_it_can_no_longer_stop():
    ref = np.stack([np.arange(0.0, 60.0), np.zeros(60)], 1)
    red = _signal_obs(RED, 20.0, 8.0)
    out = with_stop_lines(red, ref, 8.0, 5.0, 6.0)
    assert out["agent_mask"].sum() == 1 and out["forecast_loc"][-1, 0, 0].tolist() == [20.5, 0.0]
    assert (
        with_stop_lines(_signal_obs(GREEN, 20.0, 8.0), ref, 8.0, 5.0, 6.0)["agent_mask"].sum() == 0
    )
    # 8 m/s brakes to the line in 5.3 m at 6 m/s², comfortably (3 m/s²) in 10.7 m.
    assert with_stop_lines(_signal_obs(RED, 4.0, 8.0), ref, 8.0, 5.0, 6.0)["agent_mask"].sum() == 0
    assert (
        with_stop_lines(_signal_obs(YELLOW, 12.0, 8.0), ref, 8.0, 5.0, 6.0)["agent_mask"].sum() == 0
    )
    assert (
        with_stop_lines(_signal_obs(YELLOW, 20.0, 8.0), ref, 8.0, 5.0, 6.0)["agent_mask"].sum() == 1
    )
    planner = LanePlanner(rng=np.random.default_rng(0))
    accel, _ = planner.act(red)
    assert accel < 0.0
    go = LanePlanner(rng=np.random.default_rng(0))
    assert go.act(_signal_obs(GREEN, 20.0, 8.0))[0] > 0.0
