"""`simbench bench`: one command from a fresh clone to the iid-vs-LRPD report.

    simbench bench [--preset quick|default|paper] [--out DIR] [--seed S]
    simbench bench --preset quick --make-reference     # (re)make models/reference/quick/
    simbench bench --preset quick --stop-after data/val  # the stages up to data/val only

Stages (resumable; see `simbench.bench.runner`): generate the datasets, train the mappers
(det, iid-laplace, lrpd) and predictors (gt, det, iid-laplace, lrpd) or load the reference
checkpoints, evaluate mapping, prediction and the closed loop, sweep the noise correlation
length ℓ, and write ``<out>/report/`` (report.md, report.json, plots). docs/bench.md has the
details.

    from simbench.bench import run_bench
    result = run_bench("quick", "out/bench", seed=0)
    result.report["mapping"]["lrpd"]["nll"]
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any


def run_bench(*args: Any, **kwargs: Any):
    """See `simbench.bench.runner.run_bench` (imported lazily: torch is heavy)."""
    from simbench.bench.runner import run_bench as run

    return run(*args, **kwargs)


def _bench(args: argparse.Namespace) -> int:
    from simbench.bench.runner import run_bench as run
    from simbench.cli_args import output_dir

    output_dir(args.out, kind="bench output")
    tic = time.perf_counter()
    result = run(
        args.preset,
        args.out,
        args.seed,
        make_reference=args.make_reference,
        reference_root=args.reference_dir,
        device=args.device,
        progress=not args.quiet,
        executor=args.executor,
        stop_after=args.stop_after,
    )
    minutes = (time.perf_counter() - tic) / 60
    where = (
        f"stopped after {args.stop_after}"
        if args.stop_after is not None
        else f"report in {result.out / 'report'}/report.md"
    )
    print(
        f"bench {args.preset}: {len(result.ran)} stages run, {len(result.skipped)} already done, "
        f"{minutes:.1f} min; {where}",
        file=sys.stderr,
    )
    for path in result.references:
        print(f"reference checkpoint written: {path}", file=sys.stderr)
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    from simbench.bench.presets import public_presets
    from simbench.bench.reference import REFERENCE_ROOT
    from simbench.bench.runner import DEFAULT_OUT
    from simbench.cli_args import seed_type
    from simbench.executors import EXECUTORS

    p = sub.add_parser(
        "bench",
        help="the main job: data, models, evaluation and the iid-vs-LRPD report",
        description=__doc__.splitlines()[0],
    )
    p.add_argument(
        "--preset",
        default="default",
        help=f"{' | '.join(public_presets())} (default %(default)s; docs/bench.md)",
    )
    p.add_argument("--out", default=DEFAULT_OUT, help="output directory (default %(default)s)")
    p.add_argument("--seed", type=seed_type, default=0, help="root seed (default %(default)s)")
    p.add_argument(
        "--make-reference",
        action="store_true",
        help="train every model and write it to the reference checkpoints of the preset",
    )
    p.add_argument(
        "--reference-dir",
        default=str(REFERENCE_ROOT),
        help="reference checkpoint root, holding <preset>/<model>/ (default models/reference)",
    )
    p.add_argument("--device", default="cpu", help="torch device of the mappers (default cpu)")
    p.add_argument(
        "--executor",
        choices=EXECUTORS.names(),
        default="local",
        help="how datasets and closed-loop episodes run: local processes or Ray tasks "
        "($RAY_ADDRESS, else a local Ray instance); results identical (default %(default)s)",
    )
    p.add_argument(
        "--stop-after",
        metavar="STAGE",
        help="run the stages up to and including STAGE (a name as the progress lines print "
        "it, e.g. mapper/det), then stop without a report; a later run resumes",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_bench)


__all__ = ["add_commands", "run_bench"]
