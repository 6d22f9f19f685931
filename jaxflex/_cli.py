"""The ``jaxflex`` command line: ``reproduce``, ``montecarlo``, ``tune``, ``animate``.

Each subcommand lives in its own private module exposing ``add_parser(subparsers)``
and ``run(args) -> int``; this file only dispatches. A user mistake (bad option
value, unwritable folder, unknown stabilizer) prints one clear line and exits 2;
it never shows a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

_COMMANDS = {
    "reproduce": "jaxflex._cli_reproduce",
    "montecarlo": "jaxflex._cli_montecarlo",
    "tune": "jaxflex._cli_tune",
    "animate": "jaxflex._cli_animate",
}


class UsageError(Exception):
    """A user mistake: reported as one line and exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxflex",
        description="Differentiable simulation and gain tuning of free-flying flexible robots.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name, module in _COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as err:  # a subcommand not built yet
            if err.name != module:
                raise
            continue
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except (UsageError, ValueError) as err:
        print(f"jaxflex {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"jaxflex {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
