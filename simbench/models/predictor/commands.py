"""`simbench train predictor` and `simbench eval predictor`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from simbench.cli_args import (
    add_defaults_flag,
    add_trust_unverified,
    float_in,
    int_at_least,
    output_dir,
    seed_type,
)
from simbench.errors import InputFileError

# A shift beyond the BEV patch moves the whole map out of it; far beyond, the float32 map
# features overflow.
MAX_MAP_SHIFT_M = 1000.0


def _check_maps(maps: str) -> str:
    from simbench.models.predictor.data import BUILTIN_MAPS

    if maps not in BUILTIN_MAPS and (not str(maps).strip() or not Path(maps).is_dir()):
        raise InputFileError(
            f"maps must be one of {', '.join(BUILTIN_MAPS)} or a mapper export directory, "
            f"got {maps!r}"
        )
    return maps


def _check_data(data: str) -> str:
    if not str(data).strip() or not Path(data).is_dir():
        raise InputFileError(f"dataset directory not found: {data}")
    return data


def _train(args: argparse.Namespace) -> int:
    from simbench.config import replace
    from simbench.models.predictor.run import load_predictor_config
    from simbench.train.distributed import current_launch
    from simbench.train.predictor import train_predictor

    output_dir(args.out, kind="predictor run")
    cfg = load_predictor_config(args.config, args.defaults)
    if args.epochs is not None or args.seed is not None:
        train = cfg.train
        if args.epochs is not None:
            train = replace(train, epochs=args.epochs)
        if args.seed is not None:
            train = replace(train, seed=args.seed)
        cfg = replace(cfg, train=train)
    summary = train_predictor(
        cfg, _check_data(args.data), _check_maps(args.maps), args.out, progress=not args.quiet
    )
    if current_launch().rank == 0:  # under torchrun, one summary
        print(json.dumps({"run": args.out, **summary}, sort_keys=True))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from simbench.models.predictor.run import load_predictor
    from simbench.train.predictor import evaluate_predictor

    model, cfg, record = load_predictor(args.run, args.trust_unverified)
    data = _check_data(record["data"] if args.data is None else args.data)
    maps = _check_maps(record["maps"] if args.maps is None else args.maps)
    result = evaluate_predictor(
        model, cfg, record, data, maps, map_shift=args.map_shift, wrong_map=args.wrong_map
    )
    if args.json:
        print(json.dumps(result, sort_keys=True))
        return 0
    k = cfg.model.num_modes
    cv = result["constant_velocity"]
    print(f"{'':8s} {'ego':>8s} {'all':>8s}   constant velocity: {'ego':>8s} {'all':>8s}")
    for key in (f"minADE{k}", f"minFDE{k}", "MR"):
        model_row = f"{result[key]['ego']:8.4f} {result[key]['all']:8.4f}"
        print(f"{key:8s} {model_row}   {'':19s}{cv[key]['ego']:8.4f} {cv[key]['all']:8.4f}")
    print(f"agents scored: ego {result['count']['ego']}, all {result['count']['all']}")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    from simbench.models.commands import command_group

    train = command_group(sub, "train", "train models")
    p = train.add_parser("predictor", help="train the HiVT-style predictor on frozen maps")
    p.add_argument("--config", required=True, help="models/predictor-<variant>.toml")
    p.add_argument("--data", required=True, help="dataset directory (simbench generate)")
    p.add_argument(
        "--maps",
        required=True,
        help="gt, none, observation, observation-diag or a `simbench export mapper` directory",
    )
    p.add_argument("--out", required=True, help="run directory (resumes if it exists)")
    p.add_argument(
        "--epochs", type=int_at_least(1, 100_000), help="override train.epochs (1-100000)"
    )
    p.add_argument("--seed", type=seed_type, help="override train.seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_defaults_flag(p, "--config")
    p.set_defaults(func=_train)
    ev = command_group(sub, "eval", "evaluate models")
    e = ev.add_parser("predictor", help="minADE6 / minFDE6 / MR for ego and all agents")
    e.add_argument("run", help="predictor run directory")
    e.add_argument("--data", help="dataset to evaluate on (default: the training data)")
    e.add_argument("--maps", help="maps for that dataset (default: the training maps)")
    e.add_argument("--json", action="store_true", help="print JSON")
    e.add_argument(
        "--map-shift",
        type=float_in(-MAX_MAP_SHIFT_M, MAX_MAP_SHIFT_M),
        default=0.0,
        help=f"move the map left by M metres, |M| <= {MAX_MAP_SHIFT_M:g}",
    )
    e.add_argument(
        "--wrong-map", action="store_true", help="give each keyframe another scene's map"
    )
    add_trust_unverified(e)
    e.set_defaults(func=_eval)
