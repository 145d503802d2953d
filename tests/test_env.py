"""Closed-loop env: gymnasium API (check_env on every id), seeding, spaces, bad input, faults."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import simbench.env
from simbench.env.errors import EpisodeStateError, InvalidActionError, SimulatorError
from simbench.errors import ConfigError, SimbenchError

# A two-block procedural road, built once per process (road_seed), short SUMO warm-up, small
# spaces: every reset costs a few tenths of a second.
SMALL = {
    "road_source": "procedural",
    "road_params": {"num_blocks": 2},
    "road_seed": 0,
    "episode_s": 2.0,
    "traffic": {"warmup_s": 3.5, "insertion_rate": 1.0},
    "max_agents": 4,
    "max_map_elements": 8,
    "map_rank": 2,
    "num_modes": 2,
}
HIGHWAY = {
    "episode_s": 2.0,
    "max_agents": 4,
    "max_map_elements": 8,
    "map_rank": 2,
    "num_modes": 2,
    "traffic": {"env_config": {"vehicles_count": 5}},
}


def _make(env_id: str = "simbench/ClosedLoop-v0", **changes):
    return gym.make(env_id, config={**SMALL, **changes})


def _children() -> list[int]:
    """Pids of this process's live child processes (from /proc)."""
    me, out = os.getpid(), []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == me and fields[0] != "Z":
                out.append(int(entry.name))
    return out


@pytest.fixture(autouse=True)
def _no_libsumo_left():
    yield
    import gc

    import libsumo

    gc.collect()  # envs of a failed test are collected, which closes their simulation
    assert not libsumo.simulation.isLoaded(), "a test left libsumo running"


@pytest.mark.parametrize(
    "env_id, config",
    [
        ("simbench/ClosedLoop-v0", SMALL),
        ("simbench/ClosedLoop-SUMO-v0", SMALL),
        ("simbench/ClosedLoop-Highway-v0", HIGHWAY),
    ],
)
def test_check_env_passes_for_every_registered_id(env_id, config):
    assert env_id in simbench.env.ENV_IDS
    env = gym.make(env_id, config=config)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    # Left: gymnasium's advice to normalise the (physical-unit) action box, and the small
    # configs' map truncation (max_map_elements = 8 of a patch's ~30 elements).
    assert all(
        "action spaces" in str(w.message) or "more than max_map_elements" in str(w.message)
        for w in caught
    )
    env.close()
    assert _children() == []


def test_default_config_is_a_plain_dict_of_the_id_defaults():
    cfg = simbench.env.SumoClosedLoopEnv.default_config()
    assert cfg["backend"] == "sumo" and cfg["map_estimator"] == "observation"
    assert cfg["action"] == {"max_accel": 3.0, "max_brake": 6.0, "max_steer": 0.5}
    hw = simbench.env.HighwayClosedLoopEnv.default_config()
    assert hw["backend"] == "highway" and hw["road_source"] == "highway"


@pytest.mark.parametrize(
    "config, match",
    [
        ({"no_such_key": 1}, "unknown key 'no_such_key'"),
        ({"max_agents": 0}, "max_agents"),
        ({"map_estimator": "psychic"}, "map_estimator"),
        ({"mapper_run": "/tmp/x"}, "mapper_run is only used with map_estimator"),
        ({"min_score": 0.5}, "min_score is only used with map_estimator"),
        ({"forecaster": "predictor"}, "needs predictor_run"),
        ({"road_params": {"num_blocks": 2}, "road_source": None}, "road_params needs"),
        ({"horizon_s": 0.25}, "whole number"),
        ({"backend": "highway", "traffic": {}}, "runs on road sources highway"),
        ({"traffic": {"warmup": 3}}, "unknown key 'warmup'"),
        ({"action": {"max_steer": 3.0}}, "action.max_steer"),
    ],
)
def test_bad_config_raises_config_error_naming_the_key(config, match):
    with pytest.raises(ConfigError, match=match):
        gym.make("simbench/ClosedLoop-v0", config={**SMALL, **config})


