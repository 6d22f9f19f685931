"""``jaxflex tune``: tune a stabilizer's gains on the paper maneuver by gradient descent.

Writes into ``--out``: ``tuned.json`` (the gains in the paper's terms, the loss before
and after), ``history.csv`` (one row per step), ``loss_history.png``,
``maneuver_before_after.png`` and ``checkpoint/`` (for ``--resume``).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import time
from pathlib import Path

_STABILIZERS = ("composite", "decoupled", "velocity")
#: Save points of the before/after simulations (plots and the peak |u_k|, which set the
#: limits of the penalty): dense enough to catch the kick at the switch (see
#: tuning.peak_inputs).
_PLOT_N_SAVE = 20001


def _int_at_least(low: int):
    """An argparse ``type``: an integer ``>= low``, else a one-line usage error."""

    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"{v} must be >= {low}")
        return v

    return parse


_positive_int = _int_at_least(1)
_nonneg_int = _int_at_least(0)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``tune`` on the ``jaxflex`` command's subparsers."""
    parser = subparsers.add_parser(
        "tune",
        help="tune a stabilizer's gains (Q, R / Q_f, R_f / lambda, lambda_e, t_s) by "
        "gradient descent through the simulation",
        description=(
            "Tune the gains of the paper controller with one stabilizer (its LQR weight "
            "diagonals or velocity gain, the inverse controller's pole lambda_e and the "
            "switching time t_s) on the paper maneuver, by Adam on the gradient of the "
            "closed-loop loss (tracking error, elastic energy, control effort, soft "
            "actuator limits, final state error). Batches > 1 add samples with masses and "
            "EI perturbed by up to 20% and random initial deflections and velocities. "
            "Writes tuned.json, history.csv, loss_history.png, maneuver_before_after.png "
            "and checkpoint/ into the output folder."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--stabilizer", choices=_STABILIZERS, default="composite",
                        help="the stabilizer whose gains are tuned")
    parser.add_argument("--steps", type=_nonneg_int, default=100, metavar="N",
                        help="total optimizer steps (counting those before a --resume)")
    parser.add_argument("--batch", type=_positive_int, default=1, metavar="B",
                        help="maneuvers per step: sample 0 is the nominal one, the others are "
                        "perturbed (masses, EI, initial state)")
    parser.add_argument("--seed", type=int, default=0, metavar="S",
                        help="seed of the perturbed samples")
    parser.add_argument("--out", metavar="DIR", default="tuned",
                        help="output folder (created if missing)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from DIR/checkpoint (same options required)")
    parser.add_argument("--t-final", type=float, default=20.0, metavar="S",
                        help="simulated horizon of each maneuver, s")
    parser.add_argument("--t-switch", type=float, default=5.0, metavar="S",
                        help="initial switching time, s (the paper's); tuned within "
                        "(0.05, 0.95) * t_final")
    parser.add_argument("--lr", type=float, default=0.05, metavar="RATE",
                        help="Adam step size, in log-gain units (0.05 = about 5%% per step)")
    parser.add_argument("--checkpoint-every", type=_positive_int, default=10, metavar="K",
                        help="write a checkpoint every K steps (and at the end)")
    parser.add_argument("--n-save", type=_positive_int, default=101, metavar="N",
                        help="save points of each simulation of the loss (final state, peaks)")
    parser.add_argument("--rtol", type=float, default=1e-7,
                        help="relative tolerance of the ODE solver (atol = rtol / 100)")
    parser.add_argument("--limits", choices=("paper", "none"), default="paper",
                        help="actuator limits of the soft penalty: the paper design's peak "
                        "|u_k| on this maneuver, or none")
    parser.add_argument("--limit-weight", type=float, default=100.0, metavar="W",
                        help="weight of the actuator-limit penalty, 1/(N^2 s), as in "
                        "tuning.LossWeights; the switch's input jump lasts ~1 ms, so "
                        "holding the peaks to the limits takes ~1e5")
    parser.add_argument("--loss-from", type=float, default=0.0, metavar="S",
                        help="the loss integrates from this time, s (e.g. 5 = the end of the "
                        "reference, to score the stabilization alone)")
    parser.add_argument("--printed-stiffness", action="store_true",
                        help="use the paper's printed EI = 120 N m^2 instead of the calibrated "
                        "EI = 60 N m^2")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar (default: a tqdm bar with the loss on stderr)")
    parser.set_defaults(run=run)
    return parser


def _check_args(args) -> Path:
    from ._cli import UsageError

    if not (args.t_final > 0):
        raise UsageError(f"--t-final {args.t_final}: expected a positive number of seconds")
    lo, hi = 0.05 * args.t_final, 0.95 * args.t_final
    if not lo < args.t_switch < hi:
        raise UsageError(
            f"--t-switch {args.t_switch}: expected strictly inside ({lo:g}, {hi:g}) s, "
            f"i.e. (0.05, 0.95) * --t-final"
        )
    if not args.lr > 0:
        raise UsageError(f"--lr {args.lr}: expected > 0")
    if not 0 < args.rtol < 1:
        raise UsageError(f"--rtol {args.rtol}: expected 0 < rtol < 1")
    if not 0 <= args.loss_from < args.t_final:
        raise UsageError(f"--loss-from {args.loss_from}: expected 0 <= S < --t-final")
    if args.n_save < 2:
        raise UsageError(f"--n-save {args.n_save}: expected >= 2")
    if not 0 < args.limit_weight < float("inf"):
        raise UsageError(f"--limit-weight {args.limit_weight}: expected a finite weight > 0")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out {args.out}: cannot create the folder ({err.strerror})") from None
    if not os.access(out, os.W_OK):
        raise UsageError(f"--out {args.out}: the folder is not writable")
    if args.resume:
        from tuning._checkpoint import checkpoint_exists

        if not checkpoint_exists(out / "checkpoint"):
            raise UsageError(
                f"--resume: no checkpoint in {out / 'checkpoint'}; run without --resume first"
            )
    return out


def write_history_csv(path, history, columns) -> None:
    """``history.csv``: one row per step, ``columns`` in order."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in history:
            writer.writerow({k: row.get(k, "") for k in columns})


def run(args) -> int:
    """Run ``jaxflex tune``; 0 on success, 1 if the tuned design fails to simulate."""
    import matplotlib

    matplotlib.use("Agg")
    out = _check_args(args)
    start = time.perf_counter()

    import numpy as np

    import jaxflex as jf
    import tuning

    from ._plot_tuning import plot_loss_history, plot_maneuver_comparison

    robot = (jf.Robot.paper_printed() if args.printed_stiffness else jf.Robot.paper())
    maneuver = jf.Maneuver.paper()
    options = tuning.SimOptions(t_final=args.t_final, n_save=args.n_save, rtol=args.rtol,
                                atol=args.rtol / 100)
    config = tuning.TuneConfig(
        stabilizer=args.stabilizer, options=options, t_switch=args.t_switch,
        batch_size=args.batch, seed=args.seed, learning_rate=args.lr,
        checkpoint_every=args.checkpoint_every,
    )
    paper = jf.paper_controller(robot, args.stabilizer, args.t_switch)
    print(f"simulating the paper design ({args.stabilizer}, t_s = {args.t_switch} s) ...",
          flush=True)
    peaks_before, before = tuning.peak_inputs(robot, maneuver, paper, args.t_final,
                                              n_save=_PLOT_N_SAVE, rtol=args.rtol,
                                              atol=args.rtol / 100)
    weights = tuning.LossWeights(t_from=args.loss_from)
    weights = weights.replace(limit=args.limit_weight)
    if args.limits == "paper":
        weights = weights.with_limits(peaks_before)
    tuner = tuning.Tuner(robot, maneuver, config, weights=weights)
    result = tuner.run(args.steps, checkpoint_dir=out / "checkpoint", resume=args.resume,
                       progress=not args.quiet)
    eval_before = tuner.evaluate(tuner.init_params)
    eval_after = tuner.evaluate(result.params)
    peaks_after, after = tuning.peak_inputs(robot, maneuver, result.controller, args.t_final,
                                            n_save=_PLOT_N_SAVE, rtol=args.rtol,
                                            atol=args.rtol / 100, throw=False)

    tuning.save_tuned(
        out / "tuned.json", result.params,
        paper=tuning.tuned_dict(tuner.init_params),
        loss_before=eval_before, loss_after=eval_after,
        peak_u_before=peaks_before.tolist(), peak_u_after=peaks_after.tolist(),
        u_limit=np.asarray(weights.u_limit).tolist(),
        steps=result.step, skipped_updates=result.n_skipped,
        robot=robot.label, config=config.as_dict(),
    )
    write_history_csv(out / "history.csv", result.history, tuning.HISTORY_COLUMNS)
    title = f"{args.stabilizer}: loss {eval_before['loss']:.4g} -> {eval_after['loss']:.4g}"
    fig = plot_loss_history(result.history, title=title)
    fig.savefig(out / "loss_history.png", dpi=120)
    fig = plot_maneuver_comparison(before, after, title=f"paper maneuver, {args.stabilizer}")
    fig.savefig(out / "maneuver_before_after.png", dpi=120)
    print(json.dumps({"loss_before": eval_before["loss"], "loss_after": eval_after["loss"],
                      "steps": result.step, "skipped_updates": result.n_skipped}))
    print(f"wrote tuned.json, history.csv, loss_history.png, maneuver_before_after.png to "
          f"{out} ({time.perf_counter() - start:.1f} s)")
    if int(after.status) != jf.Status.OK:
        print(f"the tuned design failed to simulate: {jf.status_message(after.status)}")
        return 1
    return 0
