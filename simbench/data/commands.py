"""`simbench generate | inspect | plot`: make, check and look at sharded synthetic datasets."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from simbench.cli_args import atomic_output, output_path, seed_type
from simbench.errors import ConfigError, DataError
from simbench.executors import add_executor_args
from simbench.scenario import DEFAULT_SCENARIO, load_scenario


def _generate(args: argparse.Namespace) -> int:
    from simbench.data.generate import generate_dataset, import_plugins, with_overrides

    import_plugins(args.plugin or ())  # before the scenario names their sources
    scenario = with_overrides(load_scenario(args.scenario), scenes=args.scenes, seed=args.seed)
    scenario = _with_nuscenes_root(scenario, args.dataroot, args.version)
    report = generate_dataset(
        scenario,
        args.out,
        workers=args.workers,
        plugins=args.plugin or (),
        progress=True,
        executor=args.executor,
        ray_address=args.ray_address,
    )
    t = report.manifest["totals"]
    print(
        f"{report.root}: {t['scenes']} scenes, {t['keyframes']} keyframes in {t['shards']} "
        f"shards ({report.written} written, {report.reused} already complete)"
    )
    return 0


def _format_inspect(r: dict[str, Any]) -> str:
    c = r["counts"]
    lines = [
        f"{r['root']}: scenario {r['scenario']!r}, seed {r['root_seed']}, {r['scenes']} scenes, "
        f"{r['keyframes']} keyframes, {r['shards']} shards (checksums ok)",
        "elements per class (GT / observed):",
    ]
    for name, n in c["gt_elements"].items():
        lines.append(f"  {name:13s} {n:8d} / {c['observed'][name]:d}")
    lines.append(
        f"false positives {c['false_positives']}, misses {c['misses']}, "
        f"partially visible {c['partially_visible']}, agents {c['agents']}"
    )
    lines.append("displacement |obs - gt| of visible points by range (m):")
    lines.append("  range        points     mean      p95   Σ_true rms")
    for row in r["noise_vs_range"]:
        lo, hi = row["range_m"]
        if row["points"]:
            lines.append(
                f"  {lo:4.0f}-{hi:<4.0f}  {row['points']:9d} {row['mean_m']:8.3f} "
                f"{row['p95_m']:8.3f} {row['predicted_rms_m']:8.3f}"
            )
    if r.get("laws"):
        lines.append("drawn noise laws (distinct, each scene's first keyframe): min / median / max")
        for name, (lo, mid, hi) in r["laws"].items():
            lines.append(f"  {name:13s} {lo:8.3f} {mid:8.3f} {hi:8.3f}")
    e = r["exactness"]
    if e["elements"] == 0:
        lines.append(
            f"exactness self-check: {e['status'].upper()} — no eligible element with noise "
            f"({e['noise_free_elements']} noise-free, {e['invalid_elements']} with a covariance "
            "that is not positive definite)"
        )
        return "\n".join(lines)
    invalid = e["invalid_elements"]
    lines.append(
        f"exactness self-check: {e['status'].upper()} — {e['elements']} elements "
        f"({e['independent_elements']} independent), χ² mean {e['chi2_mean']:.2f} "
        f"(dof {e['dof']}), KS p = {e['ks_pvalue']:.3g} (≥ {e['ks_min_p']:g}), "
        f"max |mean| {e['mean_max_abs']:.3f} (≤ {e['mean_tol']:.3f}), "
        f"max |cov − I| {e['cov_max_abs_dev']:.3f} (≤ {e['cov_tol']:.3f})"
        + (
            f", {invalid} elements with a covariance that is not positive definite"
            if invalid
            else ""
        )
    )
    return "\n".join(lines)


def _inspect(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from simbench.data.reader import open_dataset
    from simbench.data.stats import inspect_dataset

    ds = open_dataset(args.dir, verify=True)
    if not isinstance(ds.config.get("noise"), dict):  # the exactness check re-derives Σ_true
        raise DataError(
            f"{args.dir} has no [noise] table in its manifest's config; inspect needs the "
            "noise model the dataset was made with (datasets of `simbench generate` have it)"
        )
    with tqdm(total=len(ds), unit="keyframe", desc="inspect", file=sys.stderr) as bar:
        report = inspect_dataset(ds, progress=bar.update)
    print(json.dumps(report, sort_keys=True) if args.json else _format_inspect(report))
    return 0


def _plot(args: argparse.Namespace) -> int:
    from simbench.data.plot import plot_keyframe
    from simbench.data.reader import open_dataset

    out = output_path(args.out, ".png")
    ds = open_dataset(args.dir)
    if not 0 <= args.frame < len(ds):
        raise ConfigError(
            f"--frame {args.frame} is out of range; {args.dir} has {len(ds)} keyframes "
            f"(0 to {len(ds) - 1})"
        )
    kf = ds[args.frame]
    with atomic_output(out) as tmp:
        plot_keyframe(kf, ds.bev, tmp)
    print(f"wrote {out} (frame {kf.frame_id})")
    return 0


def _with_nuscenes_root(scenario, dataroot: str | None, version: str | None):
    """Point a nuScenes scenario at a dataroot/version given on the command line."""
    if dataroot is None and version is None:
        return scenario
    if scenario.road.source != "nuscenes":
        raise ConfigError(
            f"--dataroot/--version apply to nuScenes scenarios; {scenario.name!r} uses the "
            f"{scenario.road.source!r} road source"
        )
    params = dict(scenario.road.params)
    if dataroot is not None:
        params["dataroot"] = str(Path(dataroot).resolve())
    if version is not None:
        params["version"] = version
    return replace(scenario, road=replace(scenario.road, params=params))


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("generate", help="generate a sharded synthetic dataset from a scenario")
    p.add_argument(
        "--scenario",
        default=DEFAULT_SCENARIO,
        help="scenario TOML file or preset name (default %(default)s)",
    )
    p.add_argument("--out", required=True, help="dataset directory (created; resumed if partial)")
    p.add_argument("--scenes", type=int, help="number of scenes (default: the scenario's)")
    p.add_argument(
        "--workers", type=int, default=1, help="shards made at once (default %(default)s)"
    )
    add_executor_args(p)
    p.add_argument("--seed", type=seed_type, help="root seed (default: the scenario's)")
    p.add_argument(
        "--plugin",
        action="append",
        metavar="MODULE",
        help="import MODULE in every process first (registers custom road sources etc.)",
    )
    p.add_argument("--dataroot", help="nuScenes scenarios: the dataset root (v1.0-* + maps/)")
    p.add_argument("--version", help="nuScenes scenarios: e.g. v1.0-mini or v1.0-trainval")
    p.set_defaults(func=_generate)

    p = sub.add_parser("inspect", help="counts, noise statistics and the exactness self-check")
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_inspect)

    p = sub.add_parser("plot", help="plot one keyframe: GT, observation, Σ_true draws, raster")
    p.add_argument("dir", help="dataset directory")
    p.add_argument("--frame", type=int, default=0, help="keyframe index (default %(default)s)")
    p.add_argument("--out", required=True, help="output PNG")
    p.set_defaults(func=_plot)