def test_fixed_backend_ids_refuse_another_backend():
    with pytest.raises(ConfigError, match="runs backend 'highway'"):
        gym.make("simbench/ClosedLoop-Highway-v0", config={"backend": "sumo"})


def test_reset_is_seeded_spaces_are_fixed_and_options_are_validated():
    env = _make()
    obs_a, info = env.reset(seed=3)
    assert info["road_seed"] == 0
    obs_b, _ = env.reset(seed=3)
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key])
    obs_c, _ = env.reset(seed=4, options={"traffic_seed": 11, "noise_seed": 5})
    assert env.observation_space.contains(obs_c)
    assert {k: v.shape for k, v in obs_c.items()} == {k: v.shape for k, v in obs_a.items()}
    assert obs_a["map_mask"].sum() > 0 and obs_a["map_mask"].sum() <= 8
    with pytest.raises(ConfigError, match="unknown reset option 'road'"):
        env.reset(options={"road": 1})
    with pytest.raises(ConfigError, match="integer >= 0"):
        env.reset(options={"noise_seed": -1})
    env.close()


def test_same_seed_and_actions_give_the_same_episode():
    env = _make(episode_s=1.0)
    runs = []
    for _ in range(2):
        obs, _ = env.reset(seed=7)
        trace = [obs["map_points"].copy()]
        done = False
        while not done:
            obs, reward, term, trunc, info = env.step(np.array([0.5, 0.02]))
            trace.append(obs["forecast_loc"].copy())
            done = term or trunc
        runs.append((trace, reward, info["episode"]))
    for a, b in zip(runs[0][0], runs[1][0]):
        np.testing.assert_array_equal(a, b)
    assert runs[0][1] == runs[1][1]
    first, second = runs[0][2], runs[1][2]
    assert first.keys() == second.keys()
    for key in first:  # nan (no forecast scored yet in 1 s) equals nan here
        assert first[key] == second[key] or (
            first[key] != first[key] and second[key] != second[key]
        )
    env.close()


def test_observation_reports_the_map_and_forecasts_in_the_ego_frame():
    env = _make(map_estimator="oracle", forecaster="oracle", include_agent_states=True)
    obs, _ = env.reset(seed=1)
    u = env.unwrapped
    speed = obs["ego"][0]
    assert speed == pytest.approx(u._ego[3], rel=1e-6)
    # The oracle map has no uncertainty; the GT centerline passes near the ego.
    m = obs["map_mask"] > 0
    assert not obs["map_point_cov"][m].any() and not obs["map_lowrank"][m].any()
    cl = obs["map_points"][m][obs["map_class"][m] == 3]
    assert np.linalg.norm(cl, axis=-1).min() < 2.0
    a = obs["agent_mask"] > 0
    if a.any():
        # Oracle futures are constant velocity of the true state: the first step moves
        # 0.1 s along the reported velocity.
        state = obs["agent_state"][a]
        np.testing.assert_allclose(
            obs["forecast_loc"][a][:, 0, 0], state[:, :2] + 0.1 * state[:, 3:], atol=1e-4
        )
        np.testing.assert_allclose(obs["forecast_prob"][a].sum(1), 1.0, atol=1e-6)
    env.close()


def test_observation_uncertainty_switches():
    obs = {}
    for mode in ("full", "diag", "none"):
        env = _make(map_uncertainty=mode)
        obs[mode], _ = env.reset(seed=2)
        env.close()
    m = obs["full"]["map_mask"] > 0
    full, diag, none = (obs[k]["map_point_cov"][m] for k in ("full", "diag", "none"))
    assert obs["full"]["map_lowrank"][m].any() and not obs["diag"]["map_lowrank"][m].any()
    np.testing.assert_allclose(
        np.diagonal(diag, axis1=-2, axis2=-1), np.diagonal(full, axis1=-2, axis2=-1)
    )
    assert not diag[..., 0, 1].any() and full[..., 0, 1].any()
    assert not none.any()
    # Same seeds: the same corrupted means whatever reaches the planner of their uncertainty.
    np.testing.assert_array_equal(obs["full"]["map_points"], obs["none"]["map_points"])


