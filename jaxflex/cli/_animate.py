"""``jaxflex animate``: simulate the paper maneuver and write an animation (GIF or MP4)."""

from __future__ import annotations

import argparse
import sys
import time

from ._main import STABILIZERS, check_t_switch, finite_float, int_in_range

_VIEWS = ("both", "maneuver", "robot")

# Bounds of the options, checked while parsing, before anything is simulated.
MAX_T = 1e6  # s, simulated horizon
MAX_FRAMES = 10_000
MIN_DPI, MAX_DPI = 10.0, 1200.0
#: Pixels of one frame (width x height); the writer holds frames of this size.
MAX_FRAME_PIXELS = 40_000_000
#: The figure sizes of jaxflex.animate, inches (the default figsize of each view).
_FIGSIZE = {"both": (10.4, 5.4), "single": (6.0, 6.0)}


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``animate`` on the ``jaxflex`` command's subparsers."""
    parser = subparsers.add_parser(
        "animate",
        help="animate the paper maneuver (deforming robot, reference path) as GIF or MP4",
        description=(
            "Simulate the paper maneuver (x0 5->0 m, y0 -10->0 m, th_0 60->90 deg, "
            "th_1 45->90 deg, th_2 90->0 deg in 5 s) on the paper robot under the inverse "
            "controller and the chosen stabilizer, and write an animation of the deforming "
            "robot: platform, links with deflections magnified about their rigid chords, "
            "the reference paths of the platform and the end effector, the time."
        ),
    )
    parser.add_argument(
        "--stabilizer", default="composite", choices=STABILIZERS,
        help="stabilizer: 'none' (inverse control alone), 'composite' (composite LQR from "
        "--t-switch on), 'composite_only' (composite LQR from t = 0), 'decoupled' "
        "(flexible-mode LQR from --t-switch on), 'velocity' (velocity feedback from "
        "--t-switch on) (default: composite)",
    )
    parser.add_argument("--t-switch", type=finite_float(0, MAX_T), default=5.0, metavar="S",
                        help="switching time of the stabilizer, s (default: 5)")
    parser.add_argument("--t-final", type=finite_float(0, MAX_T, low_open=True), default=20.0,
                        metavar="S",
                        help="simulated horizon, s (default: 20)")
    parser.add_argument(
        "--magnification", type=finite_float(0, 1e6), default=None, metavar="K",
        help="deflection magnification k >= 0 (dimensionless; 1 = true scale) "
        "(default: a round number that draws the largest deflection at about a quarter "
        "of a link length)",
    )
    parser.add_argument("--out", default="maneuver.gif", metavar="FILE",
                        help="output file, .gif (Pillow) or .mp4 (needs ffmpeg) "
                        "(default: maneuver.gif)")
    parser.add_argument("--printed-stiffness", action="store_true",
                        help="use the paper's printed link stiffness EI = 120 N m^2 instead "
                        "of the calibrated EI = 60 N m^2 (default: calibrated)")
    parser.add_argument("--fps", type=finite_float(0, 1000, low_open=True), default=20.0,
                        help="frames per second of the animation (default: 20)")
    parser.add_argument("--max-frames", type=int_in_range(1, MAX_FRAMES), default=200, metavar="N",
                        help="at most N frames, thinned evenly from the 201 times saved over "
                        "--t-final (default: 200)")
    parser.add_argument("--view", default="both", choices=_VIEWS,
                        help="'maneuver' (inertial frame), 'robot' (close-up moving with the "
                        "platform) or 'both' side by side (default: both)")
    parser.add_argument("--dpi", type=finite_float(MIN_DPI, MAX_DPI), default=80.0,
                        help="resolution, dots per inch (default: 80)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress output (default: progress on stderr)")
    parser.set_defaults(run=run)
    return parser


def _check(args) -> None:
    from ._main import UsageError

    # Every value is range-checked by its argparse type (jaxflex/cli/_main.py); what is left
    # here relates options to each other or to the machine.
    check_t_switch(args)
    width, height = _FIGSIZE["both" if args.view == "both" else "single"]
    pixels = round(width * args.dpi) * round(height * args.dpi)
    if pixels > MAX_FRAME_PIXELS:
        raise UsageError(
            f"--dpi {args.dpi:g}: a frame of {round(width * args.dpi)} x "
            f"{round(height * args.dpi)} pixels; expected at most "
            f"{MAX_FRAME_PIXELS / 1e6:g} megapixels per frame"
        )
    from ..plot._animate import _check_path

    try:
        _check_path(args.out, "--out")
    except ValueError as err:
        raise UsageError(str(err)) from None


def run(args) -> int:
    """Run ``jaxflex animate``; 0 on success, 1 if the simulation failed part way."""
    _check(args)  # before importing JAX or compiling anything
    import matplotlib

    matplotlib.use("Agg")  # files only; never a window

    import jaxflex as jf

    from ..plot._animate import animate

    robot = jf.Robot.paper_printed() if args.printed_stiffness else jf.Robot.paper()
    controller = jf.paper_controller(robot, args.stabilizer, t_switch=args.t_switch)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    say(f"simulating the paper maneuver ({robot.label}, stabilizer {args.stabilizer}, "
        f"{args.t_final:g} s; the first run compiles, tens of seconds) ...")
    start = time.perf_counter()
    traj = jf.simulate(robot, jf.Maneuver.paper(), controller, args.t_final, throw=False)
    say(f"simulated in {time.perf_counter() - start:.1f} s")
    status = int(traj.status)
    if status != 0:
        print(f"warning: the simulation stopped early: {jf.status_message(status)}; "
              "animating what was computed", file=sys.stderr)

    bar = None

    def progress(frame, total):
        nonlocal bar
        if args.quiet:
            return
        if bar is None:
            from tqdm.auto import tqdm

            bar = tqdm(total=total, desc="frames", unit="frame", file=sys.stderr)
        bar.update(1)

    start = time.perf_counter()
    try:
        anim = animate(traj, robot, magnification=args.magnification, fps=args.fps,
                       path=args.out, max_frames=args.max_frames, view=args.view, dpi=args.dpi,
                       title=f"{robot.label}; stabilizer {args.stabilizer}", progress=progress)
    except ValueError as err:
        if status == 0:
            raise
        print(f"jaxflex animate: nothing to animate: {err}", file=sys.stderr)
        return 1
    if bar is not None:
        bar.close()
    import matplotlib.pyplot as plt

    plt.close(anim._fig)
    print(f"wrote {args.out} ({anim._n_frames} frames at {args.fps:g} fps, "
          f"{time.perf_counter() - start:.1f} s)")
    return 0 if status == 0 else 1
