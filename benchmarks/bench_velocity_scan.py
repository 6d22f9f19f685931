"""The default tuning loss of velocity feedback over a grid of its two tuned gains.

``jaxflex tune --stabilizer velocity`` tunes two numbers on the nominal maneuver: the
velocity gain ``lambda`` and the switching time ``t_s`` (``lambda_e`` does nothing
there: tracking is exact). With two parameters the whole feasible set can be looked
at, so whether the tuner's default objective can be halved is a question of a grid,
not of the optimizer. This script evaluates the tuner's own loss (the same
``tuning.Tuner``, weights and limits as the CLI's defaults) at every point of
``--lambda`` x ``--t-switch`` with the tuner's own compiled value-and-gradient, which
gives the loss's weighted terms and the check integral over the limits as the tuner
reads them (``tuning.limit_excess``, off the gradient in the weights). A point is
feasible when the check is at most ``tuning.FEASIBILITY_TOLERANCE``, the rule the
tuner selects by.

Writes the grid to ``--json`` and ``--csv`` and a map of the loss with the infeasible
points marked to ``--png``; prints the lowest feasible loss and where it is.

Example::

    python benchmarks/bench_velocity_scan.py --json scan_v.json --csv scan_v.csv --png scan_v.png
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

DEFAULT_LAMBDA = "0.5,0.6,0.7,0.8,0.85,0.9,0.95,0.98,1,1.02,1.05,1.1,1.2,1.5,2"
DEFAULT_T_SWITCH = "4.996,4.998,5,5.002,5.005,5.01,5.02,5.05,5.1,5.2,5.5"


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--lambda", dest="lam", default=DEFAULT_LAMBDA,
                    help="velocity gains, as multiples of the paper's (comma-separated)")
    ap.add_argument("--t-switch", default=DEFAULT_T_SWITCH, help="switching times, s")
    ap.add_argument("--t-final", type=float, default=20.0)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args(argv)
    lams, tss = _floats(args.lam), _floats(args.t_switch)
    for name, vals in (("--lambda", lams), ("--t-switch", tss)):
        if not vals or min(vals) <= 0:
            ap.error(f"{name} = {vals!r}; expected positive numbers")

    import equinox as eqx

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    # The CLI's defaults: 20 s, rtol 1e-7, atol rtol/100, the untuned peaks as limits.
    options = tn.SimOptions(t_final=args.t_final, n_save=101, rtol=1e-7, atol=1e-9)
    config = tn.TuneConfig(stabilizer="velocity", options=options, t_switch=5.0)
    lo, hi = config.bounds
    for t in tss:
        if not lo < t < hi:
            ap.error(f"--t-switch {t}; expected inside the tuner's bounds ({lo}, {hi})")
    tuner = tn.Tuner(robot, maneuver, config)
    batch, start = tuner.evaluation_batch(), tuner.init_params

    def at(lam: float, t_s: float):
        # The paper design switched at t_s (the library's own map onto the switching
        # logit), with its velocity gain scaled by lam.
        p = tn.TunableParams.paper(robot, "velocity", t_s, (lo, hi))
        return eqx.tree_at(lambda q: q.log_velocity_gain, p, p.log_velocity_gain + np.log(lam))

    rows, t0 = [], time.perf_counter()
    for lam in lams:
        for t_s in tss:
            loss, terms, _, aux = tuner.value_and_grad(at(lam, t_s), batch)
            terms = {k: float(v) for k, v in terms.items()}
            check = terms.pop("limit_excess")
            rows.append({"lambda_factor": lam, "t_s": t_s, "loss": float(loss), **terms,
                         "check_s": check, "feasible": bool(check <= tn.FEASIBILITY_TOLERANCE),
                         "status": int(np.asarray(aux["status"])[0])})
            print(f"lambda x{lam:<5g} t_s {t_s:<6g} loss {float(loss):9.5f} "
                  f"(elastic {terms['elastic']:.3f} effort {terms['effort']:.3f} terminal "
                  f"{terms['terminal']:.3f} limit {terms['limit']:.3g}) check {check:9.3g} s",
                  flush=True)
    wall = time.perf_counter() - t0
    feasible = [r for r in rows if r["feasible"]]
    best = min(feasible, key=lambda r: r["loss"]) if feasible else None
    untuned = float(tuner.value_and_grad(start, batch)[0])
    out = {"stabilizer": "velocity", "t_final": args.t_final, "untuned_loss": untuned,
           "feasibility_tolerance_s": tn.FEASIBILITY_TOLERANCE, "evaluations": len(rows),
           "wall_s": wall, "best_feasible": best, "n_feasible": len(feasible), "grid": rows}
    print(json.dumps({k: v for k, v in out.items() if k != "grid"}, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    if args.png:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        grid = np.array([[r["loss"] for r in rows[i * len(tss):(i + 1) * len(tss)]]
                         for i in range(len(lams))])
        ok = np.array([[r["feasible"] for r in rows[i * len(tss):(i + 1) * len(tss)]]
                       for i in range(len(lams))])
        fig, ax = plt.subplots(figsize=(7, 5))
        im = ax.imshow(np.log10(grid), origin="lower", aspect="auto", cmap="viridis")
        for i in range(len(lams)):
            for j in range(len(tss)):
                ax.text(j, i, f"{grid[i, j]:.3g}" + ("" if ok[i, j] else "\nover"),
                        ha="center", va="center", fontsize=6,
                        color="white" if ok[i, j] else "red")
        ax.set_xticks(range(len(tss)), [f"{t:g}" for t in tss])
        ax.set_yticks(range(len(lams)), [f"{x:g}" for x in lams])
        ax.set_xlabel("t_s (s)")
        ax.set_ylabel("lambda / paper lambda")
        ax.set_title("velocity feedback: default tuning loss (\"over\": crosses a limit)")
        fig.colorbar(im, ax=ax, label="log10 loss")
        fig.tight_layout()
        fig.savefig(args.png, dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main())
