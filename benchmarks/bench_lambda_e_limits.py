"""How far ``lambda_e`` alone moves the robust batch's check over the actuator limits.

The problem is ``jaxflex tune --stabilizer composite --batch B --limit-margin M``'s: the
paper robot and maneuver, a fixed batch of ``B`` maneuvers, each held to the untuned
design's own peaks. The untuned design's inputs 1-5 peak in the inverse phase, so their
limits are set there, and ``lambda_e`` is the only tuned parameter that changes that
phase (with ``t_s`` held). This script scales ``lambda_e`` of the paper design by each
factor of ``--factors``, with every other gain at the paper's, and prints the check
integral over the limits (``tuning.limit_excess``, s; feasible at most
``tuning.FEASIBILITY_TOLERANCE``) and the batch loss. JSON to ``--json``.

Example::

    python benchmarks/bench_lambda_e_limits.py --factors 1,0.9995,1.0005,1.0027
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--limit-margin", type=float, default=0.02)
    ap.add_argument("--factors", default="1,0.9995,1.0005,1.0027",
                    help="comma-separated factors on the paper's lambda_e")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import equinox as eqx
    import numpy as np

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    config = tn.TuneConfig(batch_size=args.batch, switch_lr_scale=0.0)
    tuner = tn.Tuner(robot, maneuver, config, limit_margin=args.limit_margin)
    start = tuner.init_params
    rows = []
    for factor in (float(f) for f in args.factors.split(",")):
        params = eqx.tree_at(lambda p: p.log_lambda_e, start,
                             start.log_lambda_e + np.log(factor))
        out = tuner.evaluate(params)
        rows.append({"factor": factor, "check_s": out["limit_excess"], "loss": out["loss"],
                     "feasible": out["limit_excess"] <= tn.FEASIBILITY_TOLERANCE})
        print(f"lambda_e x {factor}: check {out['limit_excess']:.3e} s "
              f"({'feasible' if rows[-1]['feasible'] else 'outside the limits'}), "
              f"loss {out['loss']:.6f}", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps({"batch": args.batch, "limit_margin": args.limit_margin,
                                         "tolerance_s": tn.FEASIBILITY_TOLERANCE,
                                         "rows": rows}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
