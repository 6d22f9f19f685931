"""The derivative of the tuning loss with respect to the switching time, three ways.

For one design (the paper's gains, or a gains file) at a switching time before the
end of the reference (``t_s < tau``, where the tuner moves the paper design), this
prints, at each solver tolerance: the reverse-mode derivative of the tuner's loss in
the switching logit (``tuning.batch_value_and_grad``, the tuner's own program), the
forward-mode one (``jax.jvp`` with ``DirectAdjoint``) and central differences of the
loss at ``h`` = 1e-3, 1e-4 and 1e-5. The derivative through the solve should tend to
the central differences as the tolerance shrinks; ``jaxflex/_simulate.py``
(``_DetachedStepSizes``) says what breaks that when the step sizes carry a
derivative. ``--term`` restricts the loss to one weighted term.

Example::

    python benchmarks/bench_switch_gradient.py --stabilizer decoupled --t-switch 4.93 \\
        --rtols 1e-7,1e-9 --json switch_gradient.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

TERMS = ("tracking", "elastic", "effort", "limit", "terminal", "tip")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--stabilizer", choices=("composite", "decoupled", "velocity"),
                    default="decoupled")
    ap.add_argument("--t-switch", type=float, default=4.93,
                    help="switching time of the paper's gains, s (ignored with --gains)")
    ap.add_argument("--gains", type=Path, default=None, help="a tuned.json to use instead")
    ap.add_argument("--rtols", default="1e-7,1e-8,1e-9", help="comma-separated; atol = rtol/100")
    ap.add_argument("--term", choices=TERMS, default=None,
                    help="score this weighted term alone (default: the whole loss)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    rtols = [float(x) for x in args.rtols.split(",")]
    if not all(0 < r < 1 for r in rtols):
        ap.error(f"--rtols {args.rtols}: expected tolerances in (0, 1)")

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    config = tn.TuneConfig(stabilizer=args.stabilizer, options=tn.SimOptions(), t_switch=5.0)
    tuner = tn.Tuner(robot, maneuver, config)  # the default objective (normalized at 5 s)
    if args.gains is not None:
        ctrl = tn.load_tuned(args.gains, robot, args.stabilizer)
        params = tn.TunableParams.from_controller(ctrl, config.bounds)
    else:
        params = tn.TunableParams.paper(robot, args.stabilizer, args.t_switch, config.bounds)
    weights = tuner.weights
    if args.term is not None:
        weights = eqx.tree_at(lambda w: tuple(getattr(w, k) for k in TERMS), weights,
                              tuple(getattr(weights, k) * (k == args.term) for k in TERMS))
    batch = tuner.evaluation_batch()

    def shifted(h):
        return eqx.tree_at(lambda p: p.switch_logit, params, params.switch_logit + h)

    rows = []
    for rtol in rtols:
        options = tn.SimOptions(rtol=rtol, atol=rtol / 100)
        direct = tn.SimOptions(rtol=rtol, atol=rtol / 100, adjoint="direct")
        (loss, _), (grads, _) = tn.batch_value_and_grad((params, weights), batch, options)

        def along_logit(s, direct=direct):
            p = eqx.tree_at(lambda p: p.switch_logit, params, s)
            return tn.batch_loss((p, weights), batch, direct)[0]

        forward_mode = jax.jit(lambda s, f=along_logit: jax.jvp(f, (s,), (jnp.ones(()),))[1])
        central = {}
        for h in (1e-3, 1e-4, 1e-5):
            up = float(tn.batch_value((shifted(h), weights), batch, options)[0])
            down = float(tn.batch_value((shifted(-h), weights), batch, options)[0])
            central[f"{h:g}"] = (up - down) / (2 * h)
        row = {"rtol": rtol, "loss": float(loss), "reverse": float(grads.switch_logit),
               "forward_mode": float(forward_mode(params.switch_logit)), "central": central}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"stabilizer": args.stabilizer, "t_s": float(params.t_switch()),
           "gains": None if args.gains is None else str(args.gains), "term": args.term,
           "dt_s_dlogit": float(jax.grad(lambda s: eqx.tree_at(
               lambda p: p.switch_logit, params, s).t_switch())(params.switch_logit)),
           "rows": rows}
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
