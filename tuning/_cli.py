"""``jaxflex tune``: tune a stabilizer's gains on the paper maneuver by gradient descent.

Writes into ``--out``: ``tuned.json`` (the gains in the paper's terms, the objective,
the loss before and after, the held-out comparison), ``history.csv`` (one row per
step), ``holdout.json`` and ``holdout.csv`` (the held-out maneuvers),
``loss_history.png``, ``maneuver_before_after.png``, ``holdout_histograms.png`` and
``checkpoint/`` (for ``--resume``).
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

_STABILIZERS = ("composite", "decoupled", "velocity")
#: Save points of the before/after simulations (plots and the peak |u_k|).
_PLOT_N_SAVE = 20001
#: Largest accepted save-point count of the loss's simulations (a (n_save, 2n + m)
#: float64 array per sample and per reverse-mode checkpoint).
_MAX_N_SAVE = 100_000
_MAX_STEPS = 10**6
_MAX_BATCH = 4096
#: --limits: the Tuner's ``limits`` argument and the objective's description in tuned.json.
_LIMITS = {"untuned": True, "pooled": "pooled", "none": False}
_LIMITS_TEXT = {"untuned": "the untuned design's own peak |u_k| on each maneuver",
                "pooled": "the untuned design's largest peak |u_k| over the batch",
                "none": "none"}
_MAX_HOLDOUT = 10**6
#: --steering-margin's default: the smallest back-off of those measured at which the
#: decoupled run's last iterates stay inside the limits (benchmarks/README.md, "What
#: halves the decoupled run").
DEFAULT_STEERING_MARGIN = 0.005

_OBJECTIVE_HELP = (
    "The default objective scores the window [--loss-from, --t-final] (default: from "
    "the end of the reference, tau = 5 s, to 20 s): each term (tracking error, elastic "
    "energy of the links, control effort, final state error) is divided by the untuned "
    "design's own value, so the untuned design scores the number of its scored terms "
    "and each term reads as a ratio to it; a term whose untuned value the solver does "
    "not resolve is left out (4 terms for composite; 3 for decoupled feedback, whose "
    "tracking is exact; 2 for velocity feedback, whose final state error at rtol 1e-7 "
    "is the integration's own); --tip-term adds the time-weighted tip "
    "deflection, normalized the same way. The actuator limits (--limits untuned) are "
    "the untuned design's own peak |u_k| over the whole maneuver, on each maneuver of "
    "the batch its own; their penalty covers the whole horizon, and the result is the "
    "best iterate that never exceeded them. "
    "lambda_e is tuned only when some maneuver of the batch starts off its reference "
    "(--batch > 1): on the nominal maneuver tracking is exact and its gradient is zero. "
    "The run starts from the best feasible of the switching times of --switch-starts."
)


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``tune`` on the ``jaxflex`` command's subparsers."""
    from jaxflex.cli import finite_float, int_in_range, seed

    positive = finite_float(0, low_open=True)
    parser = subparsers.add_parser(
        "tune",
        help="tune a stabilizer's gains (Q, R / Q_f, R_f / lambda, t_s, lambda_e) by "
        "gradient descent through the simulation",
        description=(
            "Tune the gains of the paper controller with one stabilizer (composite: "
            "diag Q, diag R and t_s; decoupled: diag Q_f, diag R_f and t_s; velocity "
            "feedback: lambda and t_s; lambda_e too when the batch has initial errors) "
            "on the paper maneuver, by Adam (or L-BFGS) on the gradient of the "
            "closed-loop loss. " + _OBJECTIVE_HELP + " Batches > 1 add maneuvers drawn "
            "from jaxflex montecarlo's perturbation model (initial errors, masses, EI, "
            "payload). After tuning, the untuned and the tuned design are compared on "
            "--holdout maneuvers of another seed. Writes tuned.json, history.csv, "
            "holdout.json, holdout.csv, loss_history.png, maneuver_before_after.png, "
            "holdout_histograms.png and checkpoint/ into the output folder."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--stabilizer", choices=_STABILIZERS, default="composite",
                        help="the stabilizer whose gains are tuned")
    parser.add_argument("--steps", type=int_in_range(0, _MAX_STEPS), default=100, metavar="N",
                        help="total optimizer steps (counting those before a --resume)")
    parser.add_argument("--batch", type=int_in_range(1, _MAX_BATCH), default=1, metavar="B",
                        help="maneuvers per step: sample 0 is the nominal one, the others are "
                        "Monte Carlo samples (jaxflex montecarlo's scatter, seed --seed)")
    parser.add_argument("--seed", type=seed, default=0, metavar="S",
                        help="seed of the Monte Carlo stream the batches come from")
    parser.add_argument("--resample", action="store_true",
                        help="draw new maneuvers at every step (a stochastic gradient) "
                        "instead of scoring the first batch at every step; the limits are "
                        "then the largest untuned peaks over the first batch, which the "
                        "untuned design itself can exceed on later maneuvers")
    parser.add_argument("--optimizer", choices=("adam", "lbfgs"), default="adam",
                        help="adam (normalized gradient, --lr) or lbfgs (optax.lbfgs with "
                        "its zoom line search; for --batch 1, whose loss is deterministic)")
    parser.add_argument("--holdout", type=int_in_range(0, _MAX_HOLDOUT), default=256, metavar="N",
                        help="held-out Monte Carlo maneuvers to compare the untuned and the "
                        "tuned design on (0: none)")
    parser.add_argument("--holdout-seed", type=seed, default=None,
                        metavar="S", help="seed of the held-out maneuvers (default: --seed + 1 "
                        "modulo 2**32, a stream the tuner never draws from)")
    parser.add_argument("--out", metavar="DIR", default="tuned",
                        help="output folder (created if missing)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from DIR/checkpoint (same options required)")
    parser.add_argument("--t-final", type=positive, default=20.0,
                        metavar="S", help="simulated horizon of each maneuver, s")
    parser.add_argument("--t-switch", type=positive, default=5.0,
                        metavar="S", help="initial switching time, s (the paper's); tuned "
                        "within (0.05, 0.95) * t_final")
    parser.add_argument("--lr", type=positive, default=0.05,
                        metavar="RATE", help="Adam step size, in log-gain units (0.05 = about "
                        "5%% per step); under --lr-schedule cosine, the first step's")
    parser.add_argument("--lr-schedule", choices=("cosine", "constant"), default="cosine",
                        help="cosine: the step size falls along a half cosine from --lr to "
                        "0.05 --lr over the first --decay-steps steps and stays there, so "
                        "that the last iterates settle on the optimum instead of orbiting "
                        "it one step away; constant: --lr throughout")
    parser.add_argument("--decay-steps", type=int_in_range(1, _MAX_STEPS), default=100,
                        metavar="N", help="steps over which --lr-schedule cosine decays (a "
                        "run resumed past them goes on at the last step size)")
    parser.add_argument("--switch-lr-scale", type=finite_float(0), default=0.1, metavar="F",
                        help="factor on Adam's steps of the switching time (0.1: about 0.1 "
                        "of a gain's relative step; 0: t_s stays at --t-switch)")
    parser.add_argument("--switch-starts", default="auto", metavar="SPEC",
                        help="switching times to start from: before the first step the "
                        "paper's gains are scored switched at --t-switch and at each of "
                        "these, and the run starts from the lowest feasible one (the "
                        "objective stays the untuned design's at --t-switch). 'auto': every "
                        "0.1 s from 1 s before --t-switch to 0.5 s after it (none under "
                        "--switch-lr-scale 0, which holds t_s); 'none'; or comma-separated "
                        "times in s")
    parser.add_argument("--hold-lambda-e", action="store_true",
                        help="keep lambda_e at the paper's value even when the batch has "
                        "initial errors (with --switch-lr-scale 0 the inverse phase, and "
                        "every input's peak in it, is then the untuned design's)")
    parser.add_argument("--checkpoint-every", type=int_in_range(1, _MAX_STEPS), default=10,
                        metavar="K", help="write a checkpoint every K steps (and at the end)")
    parser.add_argument("--n-save", type=int_in_range(2, _MAX_N_SAVE), default=101, metavar="N",
                        help="save points of each simulation of the loss (final state, peaks)")
    parser.add_argument("--rtol", type=positive, default=1e-7,
                        help="relative tolerance of the ODE solver (atol = rtol / 100)")
    parser.add_argument("--limits", choices=("untuned", "pooled", "none"), default="untuned",
                        help="actuator limits of the penalty: the untuned design's own peak "
                        "|u_k| (per maneuver of the batch; with --resample the largest over "
                        "the first batch), pooled (every maneuver held to the largest "
                        "untuned peak of each input over the batch), or none")
    parser.add_argument("--limit-margin", type=finite_float(0), default=0.0, metavar="M",
                        help="relative back-off of the penalty from the limits where the gains "
                        "act (from the switch, or --loss-from if earlier): it holds |u_k| to "
                        "(1 - M) times the limit there, while the selection still tests the "
                        "limits themselves; it is part of the objective, which then charges "
                        "the untuned design for its peaks above (1 - M) times them")
    parser.add_argument("--steering-margin", type=finite_float(0), default=None, metavar="M",
                        help="relative back-off of the penalty that Adam steps on (from the "
                        "switch on), outside the objective: the reported loss, the "
                        "feasibility test and the selection stay on the limits themselves. "
                        "A penalty's minimum lies just outside its limits, so iterates "
                        "riding the limits break them; with the margin they ride a boundary "
                        f"inside. Default {DEFAULT_STEERING_MARGIN:g}, or 0 with "
                        "--limit-margin > 0 or --optimizer lbfgs")
    parser.add_argument("--backtrack", type=int_in_range(0, 30), default=0, metavar="K",
                        help="treat the limits as a constraint too: a step that lands outside "
                        "them is halved toward the last feasible iterate, up to K times "
                        "(each halving costs one step), before the penalty's gradient takes "
                        "over; 0 (default): the penalty alone. Not with --resample or "
                        "--optimizer lbfgs")
    parser.add_argument("--tip-term", action="store_true",
                        help="also score the time-weighted tip deflection "
                        "int (t - t_from) sum_i w_i(l_i)^2 dt over the scored window, "
                        "normalized like the other terms: a smooth surrogate of the tip "
                        "settling time, which the default objective does not score")
    parser.add_argument("--limit-weight", type=positive, default=1e6,
                        metavar="W", help="weight of the limit penalty, 1/s, on the squared "
                        "relative excess (the switch's input jump lasts a few ms)")
    parser.add_argument("--loss-from", type=finite_float(0), default=None, metavar="S",
                        help="start of the scored window, s (default: the end of the "
                        "reference, tau = 5 s)")
    parser.add_argument("--printed-stiffness", action="store_true",
                        help="use the paper's printed EI = 120 N m^2 instead of the calibrated "
                        "EI = 60 N m^2")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress bar (default: a tqdm bar with the loss on stderr)")
    parser.set_defaults(run=run)
    return parser


def _holdout_weights(weights):
    """The held-out loss: the objective's scored terms without the limit penalty.

    The training limits are the untuned peaks on the tuner's own maneuvers; a held-out
    maneuver has others, and the comparison of the designs' peaks is the held-out
    ``peak_u`` percentiles themselves."""
    return weights.replace(limit=0.0, u_limit=float("inf"), limit_margin=0.0)


def _check_args(args) -> Path:
    from jaxflex.cli import UsageError, out_dir

    lo, hi = 0.05 * args.t_final, 0.95 * args.t_final
    if not lo < args.t_switch < hi:
        raise UsageError(
            f"--t-switch {args.t_switch}: expected strictly inside ({lo:g}, {hi:g}) s, "
            f"i.e. (0.05, 0.95) * --t-final"
        )
    if not args.rtol < 1:
        raise UsageError(f"--rtol {args.rtol}: expected 0 < rtol < 1")
    if args.loss_from is not None and not args.loss_from < args.t_final:
        raise UsageError(f"--loss-from {args.loss_from}: expected 0 <= S < --t-final")
    if args.optimizer == "lbfgs" and args.batch > 1 and args.resample:
        raise UsageError(
            f"--optimizer lbfgs with --batch {args.batch} --resample: a line search needs "
            "a deterministic loss (leave out --resample)"
        )
    if args.backtrack and ((args.resample and args.batch > 1) or args.optimizer == "lbfgs"):
        raise UsageError(
            f"--backtrack {args.backtrack} with "
            f"{'--resample' if args.resample else '--optimizer lbfgs'}: halving toward a "
            "feasible iterate needs a fixed batch and a step-size optimizer (use 0)"
        )
    args.switch_starts = switch_starts(args, lo, hi)
    if not args.limit_margin < 1:
        raise UsageError(f"--limit-margin {args.limit_margin}: expected 0 <= M < 1")
    if args.steering_margin is None:
        args.steering_margin = (0.0 if args.limit_margin > 0 or args.optimizer == "lbfgs"
                                else DEFAULT_STEERING_MARGIN)
    if not args.steering_margin < 1:
        raise UsageError(f"--steering-margin {args.steering_margin}: expected 0 <= M < 1")
    if args.steering_margin and (args.limit_margin or args.optimizer == "lbfgs"):
        raise UsageError(
            f"--steering-margin {args.steering_margin} with "
            + (f"--limit-margin {args.limit_margin}: use one margin (0 for the other)"
               if args.limit_margin else "--optimizer lbfgs: a line search steps on the "
               "loss it reports (use 0)"))
    out = out_dir("--out", args.out)
    if args.resume:
        from tuning import checkpoint_exists

        if not checkpoint_exists(out / "checkpoint"):
            raise UsageError(
                f"--resume: no checkpoint in {out / 'checkpoint'}; run without --resume first"
            )
    return out


def switch_starts(args, lo: float, hi: float) -> tuple[float, ...]:
    """The switching times of ``--switch-starts`` (its help), checked against the
    bounds ``(lo, hi)`` of ``t_s``."""
    import numpy as np

    from jaxflex.cli import UsageError

    spec = args.switch_starts.strip()
    if spec == "none":
        return ()
    if spec == "auto":
        if args.switch_lr_scale == 0:
            return ()
        offsets = np.round(np.arange(-10, 6) * 0.1, 10)
        return tuple(float(args.t_switch + d) for d in offsets
                     if d != 0 and lo < args.t_switch + d < hi)
    try:
        times = tuple(float(x) for x in spec.split(","))
    except ValueError:
        raise UsageError(f"--switch-starts {spec}: expected 'auto', 'none' or comma-separated "
                         "switching times in s") from None
    bad = [t for t in times if not (np.isfinite(t) and lo < t < hi)]
    if bad:
        raise UsageError(f"--switch-starts {spec}: {bad[0]:g} s is outside ({lo:g}, {hi:g}) s; "
                         "expected times strictly inside (0.05, 0.95) * --t-final")
    return times


def write_history_csv(path, history, columns) -> None:
    """``history.csv``: one row per step, ``columns`` in order."""
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in history:
            writer.writerow({k: row.get(k, "") for k in columns})


def write_holdout_csv(path, per_sample, input_names) -> None:
    """``holdout.csv``: one row per held-out sample and design."""
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["design", "index", "status", "loss", "settling_time",
                         "tip_settling_time", "peak_tip",
                         *[f"peak_{u}" for u in input_names]])
        for name, rows in per_sample.items():
            for i in range(len(rows["status"])):
                writer.writerow([name, i, int(rows["status"][i]), float(rows["loss"][i]),
                                 float(rows["settling_time"][i]),
                                 float(rows["tip_settling_time"][i]), float(rows["peak_tip"][i]),
                                 *[float(x) for x in rows["peak_u"][i]]])


