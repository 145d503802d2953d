"""Built-in planner, bicycle model, map estimators and forecasters of the closed-loop env."""

from __future__ import annotations

import numpy as np
import pytest

from simbench.data.map_estimate import MapEstimate
from simbench.env.kinematics import BicycleModel
from simbench.env.perception.forecasters import AgentHistory, ConstantVelocity, OracleVelocity
from simbench.env.perception.map_estimators import (
    ObservationMap,
    _visible_parts,
    lowrank_plus_diagonal,
    point_marginals,
)
from simbench.errors import ConfigError
from simbench.perception.observation import Observation
from simbench.planning.config import PlannerConfig
from simbench.planning.lane import LanePlanner
from simbench.planning.path import reference_path
from simbench.planning.risk import departure_risk
from simbench.roads.types import MapClass

N = 20


def test_bicycle_model_straight_circle_and_no_reverse():
    m = BicycleModel(wheelbase=2.7)
    s = m.step(np.array([0.0, 0.0, 0.0, 10.0]), 1.0, 0.0, 0.1)
    np.testing.assert_allclose(s, [1.005, 0.0, 0.0, 10.1])
    # Constant steering traces a circle of radius l_r / sin β about the turn centre.
    state, delta = np.array([0.0, 0.0, 0.0, 5.0]), 0.2
    radius = 1.35 / np.sin(m.slip_angle(delta))
    beta = m.slip_angle(delta)
    centre = np.array([-radius * np.sin(beta), radius * np.cos(beta)])
    for _ in range(200):
        state = m.step(state, 0.0, delta, 0.1)
    assert np.linalg.norm(state[:2] - centre) == pytest.approx(radius, rel=1e-3)
    assert m.yaw_rate(5.0, delta) == pytest.approx(5.0 / radius)
    stopped = m.step(np.array([0.0, 0.0, 0.0, 0.5]), -6.0, 0.0, 0.1)
    assert stopped[3] == 0.0 and stopped[0] == pytest.approx(0.025)
    batch = m.step(np.zeros((3, 4)), np.array([1.0, 2.0, 3.0]), 0.0, 0.1)
    np.testing.assert_allclose(batch[:, 3], [0.1, 0.2, 0.3])


def test_lowrank_plus_diagonal_is_exact_for_low_rank_structure():
    rng = np.random.default_rng(0)
    d, r = 2 * N, 3
    v = rng.standard_normal((5, d, r))
    cov = 0.01 * np.eye(d) + v @ np.swapaxes(v, 1, 2)
    diag, factor = lowrank_plus_diagonal(cov, 4, floor=0.01)
    rebuilt = diag[:, :, None] * np.eye(d) + factor @ np.swapaxes(factor, 1, 2)
    np.testing.assert_allclose(rebuilt, cov, atol=1e-9)
    # A smaller rank keeps the diagonal exact and D positive.
    diag, factor = lowrank_plus_diagonal(cov, 1, floor=0.01)
    np.testing.assert_allclose(diag + (factor**2).sum(-1), np.diagonal(cov, axis1=1, axis2=2))
    assert (diag >= 0.01 - 1e-12).all()
    blocks = point_marginals(cov)
    np.testing.assert_allclose(blocks[:, 3], cov[:, 6:8, 6:8])


def _observation(points: np.ndarray, cov: np.ndarray, visible: np.ndarray) -> Observation:
    m = len(points)
    return Observation(
        classes=np.full(m, MapClass.BOUNDARY, np.int64),
        points=points,
        visible=visible,
        false_positive=np.zeros(m, bool),
        gt_index=np.arange(m),
        closed=np.zeros(m, bool),
        cov=cov,
        rigid_jacobian=np.zeros((m, 2 * N, 3)),
        rigid_cov=np.zeros((3, 3)),
        ego_pose=np.zeros(3),
        range_limit=100.0,
        occluders=np.zeros((0, 5)),
    )


def test_observation_estimator_keeps_the_longest_visible_run_exactly():
    x = np.linspace(0.0, 19.0, N)
    pts = np.stack([np.stack([x, np.full(N, 2.0)], 1), np.stack([x, np.full(N, -2.0)], 1)])
    cov = np.stack([np.diag(np.linspace(0.01, 0.4, 2 * N))] * 2)
    visible = np.ones((2, N), bool)
    visible[1, :5] = False  # element 1: points 5..19 seen
    obs = _observation(pts, cov, visible)
    means, covs, rows = _visible_parts(obs)
    np.testing.assert_array_equal(rows, [0, 1])
    np.testing.assert_allclose(means[0], pts[0])
    np.testing.assert_allclose(means[1, [0, -1], 0], [5.0, 19.0])
    assert np.allclose(np.diff(means[1, :, 0]), 14.0 / 19.0)
    # Endpoints are the visible end points themselves: their variances carry over.
    np.testing.assert_allclose(
        covs[1][[0, 1, -2, -1], [0, 1, -2, -1]], cov[1].diagonal()[[10, 11, -2, -1]]
    )
    est = ObservationMap(0.0).estimate(None, obs, rank=2)
    assert est.lowrank.shape == (2, N, 2, 2) and (est.scores == 1.0).all()
    visible[0] = False
    visible[0, 3] = True  # one visible point: the element is dropped
    assert len(_visible_parts(_observation(pts, cov, visible))[2]) == 1


