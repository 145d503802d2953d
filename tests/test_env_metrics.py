"""Closed-loop safety metrics: box geometry, TTC, road context, accumulators, composite."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import box

from simbench.metrics.boxes import box_corners, boxes_overlap, overlapping, time_to_collision
from simbench.metrics.road_context import RoadContext
from simbench.metrics.safety.base import SAFETY_METRICS, ForecastRecord, SafetyFrame
from simbench.metrics.safety.forecast import _gather as gather_positions
from simbench.metrics.safety.scorer import EpisodeScorer, composite_score
from simbench.roads.types import Lane, LaneGraph, MapClass, MapElement, RoadMap


def straight_road(length: float = 200.0, width: float = 3.5) -> RoadMap:
    """One 200 m lane along +x, centred on y = 0, and its drivable strip."""
    centre = np.array([[0.0, 0.0], [length, 0.0]])
    lane = Lane("l0", centre, width, speed_limit=10.0)
    elements = (MapElement(MapClass.CENTERLINE, centre, id="l0"),)
    return RoadMap(elements, LaneGraph((lane,)), box(0.0, -width / 2, length, width / 2))


def test_boxes_overlap_separating_axes():
    a = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    cases = {
        (3.9, 0.0, 0.0): True,  # 0.1 m overlap along x
        (4.1, 0.0, 0.0): False,
        (0.0, 1.9, 0.0): True,
        (0.0, 2.1, 0.0): False,
        # A 45° box whose corner would touch a's corner region but for the diagonal gap.
        (3.6, 2.6, np.pi / 4): False,
        (2.5, 1.5, np.pi / 4): True,
    }
    others = np.array([[x, y, yaw, 4.0, 2.0] for x, y, yaw in cases])
    np.testing.assert_array_equal(boxes_overlap(a, others), list(cases.values()))
    # Symmetric and broadcasting: (3, 1, 5) against (1, 6, 5).
    grid = boxes_overlap(others[:3, None], others[None])
    assert grid.shape == (3, 6)
    np.testing.assert_array_equal(grid, boxes_overlap(others[None], others[:3, None]))
    corners = box_corners(a)
    np.testing.assert_allclose(corners, [[2, 1], [-2, 1], [-2, -1], [2, -1]])


def test_time_to_collision_constant_velocity():
    ego = np.array([0.0, 0.0, 0.0, 4.0, 2.0])
    # Head-on at 20 m centre distance, closing at 10 m/s: boxes touch after 16 m -> 1.6 s.
    boxes = np.array([[20.0, 0.0, np.pi, 4.0, 2.0], [20.0, 10.0, np.pi, 4.0, 2.0]])
    ttc = time_to_collision(ego, np.array([5.0, 0.0]), boxes, np.array([[-5.0, 0.0], [-5.0, 0]]))
    assert ttc[0] == pytest.approx(1.7, abs=0.101)  # first 0.1 s sample with overlap
    assert ttc[1] == 3.0  # parallel lane: never within the horizon


def test_pruned_collision_and_ttc_agree_with_testing_every_box():
    """The circle prefilters skip only boxes that cannot overlap: on random traffic the
    pruned tests equal the separating-axis test of every box at every τ."""
    rng = np.random.default_rng(3)
    ego = np.array([0.0, 0.0, 0.3, 4.6, 1.9])
    overlaps = ttc_hits = 0
    for _ in range(20):
        n = 40
        boxes = np.column_stack(
            [
                rng.uniform(-15, 15, (n, 2)),
                rng.uniform(-np.pi, np.pi, n),
                rng.uniform(3.5, 12.0, n),
                rng.uniform(1.6, 2.6, n),
            ]
        )
        vel = rng.normal(0.0, 6.0, (n, 2))
        ego_vel = rng.normal(0.0, 6.0, 2)
        np.testing.assert_array_equal(overlapping(ego, boxes), boxes_overlap(ego, boxes))
        tau = np.arange(1, 31) * 0.1
        e = np.tile(ego, (30, 1))
        e[:, :2] += tau[:, None] * ego_vel
        o = np.tile(boxes, (30, 1, 1))
        o[..., :2] += tau[:, None, None] * vel
        hit = boxes_overlap(e[:, None], o)
        brute = np.where(hit.any(0), tau[hit.argmax(0)], 3.0)
        np.testing.assert_array_equal(time_to_collision(ego, ego_vel, boxes, vel), brute)
        overlaps += int(hit[0].sum())
        ttc_hits += int((brute < 3.0).sum())
    assert overlaps > 0 and 0 < ttc_hits < 20 * n  # both outcomes occur


def test_gather_reads_each_agent_in_each_frame():
    frames = [
        (np.array([0, 3, 7]), np.array([[0.0, 0], [3, 0], [7, 0]])),
        (np.array([], np.int64), np.zeros((0, 2))),
        (np.array([3, 9]), np.array([[3.0, 1], [9, 1]])),
    ]
    target, valid = gather_positions(frames, np.array([3, 7, 9, 12]))
    np.testing.assert_array_equal(
        valid, [[True, False, True], [True, False, False], [False, False, True], [False] * 3]
    )
    np.testing.assert_array_equal(target[0], [[3, 0], [0, 0], [3, 1]])
    np.testing.assert_array_equal(target[2, 2], [9, 1])


def test_road_context_match_and_offroad():
    road = RoadContext(straight_road())
    m = road.match(np.array([50.0, 0.5]), heading=0.0)
    assert m.s == pytest.approx(50.0) and m.offset == pytest.approx(0.5)
    assert m.heading == pytest.approx(0.0) and m.speed_limit == 10.0
    assert m.remaining == pytest.approx(150.0) and m.dead_end
    boxes = np.array([[50.0, 0.0, 0.0, 4.0, 1.8], [50.0, 1.3, 0.0, 4.0, 1.8], [50, 1.0, 0, 4, 1.8]])
    # 1.3 + 0.9 = 2.2 > 1.75 + 0.3 tolerance: out; 1.0 + 0.9 = 1.9 < 2.05: in.
    np.testing.assert_array_equal(road.outside(boxes), [False, True, False])
    assert road.on_road(np.array([50.0, 1.0])) and not road.on_road(np.array([50.0, 2.0]))


def _frame(t, ego_x, speed=10.0, agents=None, forecast=None, road=None):
    agents = np.zeros((0, 5)) if agents is None else agents
    ego = np.array([ego_x, 0.0, 0.0, 4.0, 1.8])
    lane = road.match(ego[:2], 0.0)
    return SafetyFrame(
        time=t,
        ego_box=ego,
        ego_velocity=np.array([speed, 0.0]),
        ego_speed=speed,
        agent_ids=np.arange(len(agents)),
        agent_boxes=agents,
        agent_velocity=np.zeros((len(agents), 2)),
        lane=lane,
        forecast=forecast,
    )


def test_episode_scorer_smooth_clean_drive_scores_one():
    road = RoadContext(straight_road())
    scorer = EpisodeScorer()
    scorer.reset(road, 0.1)
    for k in range(50):
        step = scorer.update(_frame(0.1 * (k + 1), 10.0 + 0.5 * k, speed=5.0, road=road))
        assert step["collision"] == 0.0 and step["offroad"] == 0.0 and step["comfortable"] == 1.0
    s = scorer.summary()
    assert s["progress_m"] == pytest.approx(25.0)
    assert s["progress_ratio"] == pytest.approx(0.5)
    assert s["collision"] == 0.0 and s["offroad"] == 0.0 and s["comfort_ratio"] == 1.0
    assert s["lane_keeping"] == 1.0 and s["min_ttc_s"] == 3.0
    assert s["score"] == pytest.approx(1.0)
    assert np.isnan(s["forecast_minADE"]) and s["forecast_count"] == 0.0


def test_collision_gates_the_composite_score():
    road = RoadContext(straight_road())
    scorer = EpisodeScorer()
    scorer.reset(road, 0.1)
    parked = np.array([[30.0, 0.0, 0.0, 4.0, 1.8]])
    for k in range(30):
        step = scorer.update(
            _frame(0.1 * (k + 1), 20.0 + k * 0.3, speed=3.0, agents=parked, road=road)
        )
    s = scorer.summary()
    assert s["collision"] == 1.0 and step["collision"] == 1.0
    assert 0.0 < s["collision_time_s"] < 3.0
    assert s["ttc_below_s"] > 0.0 and s["min_ttc_s"] < 1.5
    assert s["score"] == 0.0
    assert composite_score({**s, "collision": 0.0}, s["duration_s"]) > 0.0


def test_comfort_catches_harsh_braking():
    road = RoadContext(straight_road())
    metric = SAFETY_METRICS.get("comfort")()
    metric.reset(road, 0.1)
    x, v = 10.0, 10.0
    flags = []
    for k in range(40):
        v = max(0.0, v - (0.8 if k >= 20 else 0.0))  # 8 m/s² braking from step 20
        x += v * 0.1
        flags.append(metric.update(_frame(0.1 * k, x, speed=v, road=road))["comfortable"])
    assert all(flags[:20]) and not all(flags[20:])
    assert metric.summary()["comfort_ratio"] < 1.0


def test_forecasts_are_scored_against_what_happened_horizon_steps_later():
    road = RoadContext(straight_road())
    metric = SAFETY_METRICS.get("forecast")()
    metric.reset(road, 0.1)
    f = 5
    # Agent 0 moves at 1 m per step; agent 1 exists only for 3 steps.
    scored = []
    for k in range(12):
        agents = np.array([[100.0 + k, 0, 0, 4, 2], [50.0, 0, 0, 4, 2]])
        ids = np.array([0, 1])
        if k >= 3:
            agents, ids = agents[:1], ids[:1]
        truth = 100.0 + k + np.arange(1, f + 1)
        loc = np.zeros((len(ids), 2, f, 2))
        loc[:, 0, :, 0] = truth  # mode 0 exact for agent 0
        loc[:, 1, :, 0] = truth + 3.0
        frame = SafetyFrame(
            time=0.1 * k,
            ego_box=np.array([0.0, 0, 0, 4, 2]),
            ego_velocity=np.zeros(2),
            ego_speed=0.0,
            agent_ids=ids,
            agent_boxes=agents,
            agent_velocity=np.zeros((len(ids), 2)),
            lane=road.match(np.zeros(2), 0.0),
            forecast=ForecastRecord(ids=ids, loc=loc),
        )
        scored.append(metric.update(frame))
    assert all(s["forecast_count"] == 0.0 for s in scored[:f])
    assert scored[f]["forecast_count"] == 1.0  # agent 1 left: only agent 0 scored
    assert scored[f]["forecast_minADE"] == pytest.approx(0.0)
    summary = metric.summary()
    assert summary["forecast_count"] == 12 - f
    assert summary["forecast_minFDE"] == pytest.approx(0.0) and summary["forecast_MR"] == 0.0
