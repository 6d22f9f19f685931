"""The ``jaxflex`` command line: ``reproduce``, ``montecarlo``, ``tune``, ``animate``.

Each subcommand lives in its own private module exposing ``add_parser(subparsers)``
and ``run(args) -> int``; this file dispatches, calls :func:`jaxflex.configure` before
a subcommand runs (the persistent compilation cache, the XLA:CPU flags, single-threaded
LAPACK and equinox's NaN error mode, which keeps the compiled programs cacheable), and
holds the argparse ``type=`` factories every subcommand uses (:func:`int_in_range`, :data:`seed`,
:func:`finite_float`), so that a bad value is refused while the command line is
parsed, before anything compiles, in one format:
``jaxflex CMD: error: --flag VALUE: expected ...``. A user mistake (bad option value,
unwritable folder, unknown stabilizer) prints that one line and exits 2; it never
shows a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import math
import re
import sys
from pathlib import Path

from .._checks import check_out_dir, expected_int, expected_number
from .._controllers import STABILIZERS as _STABILIZERS

# ``tune``'s command lives beside the tuner; the others in this subpackage.
_COMMANDS = {
    "reproduce": "jaxflex.cli._reproduce",
    "montecarlo": "jaxflex.cli._montecarlo",
    "tune": "tuning._cli",
    "animate": "jaxflex.cli._animate",
}


#: The stabilizers the subcommands offer: :data:`jaxflex.STABILIZERS`.
STABILIZERS = _STABILIZERS


class UsageError(Exception):
    """A user mistake: reported as one line and exit status 2."""


#: Seeds are 32-bit (``jax.random.key`` takes ``0 <= seed < 2**32``).
SEED_MAX = 2**32 - 1


def int_in_range(low: int, high: int):
    """An argparse ``type``: an integer in ``[low, high]``.

    Anything else is refused as ``VALUE: expected an integer in [low, high]`` (argparse
    puts the flag in front).
    """

    def parse(text: str) -> int:
        try:
            value = int(text, 10)
        except ValueError:
            value = None
        if value is None or not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text}: expected {expected_int(low, high)}")
        return value

    parse.__name__ = expected_int(low, high).removeprefix("an ")
    return parse


#: The argparse ``type`` of a random seed: an integer in ``[0, 2**32 - 1]``.
seed = int_in_range(0, SEED_MAX)


def finite_float(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
                 high_open: bool = False):
    """An argparse ``type``: a finite number between ``low`` and ``high``.

    ``low_open``/``high_open`` exclude the bound itself (``finite_float(0, low_open=True)``
    is a positive number). Anything else (not a number, NaN, inf, out of range) is
    refused as ``VALUE: expected a finite number ...``.
    """
    expected = expected_number(low, high, low_open=low_open, high_open=high_open)

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        ok = (math.isfinite(value) and (value > low if low_open else value >= low)
              and (value < high if high_open else value <= high))
        if not ok:
            raise argparse.ArgumentTypeError(f"{text}: expected {expected}")
        return value

    parse.__name__ = expected
    return parse


def host_port(text: str) -> str:
    """An argparse ``type``: a ``HOST:PORT`` address (a port in ``[1, 65535]``), such as
    the coordinator of ``jax.distributed``. The host is not looked up here."""
    host, sep, port = text.rpartition(":")
    if not (sep and host and port.isdigit() and 1 <= int(port) <= 65535) or any(
            c.isspace() for c in text):
        raise argparse.ArgumentTypeError(f"{text}: expected HOST:PORT with a port in "
                                         "[1, 65535]")
    return text


host_port.__name__ = "HOST:PORT"


#: Most XLA:CPU devices a command asks for (``--cpu-devices``).
MAX_CPU_DEVICES = 4096


def cpu_devices(text: str) -> int | str:
    """An argparse ``type``: ``all`` (one XLA:CPU device per usable core) or an integer
    in ``[1, MAX_CPU_DEVICES]``, for :func:`jaxflex.configure`'s ``cpu_devices``."""
    if text == "all":
        return text
    try:
        value = int(text, 10)
    except ValueError:
        value = None
    if value is None or not 1 <= value <= MAX_CPU_DEVICES:
        raise argparse.ArgumentTypeError(
            f"{text}: expected 'all' or {expected_int(1, MAX_CPU_DEVICES)}")
    return value


cpu_devices.__name__ = "'all' or an integer"


def check_t_switch(args) -> None:
    """``UsageError`` unless a switched ``--stabilizer`` switches inside ``[0, --t-final]``."""
    if args.stabilizer not in ("none", "composite_only") and not (
        math.isfinite(args.t_switch) and 0 <= args.t_switch <= args.t_final
    ):
        raise UsageError(f"--t-switch = {args.t_switch} s; expected 0 <= t_switch <= "
                         f"--t-final = {args.t_final} s")


def out_dir(flag: str, path) -> Path:
    """The folder ``path`` of option ``flag``, created and proved writable (``UsageError``)."""
    try:
        return check_out_dir(flag, path)
    except ValueError as err:
        raise UsageError(str(err)) from None


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``PROG: error: --flag VALUE: ...``."""

    def error(self, message: str):
        message = re.sub(r"^argument ([^:]+): ", r"\1 ", message)
        message = re.sub(r"^(--[\w-]+)(/-\w)? ", r"\1 ", message)
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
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
    try:
        args = parser.parse_args(argv)
    except SystemExit as stop:  # a refused value (2, one line printed) or --help (0)
        return stop.code if isinstance(stop.code, int) else 2
    import jaxflex

    # A command with --cpu-devices passes it on; the others get configure's default.
    jaxflex.configure(**({"cpu_devices": args.cpu_devices}
                         if getattr(args, "cpu_devices", None) is not None else {}))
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