def test_constant_velocity_forecasters():
    h = 21
    t = np.arange(h) * 0.1
    pos = np.zeros((2, h, 2))
    pos[1, :, 0] = 10.0 + 3.0 * t  # agent at 3 m/s along x
    hist = AgentHistory(
        position=pos,
        valid=np.ones((2, h), bool),
        heading=np.zeros(2),
        velocity=np.array([[0.0, 0.0], [2.0, 0.0]]),
    )
    empty = MapEstimate(
        np.zeros(0, np.int64),
        np.zeros(0),
        np.zeros((0, N, 2)),
        np.zeros((0, N, 2, 2)),
        np.zeros((0, N, 2, 1)),
    )
    cv = ConstantVelocity(3, 30).forecast(hist, empty)
    assert cv.loc.shape == (1, 3, 30, 2) and cv.prob.tolist() == [[1.0, 0.0, 0.0]]
    np.testing.assert_allclose(cv.loc[0, 0, -1], [pos[1, -1, 0] + 9.0, 0.0])
    # Along-track scales grow faster than cross-track ones.
    assert (cv.scale[0, 0, :, 0] > cv.scale[0, 0, :, 1]).all()
    oracle = OracleVelocity(3, 30).forecast(hist, empty)  # uses the true 2 m/s velocity
    np.testing.assert_allclose(oracle.loc[0, 0, -1], [pos[1, -1, 0] + 6.0, 0.0])


def _road_obs(boundary_sigma: float = 0.0, lowrank: bool = False, agents=()) -> dict:
    """A straight two-lane road in the ego frame: centerline y = 0, boundaries y = ±1.75."""
    e, a, k, f, r = 6, 4, 2, 30, 2
    x = np.linspace(-10.0, 40.0, N)
    lines = [(MapClass.CENTERLINE, 0.0), (MapClass.BOUNDARY, 1.75), (MapClass.BOUNDARY, -1.75)]
    obs = {
        "ego": np.array([8.0, 0.0, 0.0, 0.0, 10.0, 5.0, 1.8], np.float32),
        "route": np.array([25.0, 0.0], np.float32),
        "map_class": np.zeros(e, np.int64),
        "map_score": np.zeros(e, np.float32),
        "map_mask": np.zeros(e, np.int8),
        "map_points": np.zeros((e, N, 2), np.float32),
        "map_point_cov": np.zeros((e, N, 2, 2), np.float32),
        "map_lowrank": np.zeros((e, N, 2, r), np.float32),
        "agent_mask": np.zeros(a, np.int8),
        "agent_size": np.zeros((a, 2), np.float32),
        "forecast_loc": np.zeros((a, k, f, 2), np.float32),
        "forecast_prob": np.zeros((a, k), np.float32),
        "forecast_scale": np.zeros((a, k, f, 2), np.float32),
    }
    for i, (cls, y) in enumerate(lines):
        obs["map_class"][i] = cls
        obs["map_score"][i] = 1.0
        obs["map_mask"][i] = 1
        obs["map_points"][i] = np.stack([x, np.full(N, y)], 1)
        if cls == MapClass.BOUNDARY and boundary_sigma > 0:
            if lowrank:  # a rigid lateral shift of the whole line: L = σ on every y
                obs["map_lowrank"][i, :, 1, 0] = boundary_sigma
            obs["map_point_cov"][i, :, 1, 1] = boundary_sigma**2
            obs["map_point_cov"][i, :, 0, 0] = 1e-6
    for j, (ax, ay, speed) in enumerate(agents):
        t = np.arange(1, f + 1) * 0.1
        obs["agent_mask"][j] = 1
        obs["agent_size"][j] = [4.5, 1.8]
        obs["forecast_loc"][j, :, :, 0] = ax + speed * t
        obs["forecast_loc"][j, :, :, 1] = ay
        obs["forecast_prob"][j] = [1.0, 0.0]
        # The constant-velocity forecaster's scales (simbench.env.perception.forecasters).
        lon, lat = 0.2 + 0.1 * speed * t, 0.1 + (0.05 + 0.02 * speed) * t
        obs["forecast_scale"][j] = np.stack([lon, lat], -1)[None]
    return obs


