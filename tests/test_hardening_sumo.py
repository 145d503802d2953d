"""SUMO hardening (issue 16): the libsumo segfault's sequence, the TraCI interface (same
episodes, survives a SUMO crash), deterministic traffic redraws in reset."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest

import simbench.env  # noqa: F401  (registers the ids)
from simbench.env.errors import EpisodeStateError, SimulatorError
from simbench.errors import ConfigError
from simbench.traffic.sumo_connection import SumoStartError, start_sumo
from tests.test_env import SMALL as ENV_SMALL

# The issue's reproduction: one reset and 14 hard-steering actions killed the process (139).
ISSUE_SEED = 1372105830515543087
ISSUE_ACTIONS = [
    [-0.8194333910942078, 0.5],
    [0.03428290784358978, 0.5],
    [-1.312782883644104, 0.5],
    [-0.7963874936103821, -0.5],
    [-1.8490527868270874, 0.10179322957992554],
    [-1.327681064605713, -0.5],
    [1.5893291234970093, -0.5],
    [-1.0791460275650024, -0.2964014410972595],
    [1.0737661123275757, 0.5],
    [1.1281521320343018, 0.5],
    [-0.9057823419570923, 0.5],
    [0.2690242528915405, -0.5],
    [0.05927324667572975, 0.5],
    [0.3568049371242523, 0.5],
]
# test_env's small scenario, with 1 s episodes.
SMALL = {**ENV_SMALL, "episode_s": 1.0}


def _small(**traffic: object) -> gym.Env:
    return gym.make(
        "simbench/ClosedLoop-v0", config={**SMALL, "traffic": {**SMALL["traffic"], **traffic}}
    )


@pytest.mark.parametrize("interface", ["libsumo", "traci"])
def test_the_issues_segfault_sequence_runs_through_in_a_fresh_process(interface):
    # A subprocess: a segfault fails this test instead of killing pytest.
    script = textwrap.dedent(
        f"""
        import gymnasium as gym, numpy as np, simbench.env
        env = gym.make("simbench/ClosedLoop-v0",
                       config={{"episode_s": 5.0, "traffic": {{"interface": "{interface}"}}}})
        env.reset(seed={ISSUE_SEED})
        for a in {ISSUE_ACTIONS!r}:
            env.step(np.array(a, np.float32))
        env.close()
        print("survived")
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=1800, env=env
    )
    assert done.returncode == 0, (done.returncode, done.stderr[-2000:])
    assert done.stdout.strip().endswith("survived")


def test_the_env_takes_the_ego_over_only_after_sumos_lane_change_ends():
    # The cause of the segfault: the issue's seed hands the ego over while SUMO's continuous
    # lane change (started 0.1 s before the warm-up's end) runs; the warm-up now goes on.
    env = gym.make("simbench/ClosedLoop-v0", config={"episode_s": 5.0}).unwrapped
    env.reset(seed=ISSUE_SEED)
    ls = env._backend._ls
    assert ls.vehicle.getLateralLanePosition("ego") == 0.0
    assert ls.simulation.getTime() > env._backend.config.warmup_s + 1.0  # waited for it
    assert ls.vehicle.getLaneChangeMode("ego") == 0
    env.close()


def test_traci_gives_the_same_episode_as_libsumo():
    runs = []
    for interface in ("libsumo", "traci"):
        env = _small(interface=interface)
        obs, _ = env.reset(seed=3)
        seen = [obs]
        for k in range(8):
            obs, *_ = env.step(np.array([0.5, 0.1 * (-1) ** k], np.float32))
            seen.append(obs)
        env.close()
        runs.append(seen)
    for a, b in zip(*runs, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_traci_survives_a_sumo_crash_and_reset_starts_a_fresh_sumo():
    env = _small(interface="traci").unwrapped
    env.reset(seed=0)
    env.step(np.zeros(2))
    pid = env._backend._ls.pid
    os.kill(pid, signal.SIGSEGV)  # what a segfault inside SUMO does to its process
    with pytest.raises(SimulatorError, match="call reset"):
        env.step(np.zeros(2))
    with pytest.raises(EpisodeStateError):
        env.step(np.zeros(2))
    obs, _ = env.reset(seed=0)
    assert env._backend._ls.pid != pid
    obs, *_ = env.step(np.zeros(2))
    assert env.observation_space.contains(obs)
    child = env._backend._ls._process
    env.close()
    assert child.poll() is not None  # the child is reaped, not left running


def test_traci_envs_are_not_limited_to_one_per_process():
    first, second = _small(interface="traci"), _small(interface="traci")
    first.reset(seed=0)
    second.reset(seed=1)
    # Two SUMO children at once, each stepping its own simulation.
    children = [env.unwrapped._backend._ls._process for env in (first, second)]
    assert children[0].pid != children[1].pid
    assert all(child.poll() is None for child in children)
    for env in (first, second):
        obs, *_ = env.step(np.zeros(2, np.float32))
        assert env.observation_space.contains(obs)
    first.close()
    second.close()
    assert all(child.poll() is not None for child in children)  # both reaped


def test_a_network_that_kills_sumo_is_a_one_line_start_error_under_traci(tmp_path):
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='a'></net>")  # SUMO 1.28 segfaults loading this
    with pytest.raises(SumoStartError, match="signal|Error"):
        start_sumo("traci", ["sumo", "--net-file", str(bad)])


def test_the_interface_is_validated():
    with pytest.raises(ConfigError, match="traffic.sumo.interface"):
        _small(interface="pipe")


def test_reset_redraws_the_traffic_deterministically_instead_of_failing():
    # Seed 43 of the default scenario draws no connected route for the ego first (issue 16).
    env = gym.make("simbench/ClosedLoop-v0", config={"episode_s": 1.0})
    obs_a, info = env.reset(seed=43)
    assert info["traffic_redraws"] == 1
    assert "no route" in info["traffic_redraw_reasons"][0]
    obs_b, again = env.reset(seed=43)
    assert again == info
    for key in obs_a:
        np.testing.assert_array_equal(obs_a[key], obs_b[key], err_msg=key)
    _, plain = env.reset(seed=44)
    assert plain["traffic_redraws"] == 0 and "traffic_redraw_reasons" not in plain
    env.close()


def test_a_sumo_crash_can_end_the_episode_as_truncated_for_rl_trainers():
    config = {**SMALL, "traffic": {**SMALL["traffic"], "interface": "traci"}}
    env = gym.make(
        "simbench/ClosedLoop-v0", config={**config, "truncate_on_simulator_error": True}
    ).unwrapped
    env.reset(seed=0)
    obs, *_ = env.step(np.zeros(2))
    os.kill(env._backend._ls.pid, signal.SIGSEGV)
    again, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert (reward, terminated, truncated) == (0.0, False, True)
    assert info["reason"] == info["episode"]["reason"] == "simulator_error"
    assert "call reset" in info["simulator_error"] and info["episode"]["steps"] == 1
    for key in obs:  # the last observation again
        np.testing.assert_array_equal(again[key], obs[key])
    with pytest.raises(EpisodeStateError):
        env.step(np.zeros(2))
    env.reset(seed=1)
    env.step(np.zeros(2))
    env.close()