def not_scored_notes(args, tuner) -> dict:
    """Why each term that the default objective leaves out is not scored (its
    untuned value is exact, or the solver's own error: ``tuning.resolution_floors``)."""
    import tuning

    if tuner.untuned is None:
        return {}
    notes = {}
    for name in ("tracking", "elastic", "effort", "terminal") + (("tip",) if args.tip_term
                                                                  else ()):
        if float(getattr(tuner.weights, name)) != 0:
            continue
        value = float(tuner.untuned["terms"][name])
        floor = tuning.term_floor(name, tuner.untuned["floors"])
        notes[name] = (f"not scored: the untuned design's value, {value:.3g}, is at or below "
                       f"{floor:.3g}, what the solver resolves at rtol {args.rtol:g} (exact "
                       "tracking, or a terminal error that is the integration's own)")
    return notes


def not_tuned_notes(args, frozen) -> dict:
    """Why each parameter that the run holds is not tuned (``tuned.json``'s
    ``not_tuned``): the Tuner's ``frozen`` groups, and ``t_s`` under
    ``--switch-lr-scale 0``."""
    notes = {
        g: ("not tuned: held at its initial value (--hold-lambda-e)" if args.hold_lambda_e
            else "not tuned: every maneuver of the batch starts on its reference, where "
            "the inverse controller tracks exactly and the gradient of the loss with "
            "respect to lambda_e is zero (use --batch > 1 for maneuvers with initial "
            "errors)")
        for g in frozen
    }
    if args.switch_lr_scale == 0:
        notes["t_s"] = f"not tuned: held at --t-switch {args.t_switch} s (--switch-lr-scale 0)"
    return notes