def test_planner_follows_the_estimated_lane_and_speeds_up():
    planner = LanePlanner(rng=np.random.default_rng(0))
    obs = _road_obs()
    accel, steer = planner.act(obs)
    plan = planner.last_plan
    assert plan.reference_source == "centerline"
    assert abs(np.interp(0.0, plan.reference[:, 0], plan.reference[:, 1])) < 1e-6
    assert accel > 0.0 and abs(steer) < 1e-3
    assert plan.offsets[plan.choice] == 0.0 and plan.targets[plan.choice] == pytest.approx(10.0)
    # Without a centerline: the lane centre 1.75 m from the right boundary.
    no_cl = dict(obs, map_mask=obs["map_mask"].copy())
    no_cl["map_mask"][0] = 0
    ref, source = reference_path(
        no_cl["map_points"][1:3], no_cl["map_class"][1:3], PlannerConfig(), 50.0
    )
    assert source == "boundary" and np.allclose(ref[:, 1], 0.0, atol=1e-6)


def test_planner_brakes_for_a_stopped_car_ahead():
    planner = LanePlanner(rng=np.random.default_rng(0))
    obs = _road_obs(agents=[(14.0, 0.0, 0.0)])
    accel, _ = planner.act(obs)
    plan = planner.last_plan
    assert accel < 0.0
    assert plan.targets[plan.choice] < 8.0
    assert plan.costs["collision"][plan.choice] < plan.costs["collision"].max()
    # A stopped car in the next lane (3.5 m to the left) does not slow the ego down.
    side = LanePlanner(rng=np.random.default_rng(0))
    assert side.act(_road_obs(agents=[(14.0, 3.5, 0.0)]))[0] > 0.0
    chosen = side.last_plan.choice
    assert side.last_plan.costs["collision"][chosen] < 0.05 * side.config.collision_weight


def test_departure_risk_grows_with_map_uncertainty_and_its_structure_matters():
    rng = np.random.default_rng(0)

    def risk(sigma: float, lowrank: bool, offset: float) -> float:
        obs = _road_obs(sigma, lowrank)
        mask = obs["map_mask"] > 0
        t = np.arange(1, 31) * 0.1
        path = np.stack([8.0 * t, np.full(30, offset)], -1)[None]
        return float(
            departure_risk(
                path,
                obs["map_points"][mask].astype(float),
                obs["map_class"][mask],
                obs,
                mask,
                5.0,
                1.8,
                0.1,
                400,
                rng,
            )[0]
        )

    assert risk(0.0, False, 0.0) == 0.0
    assert risk(0.0, False, 0.8) == 1.0  # a deterministic boundary within reach
    # Same per-point marginals; iid points wiggle independently, so over 30 m some point
    # comes closer than a rigidly shifted line does.
    iid, rigid = risk(0.3, False, 0.3), risk(0.3, True, 0.3)
    assert 0.0 < rigid < iid <= 1.0
    assert risk(0.1, True, 0.3) < rigid


def test_planner_config_is_validated():
    with pytest.raises(ConfigError, match="planner.map_samples"):
        LanePlanner({"map_samples": 0})
    with pytest.raises(ConfigError, match="unknown key"):
        LanePlanner({"horizon": 3})


def test_planner_brakes_hard_for_a_queue_that_appears_close():
    # Issue 15: rear-ended queues. At 8 m/s a standing car 6 m ahead (box gap) is beyond the
    # gentle stop (v · 1 s); only the hard stop at max_decel avoids it.
    planner = LanePlanner(rng=np.random.default_rng(0))
    obs = _road_obs(agents=[(10.75, 0.0, 0.0)])
    accel, _ = planner.act(obs)
    plan = planner.last_plan
    per_offset = len(planner.config.speed_factors) + 1
    assert plan.choice % per_offset == per_offset - 1  # the hard stop
    assert plan.speeds[plan.choice][4] == pytest.approx(8.0 - 6.0 * 0.5)
    assert accel <= -planner.config.max_brake_jerk * 0.1 + 1e-6  # the braking jerk applies


def test_planner_risk_is_not_saturated_by_a_queue_alongside_nor_by_a_follower():
    # Cars standing in the next lane and a follower close behind sum to more than 1 for
    # every candidate; a clipped risk could not tell braking for the car ahead from driving on.
    alongside = [(x, 3.3, 0.0) for x in (-4.0, 2.0)] + [(-7.5, 0.0, 8.0)]
    planner = LanePlanner(rng=np.random.default_rng(0))
    obs = _road_obs(agents=[*alongside, (16.0, 0.0, 0.0)])
    accel, _ = planner.act(obs)
    collision = planner.last_plan.costs["collision"]
    assert collision.max() > collision.min() and accel < 0.0
    assert planner.last_plan.targets[planner.last_plan.choice] < 8.0
