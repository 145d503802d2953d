"""The `simbench` command.

Each area contributes its subcommands through an `add_commands(subparsers)` function in its
own `commands` module, so the CLI grows without one file owning every option. User mistakes
(`SimbenchError`) and the machine's refusals (`OSError`: a full disk, a permission, a file
where a directory should be; `MemoryError`) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from simbench import __version__
from simbench.errors import SimbenchError

# Modules that define `add_commands(subparsers)`; missing ones are skipped so that a partial
# install still runs.
COMMAND_MODULES = (
    "simbench.roads.commands",
    "simbench.traffic.commands",
    "simbench.data.commands",
    "simbench.models.commands",
    "simbench.models.predictor.commands",
    "simbench.env.rollouts.commands",
    "simbench.bench",
)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # argparse's own errors: one line, exit 2
        self.exit(2, f"simbench: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="simbench", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"simbench {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and (name == exc.name or name.startswith(exc.name + ".")):
                continue  # that area is not part of this install
            raise
        add = getattr(module, "add_commands", None)
        if add is not None:  # an area may exist before it has commands
            add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SimbenchError as exc:
        print(f"simbench: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the machine's refusal: disk full, permissions, a file in the way
        where = f": {exc.filename}" if exc.filename else ""
        print(f"simbench: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except MemoryError:
        print("simbench: error: out of memory; use smaller sizes", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("simbench: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