def _holdout_verdict(summary: dict) -> dict:
    """Whether the tuned design beats the untuned one on the held-out set (issue targets:
    lower median and 95th percentile of the loss and of the tip settling time, no higher
    95th percentile of any peak input; the settling time of every output is judged
    too)."""
    d = summary["designs"]
    if not d.get("tuned") or not d.get("untuned"):
        return {}
    a, b = d["untuned"], d["tuned"]
    out = {}
    for k in ("loss", "tip_settling_time", "settling_time"):
        for p in ("p50", "p95"):
            out[f"{k}_{p}_lower"] = bool(b[k][p] < a[k][p])
    out["peak_u_p95_not_higher"] = bool(all(
        x <= y * (1 + 1e-9) for x, y in zip(b["peak_u"]["p95"], a["peak_u"]["p95"])))
    return out


def run(args) -> int:
    """Run ``jaxflex tune``; 0 on success, 1 if the tuned design fails to simulate."""
    import matplotlib

    matplotlib.use("Agg")
    out = _check_args(args)
    start = time.perf_counter()

    import numpy as np

    import jaxflex as jf
    import tuning
    from jaxflex.plot import (
        plot_holdout_histograms,
        plot_loss_history,
        plot_maneuver_comparison,
    )

    robot = (jf.Robot.paper_printed() if args.printed_stiffness else jf.Robot.paper())
    maneuver = jf.Maneuver.paper()
    t_from = float(maneuver.tau) if args.loss_from is None else args.loss_from
    options = tuning.SimOptions(t_final=args.t_final, n_save=args.n_save, rtol=args.rtol,
                                atol=args.rtol / 100)
    config = tuning.TuneConfig(
        stabilizer=args.stabilizer, options=options, t_switch=args.t_switch,
        batch_size=args.batch, resample=args.resample, seed=args.seed,
        learning_rate=args.lr, switch_lr_scale=args.switch_lr_scale,
        hold_lambda_e=args.hold_lambda_e, checkpoint_every=args.checkpoint_every,
        backtrack=args.backtrack, switch_starts=args.switch_starts,
        lr_schedule=args.lr_schedule, schedule_steps=args.decay_steps,
        steering_margin=args.steering_margin, optimizer_name=args.optimizer,
    )
    print(f"simulating the untuned design ({args.stabilizer}, t_s = {args.t_switch} s) on "
          f"the first batch: limits and normalization ...", flush=True)
    tuner = tuning.Tuner(robot, maneuver, config, t_from=t_from, limit_weight=args.limit_weight,
                         limits=_LIMITS[args.limits], limit_margin=args.limit_margin,
                         tip=args.tip_term)
    untuned = tuner.untuned
    if tuner.start_scan:
        chosen = float(tuner.start_params.t_switch())
        losses = [r["loss"] for r in tuner.start_scan if r["feasible"]]
        print(f"start: t_s = {chosen:.4g} s"
              + (f", loss {min(losses):.5g}: the lowest of the {len(losses)} feasible of "
                 f"{len(tuner.start_scan)} switching times scored" if losses else
                 f": none of the {len(tuner.start_scan)} switching times scored is feasible"),
              flush=True)
    unscored = not_scored_notes(args, tuner)
    for name, why in unscored.items():
        print(f"{name}: {why}", flush=True)
    frozen_note = not_tuned_notes(args, tuner.frozen)
    for g, why in frozen_note.items():
        print(f"{g}: {why}", flush=True)
    result = tuner.run(args.steps, checkpoint_dir=out / "checkpoint", resume=args.resume,
                       progress=not args.quiet)
    tune_s = time.perf_counter() - start
    eval_before = tuner.evaluate(tuner.init_params)
    eval_after = tuner.evaluate(result.params)
    plot_kw = dict(n_save=_PLOT_N_SAVE, rtol=args.rtol, atol=args.rtol / 100)
    peaks_before, before = tuning.peak_inputs(robot, maneuver, tuner.controller(tuner.init_params),
                                              args.t_final, **plot_kw)
    peaks_after, after = tuning.peak_inputs(robot, maneuver, result.controller, args.t_final,
                                            throw=False, **plot_kw)
    holdout_summary = None
    if args.holdout > 0:
        seed = (args.seed + 1) % 2**32 if args.holdout_seed is None else args.holdout_seed
        print(f"held-out comparison on {args.holdout} maneuvers (seed {seed}) ...", flush=True)
        ho = tuning.holdout(robot, maneuver, {"untuned": tuner.init_params,
                                              "tuned": result.params},
                            _holdout_weights(tuner.weights), options, n=args.holdout, seed=seed,
                            scatter=config.scatter, progress=not args.quiet)
        holdout_summary = ho.summary
        holdout_summary["verdict"] = _holdout_verdict(ho.summary)
        inputs = [f"u{k + 1}" for k in range(robot.m)]
        holdout_summary["inputs"] = inputs
        with open(out / "holdout.json", "w") as f:
            json.dump(holdout_summary, f, indent=2, allow_nan=True)
            f.write("\n")
        write_holdout_csv(out / "holdout.csv", ho.per_sample, inputs)
        fig = plot_holdout_histograms(ho.per_sample,
                                      title=f"{args.stabilizer}: {args.holdout} held-out "
                                      f"maneuvers (seed {seed})")
        fig.savefig(out / "holdout_histograms.png", dpi=120)

    nominal_limits = np.asarray(tuner.weights.sample_limits(0).u_limit)
    limit_ratio = (peaks_after / nominal_limits).tolist() if np.all(
        np.isfinite(nominal_limits)) else None
    tuning.save_tuned(
        out / "tuned.json", result.params,
        paper=tuning.tuned_dict(tuner.init_params),
        objective={
            "scored_window_s": [t_from, args.t_final],
            "limit_window_s": [0.0, args.t_final],
            "weights": tuner.weights.as_dict(),
            "scored_terms": list(tuning.active_terms(tuner.weights)),
            "untuned_terms_unweighted": None if untuned is None else untuned["terms"],
            "limits": _LIMITS_TEXT[args.limits],
            "not_scored": unscored,
            "description": _OBJECTIVE_HELP,
        },
        not_tuned=frozen_note,
        loss_before=eval_before, loss_after=eval_after,
        loss_ratio=eval_after["loss"] / eval_before["loss"],
        peak_u_before=peaks_before.tolist(), peak_u_after=peaks_after.tolist(),
        peak_u_after_over_limit=limit_ratio,
        steps=result.step, selected_step=result.selected_step,
        skipped_updates=result.n_skipped, tuning_wall_s=tune_s,
        optimizer=args.optimizer, holdout=holdout_summary,
        start={"t_s": float(tuner.start_params.t_switch()), "scored": tuner.start_scan},
        robot=robot.label, config=config.as_dict(),
    )
    write_history_csv(out / "history.csv", result.history, tuning.HISTORY_COLUMNS)
    title = f"{args.stabilizer}: loss {eval_before['loss']:.4g} -> {eval_after['loss']:.4g}"
    fig = plot_loss_history(result.history, title=title)
    fig.savefig(out / "loss_history.png", dpi=120)
    fig = plot_maneuver_comparison(before, after, labels=("untuned", "tuned"),
                                   title=f"paper maneuver, {args.stabilizer}")
    fig.savefig(out / "maneuver_before_after.png", dpi=120)
    print(json.dumps({"loss_before": eval_before["loss"], "loss_after": eval_after["loss"],
                      "loss_ratio": eval_after["loss"] / eval_before["loss"],
                      "selected_step": result.selected_step, "steps": result.step,
                      "skipped_updates": result.n_skipped,
                      "max_peak_over_limit": None if limit_ratio is None else max(limit_ratio),
                      "holdout_verdict": None if holdout_summary is None
                      else holdout_summary["verdict"]}))
    print(f"wrote tuned.json, history.csv, plots{', holdout' if holdout_summary else ''} to "
          f"{out} ({time.perf_counter() - start:.1f} s)")
    if int(after.status) != jf.Status.OK:
        print(f"the tuned design failed to simulate: {jf.status_message(after.status)}")
        return 1
    return 0
