"""Paired closed-loop rollouts: several map-source variants on the same episodes, with CIs.

Episode i of every variant uses the same seeds, ``SeedSequence(root, spawn_key=(i,))``: one
for the env (road, traffic, noise and route, see `ClosedLoopEnv.reset`) and one for the
planner's map samples. The planner is `RolloutSpec.planner_name` from `simbench.planning.PLANNERS`
(the built-in lane planner by default), built per episode with `RolloutSpec.planner` as its
config. The variants differ only in how the ego perceives the map, so
differences between them are paired. A worker runs all variants of an episode in turn (their
road is built once, `simbench.env.backends.roads`); episodes are the tasks of a `simbench.executors`
executor (inline for one local worker, else spawned processes or Ray tasks, one libsumo each),
with one BLAS/torch thread, so every episode's result is the same for any number of workers
and either executor.

Summaries: per variant and metric the mean and a 95 % interval over episodes, and the paired
differences against the baseline variant (``observation-iid`` when present, else the first)
with their own intervals (`simbench.metrics.intervals`: Wilson and Newcombe's paired score
interval for rates — per-episode 0/1 outcomes such as collision — which hold at 0 events; the
percentile bootstrap, 2000 resamples seeded by the root seed, for continuous scores). An
episode whose simulator failed (`SimulatorError`) in any variant is recorded with the error
and left out of every variant, so the comparison stays paired; ``failed_episodes`` lists them.
The env of a failed episode is dropped and the next episode gets a fresh one. When every
episode failed there is nothing to summarise: `check_not_all_failed` raises (``simbench
rollout`` exits 2 with one line).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from simbench.config import check_choice, check_range
from simbench.env.backends.base import SimulatorError
from simbench.env.rollouts.journal import RolloutJournal
from simbench.errors import ConfigError, SimbenchError
from simbench.executors import make_executor
from simbench.metrics.intervals import mean_interval, paired_interval
from simbench.planning import DEFAULT_PLANNER, PLANNERS

REPORTED = (
    "score",
    "collision",
    "offroad",
    "red_light",
    "progress_m",
    "progress_ratio",
    "min_ttc_s",
    "ttc_below_s",
    "comfort_ratio",
    "lane_deviation_mean_m",
    "lane_keeping",
    "forecast_minADE",
    "forecast_minFDE",
    "forecast_MR",
    "duration_s",
)
OBSERVATION_VARIANTS = {
    "oracle": {"map_estimator": "oracle", "map_uncertainty": "none"},
    "observation-lrpd": {"map_estimator": "observation", "map_uncertainty": "full"},
    "observation-iid": {"map_estimator": "observation", "map_uncertainty": "diag"},
    "observation-det": {"map_estimator": "observation", "map_uncertainty": "none"},
}
DEFAULT_VARIANTS = ("oracle", "observation-det", "observation-iid", "observation-lrpd")


def variant_config(map_source: str) -> dict[str, Any]:
    """Env config keys of a ``--map-source`` value: one of `OBSERVATION_VARIANTS`, or
    ``mapper:RUN`` (a trained mapper run directory, its full uncertainty)."""
    if map_source in OBSERVATION_VARIANTS:
        return dict(OBSERVATION_VARIANTS[map_source])
    if map_source.startswith("mapper:") and len(map_source) > len("mapper:"):
        run = map_source.split(":", 1)[1]
        return {"map_estimator": "mapper", "mapper_run": run, "map_uncertainty": "full"}
    known = ", ".join([*OBSERVATION_VARIANTS, "mapper:RUN"])
    raise ConfigError(f"unknown map source {map_source!r}; use one of {known}")


def forecaster_config(predictor: str) -> dict[str, Any]:
    """Env config keys of a ``--predictor`` value: ``cv``, ``oracle`` or a predictor run."""
    if predictor == "cv":
        return {"forecaster": "constant_velocity"}
    if predictor == "oracle":
        return {"forecaster": "oracle"}
    return {"forecaster": "predictor", "predictor_run": predictor}


@dataclass(frozen=True)
class RolloutSpec:
    """What to run: variants (name, env config), shared env config, the planner's config
    (`planner`, keys of its `Config`) and name (`planner_name`, in `PLANNERS`)."""

    variants: tuple[tuple[str, dict[str, Any]], ...]
    env_id: str = "simbench/ClosedLoop-v0"
    env_config: dict[str, Any] = field(default_factory=dict)
    planner: dict[str, Any] = field(default_factory=dict)
    episodes: int = 10
    seed: int = 0
    planner_name: str = DEFAULT_PLANNER

    def __post_init__(self) -> None:
        check_choice("planner_name", self.planner_name, PLANNERS.names())
        if not self.variants:
            raise ConfigError("a rollout needs at least one variant")
        names = [n for n, _ in self.variants]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate variants in {names}")
        check_range("episodes", self.episodes, 1, 10_000_000)
        check_range("seed", self.seed, 0, 2**63 - 1)

    def config_of(self, variant: int) -> dict[str, Any]:
        return {**self.env_config, **self.variants[variant][1]}


def episode_seeds(root: int, episode: int) -> tuple[int, int]:
    """(env seed, planner seed) of episode `episode`."""
    env_ss, planner_ss = np.random.SeedSequence(root, spawn_key=(episode,)).spawn(2)
    to_int = lambda ss: int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))  # noqa: E731
    return to_int(env_ss), to_int(planner_ss)


def validate(spec: RolloutSpec) -> None:
    """Build (and close) every variant's env once here, so config errors surface before any
    worker starts."""
    import gymnasium as gym

    import simbench.env  # noqa: F401  (registers the ids)
    from simbench.config import from_dict

    from_dict(PLANNERS.get(spec.planner_name).Config, spec.planner, "planner")
    for v in range(len(spec.variants)):
        gym.make(spec.env_id, config=spec.config_of(v)).close()


# --- workers ----------------------------------------------------------------------------------
_ENVS: dict[str, Any] = {}  # this worker's envs, by id and config


def run_episode(spec: RolloutSpec, episode: int) -> list[dict[str, Any]]:
    """All variants of one episode, in this process: one summary dict per variant."""
    import gymnasium as gym

    import simbench.env  # noqa: F401

    planner_cls = PLANNERS.get(spec.planner_name)
    env_seed, planner_seed = episode_seeds(spec.seed, episode)
    out = []
    for v, (name, _) in enumerate(spec.variants):
        key = json.dumps([spec.env_id, spec.config_of(v)], sort_keys=True, default=str)
        env = _ENVS.get(key)
        if env is None:
            env = _ENVS[key] = gym.make(spec.env_id, config=spec.config_of(v))
        planner = planner_cls.for_env(env, spec.planner, np.random.default_rng(planner_seed))
        start = time.perf_counter()
        row: dict[str, Any] = {"variant": name, "episode": episode, "env_seed": env_seed}
        try:
            obs, _ = env.reset(seed=env_seed)
            done = False
            info: dict[str, Any] = {}
            while not done:
                obs, _, terminated, truncated, info = env.step(planner.act(obs))
                done = terminated or truncated
            row.update(info["episode"])
        except SimulatorError as exc:  # the simulator failed: recorded, the run goes on
            row["failed"] = str(exc)
            # A fresh env for the next episode: gymnasium's passive checker, whose first
            # reset raised, would fail that episode's first step (it kept no reset data).
            del _ENVS[key]
        except SimbenchError as exc:  # say which episode, so that it can be replayed
            raise type(exc)(f"episode {episode} (env seed {env_seed}), {name}: {exc}") from None
        finally:
            env.close()  # frees libsumo for the next variant
        row["wall_s"] = time.perf_counter() - start
        out.append(row)
    return out


def check_not_all_failed(results: list[dict[str, Any]]) -> None:
    """Raise `SimulatorError` when no episode of `results` ran in every variant: there is
    nothing to summarise, and a summary of nothing must not look like a result."""
    failed = [r for r in results if "failed" in r]
    episodes = {r["episode"] for r in results}
    if results and {r["episode"] for r in failed} == episodes:
        first = failed[0]
        raise SimulatorError(
            f"every episode failed ({len(episodes)} of {len(episodes)}); the first, episode "
            f"{first['episode']} ({first['variant']}): {first['failed']}"
        )


def _run_task(args: tuple[RolloutSpec, int]) -> list[dict[str, Any]]:
    return run_episode(*args)


def run_rollouts(
    spec: RolloutSpec,
    workers: int = 1,
    progress: bool = False,
    *,
    executor: str = "local",
    ray_address: str | None = None,
    journal: RolloutJournal | None = None,
) -> list[dict[str, Any]]:
    """Every episode of every variant, in (episode, variant) order whatever `workers` and
    `executor` ("local": inline for one worker, else spawned processes; "ray": Ray tasks on
    `ray_address` or ``$RAY_ADDRESS``, else on a local Ray instance; `simbench.executors`).

    journal: episodes found in it are not run again, and every episode run is recorded in it
    as it finishes (`simbench.env.rollouts.journal`); rows are then in `jsonable` form."""
    check_range("workers", workers, 1, 1024)
    runner = make_executor(executor, workers, address=ray_address)
    validate(spec)
    done = (
        {} if journal is None else {i: journal.done[i] for i in journal.done if i < spec.episodes}
    )
    tasks = [(spec, i) for i in range(spec.episodes) if i not in done]
    it = runner.as_completed(_run_task, tasks)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=len(tasks), desc="episodes", unit="ep")
    for k, rows in it:
        episode = tasks[k][1]
        if journal is not None:
            rows = jsonable(rows)
            journal.record(episode, rows)
        done[episode] = rows
    return [row for i in range(spec.episodes) for row in done[i]]


def jsonable(obj: Any) -> Any:
    """`obj` with non-finite floats (nan: nothing to score, e.g. no forecast matured) as None,
    so that it is strict JSON."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def _num(value: float | None) -> float:
    return float("nan") if value is None else float(value)


