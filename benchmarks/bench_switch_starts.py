"""The gradient tuner started from several switching times, on one objective.

The default objective (``jaxflex tune``'s: terms normalized by the paper design at
``--t-switch`` and limits at its own peaks) is fixed once; then, for each start in
``--starts``, the tuner runs ``--steps`` default Adam steps from the paper's gains
switched at that time, and the script reports the start's own loss and the run's
selected (lowest feasible) loss on that one objective. A start whose loss is already
below the paper design's shows where a local tuner that begins at ``--t-switch``
does not reach: the loss is rough in ``t_s`` (benchmarks/README.md, "What stops the
tuner on decoupled and velocity feedback"), and a search over starts in ``t_s`` is
one way past it.

Example::

    python benchmarks/bench_switch_starts.py --stabilizer velocity --starts 4.4,4.6 \\
        --steps 100 --json starts.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--stabilizer", choices=("composite", "decoupled", "velocity"),
                    default="velocity")
    ap.add_argument("--starts", default="4.4,4.6", help="switching times to start from, s")
    ap.add_argument("--t-switch", type=float, default=5.0,
                    help="switching time of the design that sets the objective, s")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    starts = [float(x) for x in args.starts.split(",")]
    if args.steps < 0:
        ap.error(f"--steps {args.steps}: expected >= 0")

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    config = tn.TuneConfig(stabilizer=args.stabilizer, t_switch=args.t_switch)
    lo, hi = config.bounds
    bad = [t for t in starts if not lo < t < hi]
    if bad:
        ap.error(f"--starts {args.starts}: {bad} outside the switching bounds ({lo}, {hi}) s")
    reference = tn.Tuner(robot, maneuver, config)
    weights = reference.weights
    rows = []
    for t_s in starts:
        init = tn.TunableParams.paper(robot, args.stabilizer, t_s, config.bounds)
        tuner = tn.Tuner(robot, maneuver, config, weights=weights, init=init)
        start = tuner.evaluate(init)
        t0 = time.perf_counter()
        result = tuner.run(args.steps)
        wall = time.perf_counter() - t0
        chosen = tuner.evaluate(result.params)
        row = {"start_t_s": t_s, "start_loss": start["loss"],
               "start_feasible": start["limit_excess"] <= tn.FEASIBILITY_TOLERANCE,
               "selected_step": result.selected_step, "loss": chosen["loss"],
               "terms": {k: chosen[k] for k in tn.TERMS},
               "t_s": float(result.params.t_switch()),
               "n_feasible": int(sum(bool(r["feasible"]) for r in result.history)),
               "tuning_wall_s": wall}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"stabilizer": args.stabilizer, "objective_t_switch": args.t_switch,
           "objective_untuned_loss": reference.evaluate(reference.init_params)["loss"],
           "steps": args.steps, "starts": rows}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
