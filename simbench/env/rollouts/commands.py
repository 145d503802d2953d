"""`simbench rollout`: paired closed-loop rollouts of map-source variants, with 95 % CIs."""

from __future__ import annotations

import argparse
import csv
import io
import json
import time
from pathlib import Path
from typing import Any

from simbench.cli_args import (
    add_defaults_flag,
    add_trust_unverified,
    output_path,
    params_from_args,
    seed_type,
)
from simbench.config import check_range
from simbench.data.pipeline import load_checked_scenario
from simbench.env.rollouts.journal import RolloutJournal, journal_path, rollout_fingerprint
from simbench.env.rollouts.rollout import (
    DEFAULT_VARIANTS,
    REPORTED,
    RolloutSpec,
    check_not_all_failed,
    forecaster_config,
    format_table,
    jsonable,
    run_rollouts,
    summarize,
    variant_config,
)
from simbench.errors import ConfigError
from simbench.executors import add_executor_args
from simbench.io import atomic_write_bytes, atomic_write_json
from simbench.planning import DEFAULT_PLANNER

ENV_IDS = {"sumo": "simbench/ClosedLoop-SUMO-v0", "highway": "simbench/ClosedLoop-Highway-v0"}


def _rollout(args: argparse.Namespace) -> int:
    check_range("--episodes", args.episodes, 1, 10_000_000)
    check_range("--workers", args.workers, 1, 1024)
    check_range("--episode-s", args.episode_s, 0.1, 3600.0)
    out = output_path(args.out) if args.out is not None else None  # before the episodes run
    csv_out = output_path(args.csv, ".csv") if args.csv is not None else None
    # The whole scenario is checked here, not in every worker; an empty file needs --defaults.
    load_checked_scenario(args.scenario, args.defaults)
    sources = args.map_source or list(DEFAULT_VARIANTS)
    if len(set(sources)) != len(sources):
        raise ConfigError(f"--map-source values repeat: {sources}")
    env_config = {
        "scenario": args.scenario,
        "episode_s": args.episode_s,
        **forecaster_config(args.predictor),
        **({"trust_unverified": True} if args.trust_unverified else {}),
        **params_from_args(args.param),
    }
    spec = RolloutSpec(
        variants=tuple((s, variant_config(s)) for s in sources),
        env_id=ENV_IDS[args.backend],
        env_config=env_config,
        planner=params_from_args(args.planner_param),
        episodes=args.episodes,
        seed=args.seed,
        planner_name=args.planner,
    )
    journal = None
    if out is not None:  # resumable: finished episodes are journaled next to the results
        journal = RolloutJournal.open(journal_path(out), rollout_fingerprint(spec))
    start = time.perf_counter()
    results = run_rollouts(
        spec,
        workers=args.workers,
        progress=not args.json,
        executor=args.executor,
        ray_address=args.ray_address,
        journal=journal,
    )
    check_not_all_failed(results)
    summary = {
        "scenario": args.scenario,
        "backend": args.backend,
        "predictor": args.predictor,
        "episodes": args.episodes,
        "episode_s": args.episode_s,
        "seed": args.seed,
        "workers": args.workers,
        "executor": args.executor,
        "wall_s": round(time.perf_counter() - start, 2),
        **summarize(results, spec),
    }
    if args.planner != DEFAULT_PLANNER:  # a run of the built-in planner reads as it always did
        summary["planner"] = args.planner
    summary = jsonable(summary)
    if out is not None:
        # Wall-clock times stay out of the file: the same command gives the same bytes, also
        # when it was killed and resumed.
        untimed = [{k: v for k, v in r.items() if k != "wall_s"} for r in jsonable(results)]
        kept = {k: v for k, v in summary.items() if k != "wall_s"}
        atomic_write_json(out, {"summary": kept, "episodes": untimed})
        assert journal is not None
        journal.remove()
    if csv_out is not None:
        write_episode_csv(csv_out, jsonable(results))
    if args.json:
        print(json.dumps(summary, sort_keys=True, allow_nan=False))
    else:
        print(format_table(summary))
    return 0


def write_episode_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """One line per (episode, variant): identifiers, `REPORTED` metrics, reason, failure.
    Empty cells are metrics without data (a failed episode, nothing to score)."""
    columns = ["episode", "variant", "env_seed", "reason", *REPORTED, "failed"]
    buf = io.StringIO()
    writer = csv.DictWriter(buf, columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: "" if row.get(k) is None else row[k] for k in columns})
    atomic_write_bytes(path, buf.getvalue().encode())


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "rollout",
        help="closed-loop rollouts of map-source variants (paired, with 95%% CIs)",
        description=__doc__.splitlines()[0],
    )
    p.add_argument("--scenario", default="correlated", help="scenario name or TOML path")
    p.add_argument(
        "--map-source",
        action="append",
        metavar="SOURCE",
        help="oracle | observation-det | observation-iid | observation-lrpd | mapper:RUN; "
        "repeat for several variants (default: oracle, observation-det, observation-iid, "
        "observation-lrpd)",
    )
    p.add_argument(
        "--predictor", default="cv", help="cv | oracle | a predictor run directory (default cv)"
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per variant")
    p.add_argument(
        "--workers", type=int, default=1, help="episodes run at once (default %(default)s)"
    )
    add_executor_args(p)
    p.add_argument("--seed", type=seed_type, default=0, help="root seed (default %(default)s)")
    p.add_argument("--episode-s", type=float, default=20.0, help="episode length, seconds")
    p.add_argument("--backend", choices=sorted(ENV_IDS), default="sumo")
    p.add_argument(
        "--param", "-p", action="append", metavar="KEY=VALUE", help="env config key (TOML value)"
    )
    p.add_argument(
        "--planner",
        default=DEFAULT_PLANNER,
        metavar="NAME",
        help="the planner, a name in simbench.planning.PLANNERS (default %(default)s)",
    )
    p.add_argument(
        "--planner-param", action="append", metavar="KEY=VALUE", help="planner config key"
    )
    p.add_argument(
        "--out",
        help="also write the summary and every episode's scores (JSON); resumable: a killed "
        "run started again with the same arguments runs only the missing episodes",
    )
    p.add_argument(
        "--csv",
        help="also write every episode's scores as a tidy table (one row per episode "
        "and variant), for pandas/polars",
    )
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_trust_unverified(p)
    add_defaults_flag(p, "--scenario")
    p.set_defaults(func=_rollout)
