"""`simbench train|eval|export|plot mapper`: train, evaluate, export and plot the mapper.

The verbs are command groups shared by the models (`command_group` creates a group or returns
the existing one, so `simbench.models.predictor.commands` adds ``train predictor`` beside
``train mapper``).
If another area already owns a flat ``plot`` command, the mapper figure is
``simbench plot-mapper`` instead of ``simbench plot mapper``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from simbench.cli_args import (
    add_seed,
    float_in,
    int_at_least,
    output_dir,
    output_path,
    torch_device,
)
from simbench.errors import ConfigError, DataError, InputFileError

_GROUP_ATTR = "_simbench_group"


def command_group(sub: argparse._SubParsersAction, name: str, help: str):
    """The subparsers action of the top-level command group `name`, created on first use.

    Returns None when `name` is already a flat (non-group) command of another area.
    """
    existing = sub.choices.get(name)
    if existing is not None:
        return getattr(existing, _GROUP_ATTR, None)
    parser = sub.add_parser(name, help=help)
    group = parser.add_subparsers(dest=f"{name}_command", required=True)
    setattr(parser, _GROUP_ATTR, group)
    return group


def _split_list(text: str | None, what: str) -> list[str]:
    items = [t.strip() for t in (text or "").split(",") if t.strip()]
    if text is not None and not items:
        raise ConfigError(f"{what} must be a comma-separated list, got {text!r}")
    return items


def _mix(text: str | None) -> list[float] | None:
    if text is None:
        return None
    try:
        return [float(w) for w in _split_list(text, "--mix")]
    except ValueError:
        raise ConfigError(f"--mix must be comma-separated numbers, got {text!r}") from None


def _dataset(path: str):
    from simbench.data.reader import open_dataset

    if not Path(path).is_dir():
        raise InputFileError(f"dataset directory not found: {path}")
    return open_dataset(path)


def _train(args: argparse.Namespace) -> int:
    from simbench.models.mapper.config import load_mapper_config
    from simbench.train.distributed import current_launch
    from simbench.train.mapper import train_mapper

    config = load_mapper_config(args.config)
    output_dir(args.out)
    summary = train_mapper(
        config,
        _split_list(args.data, "--data"),
        args.out,
        mix=_mix(args.mix),
        epochs=args.epochs,
        seed=args.seed,
        resume=args.resume,
        device=args.device,
        progress=not args.quiet,
    )
    if current_launch().rank == 0:  # under torchrun, one summary
        print(json.dumps(summary, indent=2, sort_keys=True))
    return 0


def _eval(args: argparse.Namespace) -> int:
    from simbench.models.mapper.evaluate import evaluate_mapper

    model, config, _ = _load_run(args.run, args.device)
    dataset = _dataset(args.data)
    _check_bev(args.run, config, dataset)
    report = evaluate_mapper(
        model, config, dataset, args.batch_size, args.samples, args.seed, args.device
    )
    if args.reference:
        from simbench.models.mapper.observation_reference import evaluate_observation

        rank = config.model.rank if config.model.head == "lrpd" else 6
        report["observation"] = evaluate_observation(
            dataset, rank=rank, samples=min(args.samples, 16), seed=args.seed
        )
    if args.json:
        print(json.dumps(report, indent=2, sort_keys=True))
        return 0
    _print_report(report)
    return 0


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.4f}"


def _print_report(report: dict) -> None:
    print(f"head {report['head']}: mAP {report['mAP']:.4f} over {report['num_frames']} frames")
    for name, per_thr in report["AP"].items():
        cells = " ".join(f"{t}:{'-' if v is None else f'{v:.3f}'}" for t, v in per_thr.items())
        print(f"  AP {name:13s} {cells}")
    for key in ("nll", "nll_observed", "cov_only_nll", "ks", "energy_score", "mean_error_to_noise"):
        print(f"  {key:19s} {_fmt(report[key])}")
    if report["coverage"] is not None:
        cov = " ".join(f"{k}%:{v:.3f}" for k, v in report["coverage"].items())
        print(f"  coverage            {cov}")
    for family, value in (report.get("floors") or {}).items():
        print(f"  floor ({family}) {_fmt(value)}")
    obs = report.get("observation")
    if obs is not None:
        print(f"observation (score 1, as a det prediction): mAP {obs['mAP']:.4f}")
        for name, dens in (obs["densities"] or {}).items():
            print(f"  N(obs, {name} Σ_true): NLL {_fmt(dens['nll'])}, KS {_fmt(dens['ks'])}")


def _export(args: argparse.Namespace) -> int:
    from simbench.models.mapper.export import export_predictions

    output_dir(args.out)
    model, config, meta = _load_run(args.run, args.device)
    dataset = _dataset(args.data)
    _check_bev(args.run, config, dataset)
    info = {"run": str(args.run), "step": meta.get("step"), "sha256": meta.get("sha256")}
    manifest = export_predictions(model, dataset, args.out, info, args.batch_size, args.device)
    print(
        f"wrote {manifest['totals']['keyframes']} keyframes in {manifest['totals']['shards']} "
        f"shard(s) to {args.out}"
    )
    return 0


def _plot(args: argparse.Namespace) -> int:
    from simbench.models.mapper.plot import plot_predictions

    dataset = _dataset(args.data)
    if not 0 <= args.frame < len(dataset):
        raise ConfigError(f"--frame {args.frame} is out of range; the dataset has {len(dataset)}")
    out = output_path(args.out, ".png")
    loaded = [(r, *_load_run(r)[:2]) for r in args.runs]
    for run, _, config in loaded:
        _check_bev(run, config, dataset)
    runs = [(Path(r).name, model) for r, model, _ in loaded]
    plot_predictions(runs, dataset[args.frame], out, args.samples, args.threshold, args.seed)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _load_run(run: str, device: str = "cpu") -> tuple[Any, Any, dict]:
    """`load_mapper_run`, with a run whose model.json is valid JSON of the wrong shape (a list,
    keys missing) reported as damaged instead of failing inside the loader."""
    from simbench.train.mapper import load_mapper_run

    try:
        return load_mapper_run(run, device)
    except (KeyError, TypeError, AttributeError, IndexError) as exc:
        raise DataError(
            f"run {run} is damaged ({type(exc).__name__}: {exc}); its model.json or "
            "checkpoints do not have the layout `simbench train mapper` writes"
        ) from None


def _check_bev(run: str, config: Any, dataset: Any) -> None:
    """A mapper predicts in the BEV range it was trained on; on a dataset with another range
    its outputs would be scored in the wrong metric frame, silently. And it reads the raster
    channels of its sensor (with or without the cue)."""
    from simbench.models.mapper.config import check_raster_channels

    if config.model.bev != dataset.bev:
        raise ConfigError(
            f"mapper {run} was trained for the BEV range {config.model.bev}, the dataset "
            f"{dataset.root} has {dataset.bev}; use a dataset with the mapper's range"
        )
    check_raster_channels(config.model, dataset.raster_channels, f"the dataset {dataset.root}")


def add_commands(sub: argparse._SubParsersAction) -> None:
    train = command_group(sub, "train", "train models")
    if train is not None:
        p = train.add_parser("mapper", help="train a mapper on one or more datasets")
        p.add_argument("--config", required=True, help="mapper TOML, e.g. models/mapper-lrpd.toml")
        p.add_argument("--data", required=True, help="dataset directories DIR[,DIR2...]")
        p.add_argument("--mix", help="sampling weights W1,W2,... one per --data directory")
        p.add_argument("--out", required=True, help="run directory")
        p.add_argument("--epochs", type=int_at_least(1), help="override train.epochs")
        p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
        p.add_argument(
            "--device", type=torch_device, default="cpu", help="torch device (default %(default)s)"
        )
        p.add_argument("--quiet", action="store_true", help="no progress bar")
        add_seed(p)
        p.set_defaults(func=_train)

    evaluate = command_group(sub, "eval", "evaluate models")
    if evaluate is not None:
        p = evaluate.add_parser("mapper", help="mAP and calibration of a trained mapper")
        p.add_argument("run", help="run directory of `simbench train mapper`")
        p.add_argument("--data", required=True, help="dataset directory")
        p.add_argument("--json", action="store_true", help="print the full report as JSON")
        p.add_argument("--batch-size", type=int_at_least(1, 4096), default=8)
        p.add_argument(
            "--samples", type=int_at_least(1, 4096), default=32, help="draws for the energy score"
        )
        p.add_argument(
            "--no-reference",
            dest="reference",
            action="store_false",
            help="leave out the observation's reference rows (the sensor as a mapper)",
        )
        p.add_argument("--device", type=torch_device, default="cpu")
        add_seed(p)
        p.set_defaults(func=_eval)

    export = command_group(sub, "export", "export model outputs")
    if export is not None:
        p = export.add_parser("mapper", help="frozen mapper predictions for the predictor")
        p.add_argument("run", help="run directory of `simbench train mapper`")
        p.add_argument("--data", required=True, help="dataset directory")
        p.add_argument("--out", required=True, help="new prediction directory")
        p.add_argument("--batch-size", type=int_at_least(1, 4096), default=8)
        p.add_argument("--device", type=torch_device, default="cpu")
        p.set_defaults(func=_export)

    plot = command_group(sub, "plot", "plot model outputs")
    parser = (
        plot.add_parser("mapper", help="mapper predictions with samples, runs side by side")
        if plot is not None
        else sub.add_parser("plot-mapper", help="mapper predictions with samples, side by side")
    )
    parser.add_argument("runs", nargs="+", help="one or more run directories")
    parser.add_argument("--data", required=True, help="dataset directory")
    parser.add_argument(
        "--frame", type=int_at_least(0), default=0, help="keyframe index (default 0)"
    )
    parser.add_argument("--out", required=True, help="output PNG")
    parser.add_argument(
        "--samples",
        type=int_at_least(0, 1000),
        default=20,
        help="sampled polylines per element, 0-1000 (default %(default)s)",
    )
    parser.add_argument(
        "--threshold", type=float_in(0.0, 1.0), default=0.3, help="score threshold in [0, 1]"
    )
    add_seed(parser)
    parser.set_defaults(func=_plot)


__all__ = ["add_commands", "command_group"]
