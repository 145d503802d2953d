"""`map_update_s`: perception runs every k steps, the map is carried by the ego's motion."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import simbench.env  # noqa: F401  (registers the ids)
from simbench.data.map_estimate import MapEstimate
from simbench.env.perception.map_estimators import carry_map
from simbench.errors import ConfigError
from simbench.geometry import ego_to_world
from tests.test_env import SMALL


def _estimate(rng: np.random.Generator, e: int = 3, n: int = 4, r: int = 2) -> MapEstimate:
    a = rng.normal(size=(e, n, 2, 2))
    return MapEstimate(
        classes=np.arange(e, dtype=np.int64),
        scores=np.ones(e, np.float32),
        mean=rng.normal(scale=10.0, size=(e, n, 2)).astype(np.float32),
        point_cov=(a @ np.swapaxes(a, -1, -2)).astype(np.float32),
        lowrank=rng.normal(size=(e, n, 2, r)).astype(np.float32),
    )


def test_carry_map_keeps_the_world_geometry_and_the_law() -> None:
    rng = np.random.default_rng(0)
    est = _estimate(rng)
    seen, now = np.array([3.0, -2.0, 0.4]), np.array([10.0, 1.5, 1.1])
    moved = carry_map(est, seen, now)
    # the same points in the world
    np.testing.assert_allclose(
        ego_to_world(moved.mean.astype(np.float64), now),
        ego_to_world(est.mean.astype(np.float64), seen),
        atol=1e-4,
    )
    # the same law: the variance along a world direction u is the same in either frame
    u_world = np.array([0.6, 0.8])
    for pose, e in ((seen, est), (now, moved)):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        u = np.array([c * u_world[0] + s * u_world[1], -s * u_world[0] + c * u_world[1]])
        var = np.einsum("i,enij,j->en", u, e.point_cov, u)
        low = np.einsum("i,enir->enr", u, e.lowrank)
        if pose is seen:
            ref_var, ref_low = var, (low**2).sum(-1)
        else:
            np.testing.assert_allclose(var, ref_var, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose((low**2).sum(-1), ref_low, rtol=1e-4, atol=1e-4)
    # there and back is the identity; no motion, no change
    back = carry_map(moved, now, seen)
    np.testing.assert_allclose(back.mean, est.mean, atol=1e-4)
    np.testing.assert_allclose(back.lowrank, est.lowrank, atol=1e-4)
    assert carry_map(est, seen, seen.copy()) is est


def test_perception_runs_every_map_update_and_the_map_follows_the_ego() -> None:
    env = gym.make(
        "simbench/ClosedLoop-v0",
        config={**SMALL, "map_update_s": 0.5, "map_estimator": "oracle", "episode_s": 1.5},
    )
    u = env.unwrapped
    calls = []
    real = u._estimator.estimate

    def counting(*args, **kwargs):
        calls.append(u._steps)
        return real(*args, **kwargs)

    u._estimator.estimate = counting
    env.reset(seed=3)
    raw, seen = u._map
    made = ego_to_world(raw.mean.reshape(-1, 2).astype(np.float64), seen)
    for _ in range(1, 5):  # between perception frames the map is carried, not re-made
        obs, *_ = env.step(np.array([0.5, 0.0]))
        assert u._map[1] is seen
        m = obs["map_mask"] > 0
        world = ego_to_world(obs["map_points"][m].reshape(-1, 2).astype(np.float64), u._ego[:3])
        gap = np.linalg.norm(world[:, None] - made[None], axis=-1).min(1)
        assert gap.max() < 1e-3
    env.step(np.array([0.5, 0.0]))
    assert calls == [0, 5]
    env.close()


def test_map_update_s_must_be_whole_steps() -> None:
    with pytest.raises(ConfigError, match="map_update_s = 0.25 must be a whole number"):
        gym.make("simbench/ClosedLoop-v0", config={**SMALL, "map_update_s": 0.25})
