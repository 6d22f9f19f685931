"""Tuned designs scored again on a held-out Monte Carlo set, against the untuned one.

Each ``--gains`` file is a ``tuned.json`` of ``jaxflex tune`` on the paper robot and
maneuver. Every design runs on the same ``--n`` held-out maneuvers (seed ``--seed``)
with ``tuning.holdout``, on its current save grid, and each tuned design gets the
verdict that ``jaxflex tune`` writes into ``holdout.json`` (lower median and 95th
percentile of the loss and of the tip settling time, no higher 95th percentile of any
peak input). The loss is the held-out loss of the FIRST file's objective (its scored
terms and normalization, without the limit penalty), so that the designs are compared
on one loss. JSON to ``--json``.

Example::

    python benchmarks/bench_holdout.py --gains tuned_b8_tip/tuned.json --json holdout.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--gains", type=Path, nargs="+", required=True,
                    help="tuned.json files of jaxflex tune (composite, decoupled or velocity)")
    ap.add_argument("--n", type=int, default=256, help="held-out maneuvers")
    ap.add_argument("--seed", type=int, default=1, help="their Monte Carlo seed")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import numpy as np

    import jaxflex as jf
    import tuning as tn
    from tuning._cli import _holdout_verdict, _holdout_weights

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    first = json.loads(args.gains[0].read_text())
    stabilizer = first["stabilizer"]
    saved = dict(first["objective"]["weights"])
    weights = _holdout_weights(tn.LossWeights(**{k: v for k, v in saved.items()
                                                 if k != "u_limit"}))
    options = tn.SimOptions(**first["config"]["options"])
    bounds = tuple(first["t_bounds"])
    designs = {"untuned": tn.TunableParams.paper(robot, stabilizer, 5.0, bounds)}
    for path in args.gains:
        controller = tn.load_tuned(path, robot, stabilizer)
        designs[str(path)] = tn.TunableParams.from_controller(controller, bounds)
    start = time.perf_counter()
    result = tn.holdout(robot, maneuver, designs, weights, options, n=args.n, seed=args.seed)
    wall = time.perf_counter() - start
    out = {"n": args.n, "seed": args.seed, "wall_s": wall, "designs": {}}
    base = result.summary["designs"]["untuned"]
    for name, stats in result.summary["designs"].items():
        verdict = {} if name == "untuned" else _holdout_verdict(
            {"designs": {"untuned": base, "tuned": stats}})
        ratio = (np.asarray(stats["peak_u"]["p95"]) / np.asarray(base["peak_u"]["p95"])).tolist()
        out["designs"][name] = {"summary": stats, "verdict": verdict, "peak_u_p95_ratio": ratio}
        print(f"{name}: loss p50 {stats['loss']['p50']:.4g} p95 {stats['loss']['p95']:.4g}; "
              f"tip settling p50 {stats['tip_settling_time']['p50']:.3f} s "
              f"p95 {stats['tip_settling_time']['p95']:.3f} s; peak |u| p95 / untuned "
              f"{np.array2string(np.asarray(ratio), precision=4)}", flush=True)
        if verdict:
            print(f"  verdict: {verdict}", flush=True)
    print(f"{len(designs) * args.n} simulations in {wall:.1f} s wall", flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=2, allow_nan=True) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
