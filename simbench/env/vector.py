"""A vector env of closed-loop envs, one per worker process, whose learned models are batched.

    import gymnasium as gym
    import simbench.env  # registers the ids and their vector entry points

    envs = gym.make_vec("simbench/ClosedLoop-v0", num_envs=8, config={...})

`gym.make_vec` on a simbench id builds a `ClosedLoopVectorEnv` (its ``vector_entry_point``;
``vectorization_mode="sync"`` or ``"async"`` give gymnasium's own). Each env runs in a worker
process (libsumo allows one simulation per process); a step advances all of them in lockstep
through `ClosedLoopEnv.step_requests`: a worker runs its env's step until it needs a learned
model — the mapper on a perception frame, the predictor every step — and sends that request
here, where the requests of all workers are answered by one forward
(`simbench.env.perception.requests.serve_batch`: the scenes padded to the most agents and map
elements), and the answers go back. Everything else (simulation, corruptor, an observation map,
constant-velocity forecasts, resets) runs in the workers as in `ClosedLoopEnv`.

Determinism: an env's episode depends on its own seed and actions only, and a vector env
repeats its bytes for the same seeds and `num_envs`; but a batched forward sums in another
order than a forward of one scene, so with a trained mapper or predictor an env's map and
forecasts agree with those of a lone `ClosedLoopEnv` on the same seed to float32 rounding,
not bit for bit (`tests/test_env_vector.py` bounds the difference). Without a learned model
nothing is batched and the observations are the lone env's, bit for bit.

An error in an env (a bad action, a simulator failure that `truncate_on_simulator_error` does
not absorb) closes the vector env and is raised here with the env's index.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from copy import deepcopy
from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import (
    batch_space,
    create_shared_memory,
    iterate,
    read_from_shared_memory,
    write_to_shared_memory,
)

from simbench.env.env import ClosedLoopEnv, HighwayClosedLoopEnv, SumoClosedLoopEnv
from simbench.env.errors import EpisodeStateError, InvalidActionError
from simbench.env.perception.requests import ForecastRequest, MapRequest, Request, serve_batch
from simbench.errors import ConfigError, SimbenchError

_KINDS = {"map": MapRequest, "forecast": ForecastRequest}


def _remote(request: Request) -> tuple[str, tuple] | None:
    """(kind, arguments) of a request for a batched model (answered by the parent), else None."""
    if isinstance(request, MapRequest) and request.estimator.batched:
        return "map", (request.patch, request.observation, request.rank)
    if isinstance(request, ForecastRequest) and request.forecaster.batched:
        return "forecast", (request.history, request.estimate)
    return None


def _worker(
    conn: Any,
    env_class: type[ClosedLoopEnv],
    config: dict[str, Any] | None,
    index: int,
    shared: Any,
) -> None:
    """A worker's loop: build the env, then answer "reset" / "step" / "close" commands; each
    observation goes to slot `index` of the `shared` buffer, the rest of the result by pipe."""
    env = None
    try:
        env = env_class(config)
        conn.send(("ready", None))
        while True:
            command, args = conn.recv()
            if command == "close":
                break
            if command == "reset":
                obs, info = env.reset(seed=args[0], options=args[1])
                write_to_shared_memory(env.observation_space, index, obs, shared)
                conn.send(("done", info))
                continue
            steps = env.step_requests(args)
            try:
                request = next(steps)
                while True:
                    remote = _remote(request)
                    if remote is None:
                        answer = request.serve()
                    else:
                        conn.send(("request", remote))
                        answer = conn.recv()
                    request = steps.send(answer)
            except StopIteration as stop:
                obs, *rest = stop.value
                write_to_shared_memory(env.observation_space, index, obs, shared)
                conn.send(("done", tuple(rest)))
    except (KeyboardInterrupt, EOFError):
        return  # interrupted, or the parent went away: close quietly (finally)
    except Exception as exc:  # reported to the parent, which closes the vector env
        try:
            conn.send(("error", exc))
        except Exception:  # not picklable: its text
            conn.send(("error", SimbenchError(f"{type(exc).__name__}: {exc}")))
    finally:
        if env is not None:
            env.close()
        conn.close()


class ClosedLoopVectorEnv(VectorEnv):
    """`num_envs` envs of `env_class` on one `config`, each in a worker process (module
    docstring). autoreset_mode: as for gymnasium's vector envs (default: next step);
    copy: return a copy of the batched observation (else the same buffer every step);
    context: the multiprocessing start method, default "spawn": a forked worker would inherit
    this process's libsumo simulation and OpenMP threads, neither safe after a fork (a
    script that builds a vector env therefore needs the ``if __name__ == "__main__"`` guard)."""

    env_class: ClassVar[type[ClosedLoopEnv]] = ClosedLoopEnv

    def __init__(
        self,
        num_envs: int,
        config: dict[str, Any] | None = None,
        autoreset_mode: str | AutoresetMode = AutoresetMode.NEXT_STEP,
        copy: bool = True,
        context: str = "spawn",
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ConfigError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        try:
            self.autoreset_mode = AutoresetMode(autoreset_mode)
        except ValueError:
            known = ", ".join(m.value for m in AutoresetMode)
            raise ConfigError(
                f"autoreset_mode must be one of {known}, got {autoreset_mode!r}"
            ) from None
        # The served models and the spaces; this env never resets, so it starts no simulator.
        self._models = self.env_class(config)
        self.num_envs = num_envs
        self.copy = copy
        self.metadata = {**self._models.metadata, "autoreset_mode": self.autoreset_mode}
        self.single_observation_space = self._models.observation_space
        self.single_action_space = self._models.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._autoreset_envs = np.zeros(num_envs, bool)
        self._closed = False
        ctx = mp.get_context(context)
        # The workers write their observations here; the batch is a view of it.
        shared = create_shared_memory(self.single_observation_space, num_envs, ctx)
        self._observations = read_from_shared_memory(
            self.single_observation_space, shared, num_envs
        )
        self._conns, self._processes = [], []
        for i in range(num_envs):
            parent, child = ctx.Pipe()
            process = ctx.Process(
                target=_worker, args=(child, self.env_class, config, i, shared), daemon=True
            )
            process.start()
            child.close()
            self._conns.append(parent)
            self._processes.append(process)
        for i in range(num_envs):
            self._receive(i)

    # --- gymnasium API ----------------------------------------------------------------------
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Reset every env (seed: one int, env i gets seed + i; or one per env), or those of
        ``options["reset_mask"]``; the other options go to every env's `reset`."""
        self._check_open()
        if seed is None or isinstance(seed, int):
            seeds = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ConfigError(f"reset got {len(seeds)} seeds for {self.num_envs} envs")
        options = dict(options or {})
        mask = np.asarray(options.pop("reset_mask", np.ones(self.num_envs, bool)), bool)
        if mask.shape != (self.num_envs,):
            raise ConfigError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
        chosen = np.flatnonzero(mask)
        for i in chosen:
            self._conns[i].send(("reset", (seeds[i], options or None)))
        infos: dict[str, Any] = {}
        for i in chosen:
            infos = self._add_info(infos, self._receive(i), int(i))
            self._autoreset_envs[i] = False
        return self._out(self._observations), infos

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Step every env (an env that ended last step is reset instead, next-step autoreset)
        with its model requests batched (module docstring)."""
        self._check_open()
        actions = np.asarray(actions, np.float64)
        if actions.shape != self.action_space.shape:
            raise InvalidActionError(
                f"actions must have shape {self.action_space.shape} (one action per env), got "
                f"{actions.shape}"
            )
        reset_now = self._autoreset_envs.copy()
        if self.autoreset_mode == AutoresetMode.DISABLED and reset_now.any():
            raise EpisodeStateError(
                f"envs {np.flatnonzero(reset_now).tolist()} have ended: reset them first "
                "(autoreset_mode is disabled)"
            )
        if self.autoreset_mode != AutoresetMode.NEXT_STEP:
            reset_now[:] = False
        for i, action in enumerate(iterate(self.action_space, actions)):
            if reset_now[i]:
                self._conns[i].send(("reset", (None, None)))
            else:
                self._conns[i].send(("step", np.asarray(action)))
        results = self._run_lockstep()
        rewards = np.zeros(self.num_envs)
        terminated = np.zeros(self.num_envs, bool)
        truncated = np.zeros(self.num_envs, bool)
        infos: dict[str, Any] = {}
        for i in range(self.num_envs):
            if reset_now[i]:
                info = results[i]
            else:
                rewards[i], terminated[i], truncated[i], info = results[i]
            if self.autoreset_mode == AutoresetMode.SAME_STEP and (terminated[i] or truncated[i]):
                final = {k: v[i].copy() for k, v in self._observations.items()}
                infos = self._add_info(infos, {"final_obs": final, "final_info": info}, i)
                self._conns[i].send(("reset", (None, None)))
                info = self._receive(i)
            infos = self._add_info(infos, info, i)
        self._autoreset_envs = terminated | truncated
        return self._out(self._observations), rewards, terminated, truncated, infos

    def close_extras(self, **kwargs: Any) -> None:
        """Stop the workers (each closes its env and simulator)."""
        if self._closed:
            return
        self._closed = True
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):  # a worker already gone
                conn.send(("close", None))
        for process in self._processes:
            process.join(timeout=10.0)
            if process.is_alive():
                process.terminate()
        for conn in self._conns:
            conn.close()
        self._models.close()

    # --- internals --------------------------------------------------------------------------
    def _run_lockstep(self) -> dict[int, Any]:
        """Answer the workers' model requests, batched, until every one has sent its result."""
        results: dict[int, Any] = {}
        active = list(range(self.num_envs))
        while active:
            requests, waiting = [], []
            for i in active:
                tag, payload = self._receive(i, requests_ok=True)
                if tag == "done":
                    results[i] = payload
                else:
                    kind, args = payload
                    server = self._models._estimator if kind == "map" else self._models._forecaster
                    requests.append(_KINDS[kind](server, *args))
                    waiting.append(i)
            if requests:
                for i, answer in zip(waiting, serve_batch(requests), strict=True):
                    self._conns[i].send(answer)
            active = waiting
        return results

    def _receive(self, i: int, requests_ok: bool = False) -> Any:
        """Worker `i`'s next message: its payload (tagged, with `requests_ok`); an error there
        closes the vector env and is raised here."""
        try:
            tag, payload = self._conns[i].recv()
        except (EOFError, OSError):
            tag, payload = "error", SimbenchError("its worker process died")
        if tag == "error":
            self._terminate()
            try:
                error = type(payload)(f"env {i} of the vector env: {payload}")
            except Exception:
                error = SimbenchError(f"env {i} of the vector env: {payload}")
            raise error from None
        if requests_ok:
            return tag, payload
        return payload

    def _terminate(self) -> None:
        """Stop the workers at once (after an error: some may wait for an answer)."""
        self._closed = self.closed = True
        for process in self._processes:
            process.terminate()
            process.join(timeout=10.0)
        for conn in self._conns:
            conn.close()
        self._models.close()

    def _check_open(self) -> None:
        if self._closed:
            raise SimbenchError("the closed-loop vector env is closed")

    def _out(self, observations: Any) -> Any:
        return deepcopy(observations) if self.copy else observations


class SumoClosedLoopVectorEnv(ClosedLoopVectorEnv):
    """The vector env of simbench/ClosedLoop-SUMO-v0."""

    env_class = SumoClosedLoopEnv


class HighwayClosedLoopVectorEnv(ClosedLoopVectorEnv):
    """The vector env of simbench/ClosedLoop-Highway-v0."""

    env_class = HighwayClosedLoopEnv


__all__ = ["ClosedLoopVectorEnv", "HighwayClosedLoopVectorEnv", "SumoClosedLoopVectorEnv"]
