"""The vector env: envs in worker processes, their learned models' calls batched here."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import simbench.env  # noqa: F401  (registers the ids)
from simbench.env import ClosedLoopEnv
from simbench.env.errors import EpisodeStateError, InvalidActionError
from simbench.env.vector import ClosedLoopVectorEnv
from simbench.errors import ConfigError, SimbenchError
from tests.test_env_models import SMALL  # 1-s episodes, small spaces

SEEDS = [3, 4]


def _actions(steps: int) -> np.ndarray:
    """(steps, 2 envs, 2) fixed actions: env 0 speeds up and steers a little, env 1 brakes."""
    k = np.arange(steps)[:, None]
    return np.stack(
        [np.concatenate([0.5 + 0 * k, 0.02 + 0 * k], 1), np.concatenate([-1.0 + 0 * k, 0 * k], 1)],
        1,
    ).astype(np.float32)


def _lone(config: dict, seed: int, actions: np.ndarray) -> list[dict]:
    """The observations of a lone env on `seed` driven by `actions`, reset (unseeded, as the
    vector env's next-step autoreset does) when its episode ends."""
    env = ClosedLoopEnv(config)
    obs, _ = env.reset(seed=seed)
    out, done = [obs], False
    for action in actions:
        if done:
            obs, _ = env.reset()
            done = False
        else:
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        out.append(obs)
    env.close()
    return out


def _vector(config: dict, actions: np.ndarray) -> tuple[list[dict], ClosedLoopVectorEnv]:
    envs = gym.make_vec("simbench/ClosedLoop-v0", num_envs=2, config=config)
    obs, _ = envs.reset(seed=SEEDS)
    out = [obs]
    for action in actions:
        obs, *_ = envs.step(action)
        out.append(obs)
    return out, envs


@pytest.mark.slow
def test_make_vec_gives_the_batched_vector_env_and_checks_its_arguments():
    envs = gym.make_vec("simbench/ClosedLoop-v0", num_envs=2, config=SMALL)
    assert isinstance(envs, ClosedLoopVectorEnv)
    assert envs.observation_space["map_points"].shape == (2, 8, 20, 2)
    assert envs.action_space.shape == (2, 2)
    envs.reset(seed=0)
    with pytest.raises(InvalidActionError, match=r"shape \(2, 2\)"):
        envs.step(np.zeros(2))
    obs, reward, terminated, truncated, info = envs.step(np.zeros((2, 2)))
    assert envs.observation_space.contains(obs) and reward.shape == (2,)
    assert terminated.shape == truncated.shape == (2,) and info["time_s"].tolist() == [0.1, 0.1]
    with pytest.raises(InvalidActionError, match="env 1 of the vector env: action must be finite"):
        envs.step(np.array([[0.0, 0.0], [np.nan, 0.0]]))
    with pytest.raises(SimbenchError, match="closed"):  # an env's error closed it
        envs.step(np.zeros((2, 2)))
    envs.close()
    with pytest.raises(ConfigError, match="num_envs"):
        ClosedLoopVectorEnv(0, SMALL)
    with pytest.raises(ConfigError, match="autoreset_mode must be one of NextStep"):
        ClosedLoopVectorEnv(1, SMALL, autoreset_mode="same_step")
    sync = gym.make_vec(
        "simbench/ClosedLoop-v0", num_envs=1, vectorization_mode="sync", config=SMALL
    )
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    sync.close()


def test_without_learned_models_each_env_repeats_a_lone_env_bit_for_bit():
    """Observation map and constant velocity: nothing is batched; 12 steps of 1-s episodes
    cover the next-step autoreset."""
    config = {**SMALL, "map_estimator": "observation"}
    actions = _actions(12)
    vector, envs = _vector(config, actions)
    envs.close()
    for i, seed in enumerate(SEEDS):
        lone = _lone(config, seed, actions[:, i])
        for k, obs in enumerate(lone):
            for key, value in obs.items():
                assert np.array_equal(vector[k][key][i], value), (i, k, key)


@pytest.mark.slow
def test_learned_models_get_one_forward_per_round_equal_to_a_lone_env(
    mapper_run, predictor_run, one_torch_thread
):
    config = {
        **SMALL,
        "map_estimator": "mapper",
        "mapper_run": str(mapper_run),
        "min_score": 0.0,
        "forecaster": "predictor",
        "predictor_run": str(predictor_run),
    }
    actions = _actions(4)
    envs = gym.make_vec("simbench/ClosedLoop-v0", num_envs=2, config=config)
    batches = {"mapper": [], "predictor": []}
    for name, model in (
        ("mapper", envs._models._estimator.model),
        ("predictor", envs._models._forecaster.model),
    ):
        forward = model.forward

        def counted(first, *args, _forward=forward, _name=name, **kwargs):
            size = first.history.shape[0] if _name == "predictor" else first.shape[0]
            batches[_name].append(size)
            return _forward(first, *args, **kwargs)

        model.forward = counted
    obs, _ = envs.reset(seed=SEEDS)  # resets are served in the workers, one by one
    vector = [obs]
    for action in actions:
        obs, *_ = envs.step(action)
        vector.append(obs)
    envs.close()
    # Perception every step (map_update_s = 0.1): one mapper and one predictor forward a step.
    assert batches == {"mapper": [2] * 4, "predictor": [2] * 4}
    worst = {}
    for i, seed in enumerate(SEEDS):
        lone = _lone(config, seed, actions[:, i])
        for k, obs in enumerate(lone):
            for key, value in obs.items():
                got = vector[k][key][i]
                if np.issubdtype(value.dtype, np.floating):
                    worst[key] = max(worst.get(key, 0.0), float(np.abs(got - value).max()))
                else:
                    assert np.array_equal(got, value), (i, k, key)
    # The scenes are padded to each other's size: equal up to float32 rounding.
    assert max(worst.values()) < 1e-4, worst
    assert torch.get_num_threads() == 1


def test_same_step_autoreset_keeps_the_final_observation_and_reset_mask_resets_only_those():
    config = {**SMALL, "map_estimator": "observation"}
    envs = ClosedLoopVectorEnv(2, config, autoreset_mode=AutoresetMode.SAME_STEP)
    first, _ = envs.reset(seed=SEEDS)
    actions = _actions(10)
    lone = [_lone(config, seed, actions[:, i]) for i, seed in enumerate(SEEDS)]
    ended = set()
    for k, action in enumerate(actions):
        obs, _, terminated, truncated, info = envs.step(action)
        for i in np.flatnonzero(terminated | truncated):
            assert info["_final_obs"][i] and info["final_info"]["_episode"][i]
            if i not in ended:  # the first end: the lone env's observation of that step
                for key, value in lone[i][k + 1].items():
                    assert np.array_equal(info["final_obs"][i][key], value), (i, key)
                assert not np.array_equal(obs["ego"][i], lone[i][k + 1]["ego"])  # a new one
            ended.add(int(i))
    assert ended == {0, 1}  # 1-s episodes: both ended within the 10 steps
    # Reset env 1 alone, on its first seed again: env 0 keeps its observation.
    before = obs["ego"][0].copy()
    again, infos = envs.reset(seed=SEEDS, options={"reset_mask": np.array([False, True])})
    assert np.array_equal(again["ego"][0], before)
    assert np.array_equal(again["ego"][1], first["ego"][1])
    assert infos["_time_s"].tolist() == [False, True]
    with pytest.raises(ConfigError, match="reset_mask"):
        envs.reset(options={"reset_mask": np.array([True])})
    envs.close()


def test_disabled_autoreset_refuses_to_step_an_ended_env():
    envs = ClosedLoopVectorEnv(
        1, {**SMALL, "episode_s": 0.2}, autoreset_mode=AutoresetMode.DISABLED
    )
    envs.reset(seed=0)
    for _ in range(2):
        *_, truncated, _ = envs.step(np.zeros((1, 2)))
    assert truncated.all()
    with pytest.raises(EpisodeStateError, match=r"envs \[0\] have ended"):
        envs.step(np.zeros((1, 2)))
    envs.reset(seed=0)
    envs.step(np.zeros((1, 2)))
    envs.close()