def test_actions_are_checked_clipped_and_step_after_the_end_is_an_error():
    env = _make(episode_s=0.3).unwrapped
    with pytest.raises(EpisodeStateError, match="call reset"):
        env.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(InvalidActionError, match="got 3 values"):
        env.step(np.zeros(3))
    with pytest.raises(InvalidActionError):
        env.step("fast")
    obs, *_ = env.step(np.array([0.0, 5.0]))  # steering beyond the box is clipped
    assert obs["ego"][2] == pytest.approx(0.5)
    done = False
    while not done:
        _, _, term, trunc, info = env.step(np.zeros(2))
        done = term or trunc
    assert info["episode"]["reason"] in ("time_limit", "collision", "offroad", "end_of_road")
    assert isinstance(info["episode"]["score"], float)
    with pytest.raises(EpisodeStateError, match="ended"):
        env.step(np.zeros(2))
    obs, _ = env.reset(seed=1)  # reset after the end works
    env.step(np.zeros(2))
    env.close()
    env.close()  # idempotent


def test_sumo_closed_behind_the_envs_back_is_a_clean_error_then_reset_recovers():
    import libsumo

    env = _make(episode_s=1.0).unwrapped
    env.reset(seed=0)
    libsumo.close()
    with pytest.raises(SimulatorError, match="call reset"):
        env.step(np.zeros(2))
    with pytest.raises(EpisodeStateError):
        env.step(np.zeros(2))
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(np.zeros(2))
    assert env.observation_space.contains(obs)
    env.close()
    assert not libsumo.simulation.isLoaded()


def test_one_libsumo_per_process_is_enforced_and_released():
    first, second = _make().unwrapped, _make().unwrapped
    first.reset(seed=0)
    with pytest.raises(SimbenchError, match="one per process"):
        second.reset(seed=0)
    first.close()
    second.reset(seed=0)
    del second  # dropped without close(): its simulation is released when collected
    import gc

    import libsumo

    gc.collect()
    assert not libsumo.simulation.isLoaded()
    assert _children() == []


def test_highway_backend_moves_the_ego_by_the_bicycle_model():
    env = gym.make("simbench/ClosedLoop-Highway-v0", config=HIGHWAY).unwrapped
    env.reset(seed=0)
    before = env._ego.copy()
    env.step(np.array([1.0, 0.0]))
    expected = env.config.kinematics.step(before, 1.0, 0.0, 0.1)
    np.testing.assert_allclose(env._ego, expected)
    # highway-env's own ego (the puppet, y mirrored) sits exactly there.
    puppet = env._backend._ego
    np.testing.assert_allclose(puppet.position, [expected[0], -expected[1]])
    env.close()


@pytest.mark.slow
def test_ppo_trains_on_the_flattened_env(tmp_path):
    sb3 = pytest.importorskip("stable_baselines3")
    import torch
    from gymnasium.wrappers import FlattenObservation
    from stable_baselines3.common.logger import configure

    env = FlattenObservation(_make(map_estimator="oracle", episode_s=10.0))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny networks: threads only add overhead
    try:
        model = sb3.PPO(
            "MlpPolicy",
            env,
            n_steps=500,
            batch_size=250,
            n_epochs=1,
            policy_kwargs={"net_arch": [32]},
            seed=0,
            device="cpu",
        )
        model.set_logger(configure(str(tmp_path), []))  # else an SB3-<date> folder in /tmp
        model.learn(total_timesteps=2000)
    finally:
        torch.set_num_threads(threads)
    assert model.num_timesteps >= 2000
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert env.action_space.contains(action)
    env.close()
