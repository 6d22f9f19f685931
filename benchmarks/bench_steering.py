"""The gradient tuner near its limits: steering margins and step-size schedules.

The default objective (``jaxflex tune``'s: terms normalized by the paper design at
``--t-switch``, limits at its own peaks) is fixed once. Then, for each variant in
``--variants``, the tuner runs ``--steps`` Adam steps from the paper's gains switched
at ``--start`` with that variant's steering margin (``TuneConfig.steering_margin``)
and step-size schedule (``TuneConfig.lr_schedule``), and the script reports the
selected (lowest feasible) loss on the one objective, how many iterates were
feasible, and the loss and check integral of the last ten. A variant whose last
iterates all break the limits (check above ``tuning.FEASIBILITY_TOLERANCE``) shows a
penalty whose minimum lies outside its boundary; a margin that holds them inside
shows what the back-off costs.

A variant is ``MARGIN:SCHEDULE``, e.g. ``0.005:cosine`` or ``0:constant``.

Example::

    python benchmarks/bench_steering.py --stabilizer decoupled --start 4.0 \\
        --variants 0:cosine,0.002:cosine,0.005:cosine,0.005:constant --json steering.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def parse_variants(spec: str) -> list[tuple[float, str]]:
    out = []
    for item in spec.split(","):
        margin, _, schedule = item.partition(":")
        out.append((float(margin), schedule or "cosine"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--stabilizer", choices=("composite", "decoupled", "velocity"),
                    default="decoupled")
    ap.add_argument("--start", type=float, default=4.0,
                    help="switching time of the paper's gains the runs start from, s")
    ap.add_argument("--t-switch", type=float, default=5.0,
                    help="switching time of the design that sets the objective, s")
    ap.add_argument("--variants", default="0:cosine,0.005:cosine",
                    help="comma-separated MARGIN:SCHEDULE (steering margin, lr schedule)")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    try:
        variants = parse_variants(args.variants)
    except ValueError:
        ap.error(f"--variants {args.variants}: expected MARGIN:SCHEDULE,... e.g. 0.005:cosine")
    if args.steps < 1:
        ap.error(f"--steps {args.steps}: expected >= 1")

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    base = tn.TuneConfig(stabilizer=args.stabilizer, t_switch=args.t_switch)
    lo, hi = base.bounds
    if not lo < args.start < hi:
        ap.error(f"--start {args.start}: outside the switching bounds ({lo}, {hi}) s")
    configs = []
    for margin, schedule in variants:
        try:
            configs.append(tn.TuneConfig(stabilizer=args.stabilizer, t_switch=args.t_switch,
                                         learning_rate=args.lr, lr_schedule=schedule,
                                         schedule_steps=args.steps, steering_margin=margin))
        except ValueError as e:
            ap.error(f"--variants {margin}:{schedule}: {e}")
    reference = tn.Tuner(robot, maneuver, base)
    weights = reference.weights
    init = tn.TunableParams.paper(robot, args.stabilizer, args.start, base.bounds)
    rows = []
    for (margin, schedule), config in zip(variants, configs):
        tuner = tn.Tuner(robot, maneuver, config, weights=weights, init=init)
        t0 = time.perf_counter()
        result = tuner.run(args.steps)
        wall = time.perf_counter() - t0
        chosen = tuner.evaluate(result.params)
        last = result.history[-10:]
        row = {"steering_margin": margin, "lr_schedule": schedule,
               "selected_step": result.selected_step, "loss": chosen["loss"],
               "loss_ratio": chosen["loss"] / reference.evaluate()["loss"],
               "terms": {k: chosen[k] for k in tn.TERMS},
               "t_s": float(result.params.t_switch()),
               "n_feasible": int(sum(bool(r["feasible"]) for r in result.history)),
               "last10_loss": [r["loss"] for r in last],
               "last10_limit_excess": [r["limit_excess"] for r in last],
               "tuning_wall_s": wall}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "terms"}), flush=True)
    out = {"stabilizer": args.stabilizer, "start_t_s": args.start,
           "objective_t_switch": args.t_switch, "steps": args.steps, "lr": args.lr,
           "objective_untuned_loss": reference.evaluate()["loss"], "variants": rows}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
