"""Tune the composite stabilizer on the paper maneuver: Adam on gradients vs random search.

The problem: the paper robot (EI = 60) and maneuver, inverse control then the
composite LQR, starting from the paper's gains (``Q``, ``R`` diagonals, ``lambda_e = 1``,
``t_s = 5 s``), the default ``tuning.LossWeights`` with the actuator limits set to
the paper design's peak ``|u_k|`` on this maneuver (so the penalty keeps the tuned
peaks at or below the paper's). Nominal maneuver only (batch 1).

The loss scores ``[t_from, t_final]`` with ``t_from`` = the earliest switching time
allowed (``--t-bounds``, default 4.9 s): on the nominal maneuver the inverse phase is
fixed by the reference (exact tracking; its effort and the vibration it excites depend
on no gain), and with the defaults it makes up > 99% of the loss counted from 0
(tuning/_loss.py). Starting the loss at the earliest possible switch, not later,
matters: a first run scored from 5 s with ``t_s`` free in [4.9, 19] switched at
4.98 s and hid the cost of its first 20 ms from the loss (its loss counted from 0
ROSE). The loss from 0 is reported too.

1. Gradient tuner: ``--steps`` Adam steps (``--lr``), one gradient each.
2. Derivative-free baseline: ``tuning.random_search`` ((1+1)-ES, one-fifth rule) with
   the same number of simulations (``--steps`` + 1 loss evaluations, forward only).

Reported: loss of the paper gains, of the tuned gains and of the random search's best
(targets: tuned <= paper / 2, tuned < random search), peak ``|u_k|`` of each design
against the paper's, wall and CPU times (compile apart), and the load. Results go to
``--json`` and, with ``--results``, to a section appended to benchmarks/RESULTS.md.

Example::

    python benchmarks/bench_tuning.py --t-final 10 --steps 100 --results benchmarks/RESULTS.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_throughput import Timer, machine_info  # noqa: E402


def append_results(path: Path, title: str, lines: list[str]) -> None:
    """Append a section to RESULTS.md (created with a one-line header if absent)."""
    if not path.exists():
        path.write_text("# jaxflex benchmark results\n")
    with open(path, "a") as f:
        f.write("\n" + f"### {title}\n\n" + "\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--t-final", type=float, default=20.0, help="horizon, s")
    ap.add_argument("--steps", type=int, default=100, help="Adam steps")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam step size (log-gain units)")
    ap.add_argument("--switch-lr-scale", type=float, default=None,
                    help="factor on Adam's steps of the switching-time logit "
                         "(default: TuneConfig's, 0.1)")
    ap.add_argument("--rs-sigma", type=float, default=0.3, help="random search initial step")
    ap.add_argument("--n-save", type=int, default=101, help="save points per simulation")
    ap.add_argument("--peak-n-save", type=int, default=20001,
                    help="save points of the simulations that measure the peaks |u_k| (plus "
                    "the instant after the switch)")
    ap.add_argument("--rtol", type=float, default=1e-7, help="ODE tolerance (atol = rtol/100)")
    ap.add_argument("--checkpoints", type=int, default=None,
                    help="checkpoints of the recursive adjoint (default: diffrax's)")
    ap.add_argument("--t-from", type=float, default=None,
                    help="the loss integrates from this time, s (default: t_lo of "
                         "--t-bounds; 0: the whole maneuver)")
    ap.add_argument("--t-bounds", default="4.9,19",
                    help="bounds of the switching time t_lo,t_hi, s")
    ap.add_argument("--limit-weight", type=float, default=None,
                    help="weight of the actuator-limit penalty (default: LossWeights')")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the results to this file")
    ap.add_argument("--results", default=None, help="append a section to this RESULTS.md")
    ap.add_argument("--out", default=None, help="folder for the figures (optional)")
    args = ap.parse_args(argv)

    import jaxflex as jf
    import tuning as tn

    info = machine_info()
    print(json.dumps(info), flush=True)
    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    tf = args.t_final
    options = tn.SimOptions(t_final=tf, n_save=args.n_save, rtol=args.rtol, atol=args.rtol / 100,
                            checkpoints=args.checkpoints)
    t_bounds = tuple(float(t) for t in args.t_bounds.split(","))
    if args.t_from is None:
        args.t_from = t_bounds[0]
    config = tn.TuneConfig(stabilizer="composite", options=options, t_switch=5.0, batch_size=1,
                           t_bounds=t_bounds,
                           seed=args.seed, learning_rate=args.lr, checkpoint_every=10**9,
                           **({} if args.switch_lr_scale is None
                              else {"switch_lr_scale": args.switch_lr_scale}))
    paper = jf.paper_controller(robot, "composite", 5.0)

    with Timer() as t_ref:
        peaks_paper, ref = tn.peak_inputs(robot, maneuver, paper, tf, n_save=args.peak_n_save,
                                          rtol=args.rtol, atol=args.rtol / 100)
    print(f"paper design simulated ({t_ref.wall:.1f} s incl. compile); peaks {peaks_paper}",
          flush=True)
    weights = tn.LossWeights(t_from=args.t_from).with_limits(peaks_paper)
    if args.limit_weight is not None:
        weights = weights.replace(limit=args.limit_weight)
    weights_from_0 = weights.replace(t_from=0.0)
    tuner = tn.Tuner(robot, maneuver, config, weights=weights)

    # --- forward loss (compile), the paper's loss
    with Timer() as t_fc:
        loss_paper = tuner.loss_value(tuner.init_params)
    with Timer() as t_f:
        tuner.loss_value(tuner.init_params)
    print(f"paper loss {loss_paper:.6g}; forward loss compile+first {t_fc.wall:.1f} s, "
          f"then {t_f.wall:.2f} s", flush=True)
    terms_paper = tuner.evaluate(tuner.init_params)  # compiles the gradient
    print(f"paper terms {terms_paper}", flush=True)

    # --- gradient tuner
    def show(row):
        if row["step"] % 10 == 0 or row["step"] == 1:
            print(f"  step {row['step']:4d} loss {row['loss']:.6g} |g| {row['grad_norm']:.3g} "
                  f"t_s {row['t_switch']:.3f} ({row['time_s']:.2f} s)", flush=True)

    with Timer() as t_tune:
        result = tuner.run(args.steps, callback=show)
    loss_tuned = tuner.loss_value(result.params)
    terms_tuned = tuner.evaluate(result.params)
    peaks_tuned, traj_tuned = tn.peak_inputs(robot, maneuver, result.controller, tf,
                                             n_save=args.peak_n_save, rtol=args.rtol,
                                             atol=args.rtol / 100, throw=False)
    step_times = np.array([r["time_s"] for r in result.history])
    print(f"tuned loss {loss_tuned:.6g} (paper {loss_paper:.6g}, ratio "
          f"{loss_tuned / loss_paper:.3f}); {t_tune.wall:.1f} s wall, {t_tune.cpu:.1f} s cpu",
          flush=True)

    # --- random search, the same number of simulations
    n_evals = args.steps + 1
    with Timer() as t_rs:
        rs = tn.random_search(tuner.loss_value, tuner.init_params, n_evals, sigma=args.rs_sigma,
                              seed=args.seed)
    rs_ctrl = rs.params.to_controller(robot)
    peaks_rs, traj_rs = tn.peak_inputs(robot, maneuver, rs_ctrl, tf, n_save=args.peak_n_save,
                                       rtol=args.rtol, atol=args.rtol / 100, throw=False)
    print(f"random search best {rs.loss:.6g} after {n_evals} evaluations ({t_rs.wall:.1f} s)",
          flush=True)

    def loss_from_0(params):  # same compiled forward loss: t_from is a traced leaf
        loss, _ = tn.batch_value((params, weights_from_0), tuner.nominal_batch(), robot,
                                 maneuver, options)
        return float(loss)

    full = {"paper": loss_from_0(tuner.init_params), "tuned": loss_from_0(result.params),
            "random_search": loss_from_0(rs.params)}
    print(f"loss from t = 0: {full}", flush=True)
    info_end = machine_info()["uptime"]
    out = {
        "machine": info, "uptime_end": info_end, "args": vars(args),
        "loss_paper": loss_paper, "loss_tuned": loss_tuned, "loss_random_search": rs.loss,
        "ratio_tuned_over_paper": loss_tuned / loss_paper,
        "loss_from_t0": full,
        "terms_paper": terms_paper, "terms_tuned": terms_tuned,
        "peaks_paper": peaks_paper.tolist(), "peaks_tuned": peaks_tuned.tolist(),
        "peaks_random_search": peaks_rs.tolist(),
        "max_peak_ratio_tuned": float(np.max(peaks_tuned / peaks_paper)),
        "max_peak_ratio_random_search": float(np.max(peaks_rs / peaks_paper)),
        "tuned": tn.tuned_dict(result.params), "paper": tn.tuned_dict(tuner.init_params),
        "random_search": tn.tuned_dict(rs.params),
        "skipped_updates": result.n_skipped,
        "tune_wall_s": t_tune.wall, "tune_cpu_s": t_tune.cpu,
        "step_time_median_s": float(np.median(step_times[1:])) if step_times.size > 1 else None,
        "first_step_s": float(step_times[0]) if step_times.size else None,
        "forward_loss_s": t_f.wall, "random_search_wall_s": t_rs.wall,
        "history_loss": [r["loss"] for r in result.history],
        "random_search_history": rs.history,
    }
    brief = {k: v for k, v in out.items() if not k.startswith(("history", "random_search_h"))}
    print(json.dumps(brief, indent=1), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    if args.out:
        import matplotlib

        matplotlib.use("Agg")
        from jaxflex._plot_tuning import plot_loss_history, plot_maneuver_comparison

        d = Path(args.out)
        d.mkdir(parents=True, exist_ok=True)
        plot_loss_history(result.history, baseline=rs.history).savefig(d / "loss_history.png")
        plot_maneuver_comparison(ref, traj_tuned).savefig(d / "maneuver_before_after.png")
    if args.results:
        given = sys.argv[1:] if argv is None else argv
        cmd = "python benchmarks/bench_tuning.py " + " ".join(given)
        lines = [
            f"- date {info['date']}; machine: {info['nproc']} cores, {info['cpu']}; "
            f"{info['devices']}",
            f"- command: `{cmd}`",
            f"- load: start `{info['uptime']}`; end `{info_end}` (shared machine: times inflated)",
            f"- horizon t_final = {tf} s, loss over [{args.t_from:g}, {tf}] s, n_save = "
            f"{args.n_save}, rtol = {args.rtol:g}, composite stabilizer, nominal paper "
            f"maneuver, default LossWeights, limits = paper peaks",
            f"- loss: paper gains {loss_paper:.6g}; Adam {args.steps} steps (lr {args.lr}) "
            f"{loss_tuned:.6g} (ratio {loss_tuned / loss_paper:.3f}; target <= 0.5); random "
            f"search {n_evals} evaluations {rs.loss:.6g} (ratio {rs.loss / loss_paper:.3f})",
            f"- loss counted from t = 0 (same gains): paper {full['paper']:.6g}, tuned "
            f"{full['tuned']:.6g}, random search {full['random_search']:.6g}",
            f"- peak |u_k| / paper's, max over inputs: tuned "
            f"{out['max_peak_ratio_tuned']:.4f}, random search "
            f"{out['max_peak_ratio_random_search']:.4f} (target <= 1)",
            f"- tuned gains: t_s {out['tuned']['t_s']:.4g} s, lambda_e "
            f"{out['tuned']['lambda_e']:.4g}; skipped updates {result.n_skipped}",
            f"- time: tuning {t_tune.wall:.0f} s wall ({t_tune.cpu:.0f} s cpu) incl. first step "
            f"{out['first_step_s']:.1f} s; median step {out['step_time_median_s']:.2f} s; "
            f"forward loss {t_f.wall:.2f} s; random search {t_rs.wall:.0f} s",
        ]
        append_results(Path(args.results), f"bench_tuning ({info['date']})", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
