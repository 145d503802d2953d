"""`simbench train predictor` and `simbench eval predictor`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from simbench.errors import InputFileError


def _check_maps(maps: str) -> str:
    from simbench.models.predictor.data import BUILTIN_MAPS

    if maps not in BUILTIN_MAPS and not Path(maps).is_dir():
        raise InputFileError(
            f"maps must be one of {', '.join(BUILTIN_MAPS)} or a mapper export directory, "
            f"got {maps!r}"
        )
    return maps


def _check_data(data: str) -> str:
    if not Path(data).is_dir():
        raise InputFileError(f"dataset directory not found: {data}")
    return data


def _train(args: argparse.Namespace) -> int:
    from simbench.config import replace
    from simbench.models.predictor.run import load_predictor_config
    from simbench.train.distributed import current_launch
    from simbench.train.predictor import train_predictor

    cfg = load_predictor_config(args.config)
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

    model, cfg, record = load_predictor(args.run)
    data = _check_data(args.data or record["data"])
    maps = _check_maps(args.maps or record["maps"])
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
    p.add_argument("--epochs", type=int, help="override train.epochs")
    p.add_argument("--seed", type=int, help="override train.seed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_train)
    ev = command_group(sub, "eval", "evaluate models")
    e = ev.add_parser("predictor", help="minADE6 / minFDE6 / MR for ego and all agents")
    e.add_argument("run", help="predictor run directory")
    e.add_argument("--data", help="dataset to evaluate on (default: the training data)")
    e.add_argument("--maps", help="maps for that dataset (default: the training maps)")
    e.add_argument("--json", action="store_true", help="print JSON")
    e.add_argument("--map-shift", type=float, default=0.0, help="move the map left by M metres")
    e.add_argument(
        "--wrong-map", action="store_true", help="give each keyframe another scene's map"
    )
    e.set_defaults(func=_eval)