def summarize(
    results: list[dict[str, Any]], spec: RolloutSpec, baseline: str | None = None
) -> dict[str, Any]:
    """Per-variant means with 95 % CIs and paired differences against `baseline`."""
    names = [n for n, _ in spec.variants]
    if baseline is None:
        baseline = "observation-iid" if "observation-iid" in names else names[0]
    failed = {r["episode"]: f"{r['variant']}: {r['failed']}" for r in results if "failed" in r}
    table = {
        n: {r["episode"]: r for r in results if r["variant"] == n and r["episode"] not in failed}
        for n in names
    }
    out: dict[str, Any] = {}
    for name in names:
        rows = table[name]
        rng = np.random.default_rng(spec.seed)
        metrics = {}
        for m in REPORTED:
            vals = np.array([_num(rows[e].get(m)) for e in sorted(rows)], np.float64)
            vals = vals[np.isfinite(vals)]
            lo, hi = mean_interval(vals, rng)
            mean = float(vals.mean()) if len(vals) else float("nan")
            metrics[m] = {"mean": mean, "ci95": [lo, hi], "n": len(vals)}
        paired = {}
        if name != baseline:
            base = table[baseline]
            for m in REPORTED:
                eps = sorted(set(rows) & set(base))
                # None or absent (a metric without data in that episode, or one an older
                # journal did not record) drops the pair, as NaN does
                x = np.array([_num(rows[e].get(m)) for e in eps], np.float64)
                y = np.array([_num(base[e].get(m)) for e in eps], np.float64)
                keep = np.isfinite(x) & np.isfinite(y)
                x, y = x[keep], y[keep]
                d = x - y
                lo, hi = paired_interval(x, y, rng)
                paired[m] = {
                    "mean": float(d.mean()) if len(d) else float("nan"),
                    "ci95": [lo, hi],
                    "n": len(d),
                }
        out[name] = {
            "metrics": metrics,
            "reasons": dict(sorted(Counter(r["reason"] for r in rows.values()).items())),
            f"paired_minus_{baseline}": paired,
        }
    return {
        "baseline": baseline,
        "variants": out,
        "failed_episodes": {str(e): msg for e, msg in sorted(failed.items())},
    }


