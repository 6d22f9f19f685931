"""One weighted term of the untuned loss, read by four programs.

The loss is linear in each weight, so the weighted term ``w_x dL/dw_x`` has four
independent readings: the forward program with every other weight set to zero; the
forward-mode derivative along ``w_x`` (``jax.jvp``, with diffrax's ``DirectAdjoint``);
the reverse-mode derivative in ``w_x`` alone; and the tuner's joint value-and-gradient
in the parameters and the weights (``tuning.Tuner.value_and_grad``), the program that
normalizes the default objective and reports its terms. On the paper robot at the
tuner's tolerances they need not agree to round-off; this script prints by how much
they differ, for ``--stabilizer`` and ``--term``.

Example::

    python benchmarks/bench_term_programs.py --stabilizer decoupled --term elastic
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

TERMS = ("tracking", "elastic", "effort", "terminal")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--stabilizer", choices=("composite", "decoupled", "velocity"),
                    default="decoupled")
    ap.add_argument("--term", choices=TERMS, default="elastic")
    ap.add_argument("--rtol", type=float, default=1e-7)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()

    def options(adjoint):
        return tn.SimOptions(t_final=20.0, n_save=101, rtol=args.rtol, atol=args.rtol / 100,
                             adjoint=adjoint)

    tuner = tn.Tuner(robot, maneuver, tn.TuneConfig(stabilizer=args.stabilizer,
                                                    options=options("recursive"),
                                                    t_switch=5.0))
    w, batch, p = tuner.weights, tuner.evaluation_batch(), tuner.init_params

    def loss(c, adjoint="recursive"):
        scaled = eqx.tree_at(lambda x: getattr(x, args.term), w, getattr(w, args.term) * c)
        return tn.batch_loss((p, scaled), batch, options(adjoint))[0]

    only = eqx.tree_at(lambda x: tuple(getattr(x, k) for k in TERMS + ("limit",)), w,
                       tuple(getattr(w, k) if k == args.term else 0.0 * getattr(w, k)
                             for k in TERMS + ("limit",)))
    one = jnp.asarray(1.0)
    out = {
        "stabilizer": args.stabilizer, "term": args.term, "rtol": args.rtol,
        "forward_alone": float(tn.batch_value((p, only), batch, options("recursive"))[0]),
        "forward_mode": float(jax.jit(
            lambda c: jax.jvp(lambda x: loss(x, "direct"), (c,), (jnp.ones(()),))[1])(one)),
        "reverse_mode_alone": float(jax.jit(jax.grad(loss))(one)),
        "tuner_value_and_grad": float(tuner.value_and_grad(p, batch)[1][args.term]),
    }
    ref = out["forward_alone"]
    out["relative_to_forward"] = {k: out[k] / ref - 1 for k in
                                  ("forward_mode", "reverse_mode_alone", "tuner_value_and_grad")}
    print(json.dumps(out, indent=1))
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
