"""``jaxflex reproduce``: run the paper's five experiments, write figures and summaries."""

from __future__ import annotations

import argparse
import sys

from ._main import finite_float, int_in_range

MAX_T = 1e6  # s, simulated horizon
#: Save points per experiment: five experiments of this many states are kept and plotted.
MAX_N_SAVE = 100_000


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``reproduce`` on the ``jaxflex`` command's subparsers."""
    parser = subparsers.add_parser(
        "reproduce",
        help="reproduce the paper's five experiments (figures, summary.json, summary.md)",
        description=(
            "Simulate the paper maneuver on the paper robot under the paper's five "
            "controllers (inverse control alone; composite LQR switched at 5 s; composite "
            "LQR alone; decoupled LQR switched at 5 s; velocity feedback switched at 5 s) "
            "and write PNG figures, summary.json and summary.md into the output folder."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument(
        "--out", metavar="DIR", default="reproduction",
        help="output folder (created if missing)",
    )
    parser.add_argument(
        "--printed-stiffness", action="store_true",
        help="use the paper's printed link stiffness EI = 120 N m^2 instead of the "
        "calibrated EI = 60 N m^2",
    )
    parser.add_argument(
        "--t-final", type=finite_float(0, MAX_T, low_open=True), default=20.0, metavar="S",
        help="simulated horizon, s (must exceed the 5 s switching time)",
    )
    parser.add_argument(
        "--n-save", type=int_in_range(2, MAX_N_SAVE), default=401, metavar="N",
        help="number of equally spaced save points over [0, t_final]",
    )
    parser.add_argument(
        "--quiet", action="store_true", help="no progress bar (default: progress on stderr)",
    )
    parser.set_defaults(run=run)
    return parser


def run(args) -> int:
    """Run ``jaxflex reproduce``; 0 on success, 1 if an experiment failed to integrate."""
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window

    from ..plot._reproduce import reproduce

    # reproduce() checks the folder and the options before compiling anything; a
    # mistake there is a ValueError, which jaxflex.cli.main prints as one line.
    summary = reproduce(
        args.out,
        printed_stiffness=args.printed_stiffness,
        t_final=args.t_final,
        n_save=args.n_save,
        progress=not args.quiet,
    )
    failed = [n for n, e in summary["experiments"].items() if e["status_code"] != 0]
    print(
        f"wrote {len(summary['figures'])} figures, summary.json and summary.md to {args.out} "
        f"({summary['wall_time_s']:.1f} s)"
    )
    for name in failed:
        print(f"experiment {name}: {summary['experiments'][name]['status']}", file=sys.stderr)
    return 1 if failed else 0