def format_table(
    summary: dict[str, Any], metrics: tuple[str, ...] = ("collision", "offroad", "score")
) -> str:
    """A plain-text table: mean [95 % CI] per variant, and the paired difference vs baseline."""
    base = summary["baseline"]
    header = ["variant", *metrics, *(f"Δ{m} vs {base}" for m in metrics)]
    lines = [" | ".join(header)]
    for name, v in summary["variants"].items():
        cells = [name]
        for m in metrics:
            x = v["metrics"][m]
            cells.append(f"{x['mean']:.3f} [{x['ci95'][0]:.3f}, {x['ci95'][1]:.3f}]")
        paired = v[f"paired_minus_{base}"]
        for m in metrics:
            if m in paired:
                x = paired[m]
                cells.append(f"{x['mean']:+.3f} [{x['ci95'][0]:+.3f}, {x['ci95'][1]:+.3f}]")
            else:
                cells.append("—")
        lines.append(" | ".join(cells))
    return "\n".join(lines)


__all__ = [
    "DEFAULT_VARIANTS",
    "OBSERVATION_VARIANTS",
    "REPORTED",
    "RolloutSpec",
    "check_not_all_failed",
    "episode_seeds",
    "forecaster_config",
    "format_table",
    "jsonable",
    "run_episode",
    "run_rollouts",
    "summarize",
    "variant_config",
]
