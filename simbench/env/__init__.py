"""The closed-loop gymnasium env, registered on import.

    import gymnasium as gym
    import simbench.env  # registers the ids

    env = gym.make("simbench/ClosedLoop-v0", config={"episode_s": 15.0})
    obs, info = env.reset(seed=0)

Ids: ``simbench/ClosedLoop-v0`` (default backend SUMO; ``config["backend"]`` chooses),
``simbench/ClosedLoop-SUMO-v0`` and ``simbench/ClosedLoop-Highway-v0`` (highway-env's
highway-v0 road and traffic). The built-in planner is `simbench.planning.lane.LanePlanner`.
``gym.make_vec(id, num_envs, config=...)`` gives `simbench.env.vector.ClosedLoopVectorEnv`,
which batches a trained mapper's and predictor's calls across its envs.

Here: the env core (`env`, `config`, `spaces`, `errors`, `history`, `kinematics`, `vector`);
`backends/` the traffic simulators and what the env reads of their networks; `perception/`
the map estimators and forecasters; `rollouts/` paired rollouts and ``simbench rollout``.
Planners live below, in `simbench.planning`. Importing the env imports no torch: a trained
mapper or predictor imports it when it is built.
"""

from __future__ import annotations

import gymnasium as gym

from simbench.env.config import ClosedLoopConfig
from simbench.env.env import ClosedLoopEnv, HighwayClosedLoopEnv, SumoClosedLoopEnv

ENV_IDS = {
    "simbench/ClosedLoop-v0": "simbench.env.env:ClosedLoopEnv",
    "simbench/ClosedLoop-SUMO-v0": "simbench.env.env:SumoClosedLoopEnv",
    "simbench/ClosedLoop-Highway-v0": "simbench.env.env:HighwayClosedLoopEnv",
}
# gym.make_vec's default for these ids: the vector env that batches the learned models.
VECTOR_ENTRY_POINTS = {
    "simbench/ClosedLoop-v0": "simbench.env.vector:ClosedLoopVectorEnv",
    "simbench/ClosedLoop-SUMO-v0": "simbench.env.vector:SumoClosedLoopVectorEnv",
    "simbench/ClosedLoop-Highway-v0": "simbench.env.vector:HighwayClosedLoopVectorEnv",
}


def register_envs() -> None:
    """Register the ids with gymnasium (idempotent)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id not in gym.envs.registry:
            gym.register(
                env_id, entry_point=entry_point, vector_entry_point=VECTOR_ENTRY_POINTS[env_id]
            )


register_envs()

__all__ = [
    "ENV_IDS",
    "VECTOR_ENTRY_POINTS",
    "ClosedLoopConfig",
    "ClosedLoopEnv",
    "HighwayClosedLoopEnv",
    "SumoClosedLoopEnv",
    "register_envs",
]
