"""The gradient tuner against derivative-free search at equal cost (CMA-ES, random search).

The problem is the one ``jaxflex tune`` solves with its defaults: the paper robot and
maneuver, the paper's gains as the start, the normalized default objective (each term
divided by the untuned design's own value over [tau, t_final], the untuned peaks as
limits), 20 s horizon, rtol 1e-7. Two variants:

- ``--problem nominal``: the nominal maneuver (batch 1; a deterministic loss);
- ``--problem robust``: a fixed batch of ``--batch`` maneuvers (the nominal one and
  Monte Carlo samples of ``jaxflex.Scatter()``), the same batch for every method.

Every method minimizes the same loss in the same unconstrained parameters (log-gains,
logit of t_s; with ``--hold-switch`` t_s stays at 5 s in every method) and gets the
same budget, counted in forward-simulation equivalents:
one loss evaluation is 1; one value-and-gradient is its CPU time divided by a forward
evaluation's, measured in this run, interleaved (``cost_ratio``).

1. Adam (the tuner's default optimizer), ``--steps`` steps, with ``--backtrack K``
   halvings toward its last feasible iterate (each one a step of the budget);
2. L-BFGS (``optax.lbfgs`` with its zoom line search), stepped until it has spent
   Adam's CPU time;
3. CMA-ES (pycma, ``pip install cma``; the ``bench`` extra), ``sigma0 = --sigma`` in
   the unconstrained space, until the budget is spent;
4. random search (``tuning.random_search``, (1+1)-ES, initial step ``--sigma``), the
   same budget.

Every method is held to the same feasibility rule as the tuner's selection: a result
counts only if its check integral over the limits (``tuning.limit_excess``) is at most
``tuning.FEASIBILITY_TOLERANCE``. A derivative-free method checks each candidate that
would improve on its best with one more forward evaluation, under the check's weight
(``LossWeights.limit_probe = 1``), counted in its budget.

Reported per method: the best feasible loss reached, the evaluations, the CPU and
wall time; and the per-step cost of Adam
against one value-and-gradient (the tuner's overhead). JSON to ``--json``.

Example::

    python benchmarks/bench_tuning.py --problem nominal --steps 60 --json tune_nominal.json
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))


def _clock():
    return time.process_time(), time.perf_counter()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--problem", choices=("nominal", "robust"), default="nominal")
    ap.add_argument("--batch", type=int, default=8, help="batch of the robust problem")
    ap.add_argument("--stabilizer", default="composite")
    ap.add_argument("--steps", type=int, default=60, help="Adam steps (sets the budget)")
    ap.add_argument("--methods", default="adam,lbfgs,cma,random")
    ap.add_argument("--t-final", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sigma", type=float, default=0.3,
                    help="initial step of CMA-ES and random search, in log-gain units")
    ap.add_argument("--limit-margin", type=float, default=0.0,
                    help="the default objective's back-off from the limits (tune --limit-margin)")
    ap.add_argument("--limits", choices=("untuned", "pooled"), default="untuned",
                    help="the default objective's limits (tune --limits): each maneuver's own "
                    "untuned peaks, or the largest over the batch")
    ap.add_argument("--lr", type=float, default=0.05, help="Adam's step size")
    ap.add_argument("--hold-switch", action="store_true",
                    help="hold t_s at 5 s in every method (tune --switch-lr-scale 0): the "
                    "gains and lambda_e alone are searched")
    ap.add_argument("--hold-lambda-e", action="store_true",
                    help="hold lambda_e at the paper's value in every method "
                    "(tune --hold-lambda-e)")
    ap.add_argument("--tip-term", action="store_true",
                    help="score the time-weighted tip deflection too (tune --tip-term)")
    ap.add_argument("--backtrack", type=int, default=0,
                    help="Adam's halvings toward its last feasible iterate "
                    "(tuning.TuneConfig.backtrack; 0: the penalty alone)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import jax

    import jaxflex as jf
    import tuning as tn

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    batch = 1 if args.problem == "nominal" else args.batch
    options = tn.SimOptions(t_final=args.t_final, n_save=101, rtol=1e-7, atol=1e-9)

    def config(name="adam"):
        return tn.TuneConfig(stabilizer=args.stabilizer, options=options, t_switch=5.0,
                             batch_size=batch, resample=False, seed=args.seed,
                             learning_rate=args.lr, optimizer_name=name,
                             switch_lr_scale=0.0 if args.hold_switch else 0.1,
                             hold_lambda_e=args.hold_lambda_e,
                             backtrack=args.backtrack if name == "adam" else 0)

    c0, w0 = _clock()
    tuner = tn.Tuner(robot, maneuver, config(), limit_margin=args.limit_margin,
                     limits=True if args.limits == "untuned" else "pooled", tip=args.tip_term)
    c1, w1 = _clock()
    weights, eval_batch = tuner.weights, tuner.evaluation_batch()
    start = tuner.init_params
    print(f"setup (untuned peaks, normalization, gradient compile): {w1 - w0:.1f} s wall",
          flush=True)

    def forward(params) -> float:
        return float(tn.batch_value((params, weights), eval_batch, options)[0])

    probe = weights.replace(limit_probe=1.0)

    def excess(params, loss) -> float:
        """The check integral of ``params`` (whose loss is ``loss``): the same program
        under the check's weight 1, minus the loss."""
        return float(tn.batch_value((params, probe), eval_batch, options)[0]) - loss

    class Feasible:
        """A derivative-free method's view of the loss: the loss itself, the best
        feasible value so far, and the evaluations spent (checks included). Past the
        budget it evaluates nothing and returns inf. With ``rejects``, an infeasible
        candidate that would improve on the best reads as inf (a failed step)."""

        def __init__(self, budget: int, rejects: bool):
            self.best, self.n, self.budget, self.rejects = untuned, 0, budget, rejects

        def __call__(self, params) -> float:
            if self.n >= self.budget:
                return np.inf
            v = forward(params)
            self.n += 1
            if np.isfinite(v) and v < self.best:
                self.n += 1
                if excess(params, v) <= tn.FEASIBILITY_TOLERANCE:
                    self.best = v
                elif self.rejects:
                    return np.inf
            return v

    forward(start)  # compile
    fwd_cpu, vg_cpu, vg_wall = [], [], []
    for _ in range(3):
        a = _clock()
        forward(start)
        b = _clock()
        jax.block_until_ready(tuner.value_and_grad(start, eval_batch))
        c = _clock()
        fwd_cpu.append(b[0] - a[0])
        vg_cpu.append(c[0] - b[0])
        vg_wall.append(c[1] - b[1])
    t_fwd, t_vg = float(np.median(fwd_cpu)), float(np.median(vg_cpu))
    ratio = t_vg / t_fwd
    budget = int(math.ceil(args.steps * ratio))
    print(f"forward {t_fwd:.2f} s CPU, value-and-gradient {t_vg:.2f} s CPU: ratio {ratio:.2f}; "
          f"budget {budget} forward evaluations", flush=True)
    untuned = forward(start)
    print(f"untuned loss {untuned:.6g}, check {excess(start, untuned):.3g} s", flush=True)
    methods = args.methods.split(",")
    out = {"problem": args.problem, "batch": batch, "stabilizer": args.stabilizer,
           "steps": args.steps, "t_final": args.t_final, "cost_ratio": ratio,
           "limits": args.limits, "limit_margin": args.limit_margin,
           "hold_switch": args.hold_switch, "hold_lambda_e": args.hold_lambda_e,
           "tip_term": args.tip_term, "backtrack": args.backtrack,
           "forward_cpu_s": t_fwd, "value_and_grad_cpu_s": t_vg,
           "value_and_grad_wall_s": float(np.median(vg_wall)),
           "budget_forward_equivalents": budget, "untuned_loss": untuned, "sigma": args.sigma,
           "methods": {}}

    adam_cpu = None

    def failed(name, err):
        out["methods"][name] = {"error": f"{type(err).__name__}: {err}"}
        print(name, "failed:", err, flush=True)

    if "adam" in methods:
        try:
            a = _clock()
            res = tuner.run(args.steps)
            b = _clock()
            steps_cpu = [r["time_s"] for r in res.history]
            adam_cpu = b[0] - a[0]
            out["methods"]["adam"] = {
                "loss": forward(res.params), "selected_step": res.selected_step,
                "evaluations": args.steps, "cpu_s": adam_cpu, "wall_s": b[1] - a[1],
                "backtracks": int(sum(r["backtrack"] for r in res.history)),
                "median_step_wall_s": float(np.median(steps_cpu[1:])),
                "step_over_value_and_grad": float(np.median(steps_cpu[1:]) / np.median(vg_wall)),
                "history": [r["loss"] for r in res.history],
            }
            print("adam", {k: v for k, v in out["methods"]["adam"].items() if k != "history"},
                  flush=True)
        except Exception as err:  # a benchmark reports a failure and goes on
            failed("adam", err)
    if "lbfgs" in methods:
        try:
            # One step of a throwaway tuner compiles the line-search program, so that the
            # timed run counts run time only.
            warm = _clock()
            tn.Tuner(robot, maneuver, config("lbfgs"), weights=weights).step()
            compile_s = _clock()[1] - warm[1]
            lb = tn.Tuner(robot, maneuver, config("lbfgs"), weights=weights)
            limit = adam_cpu if adam_cpu is not None else budget * t_fwd
            a = _clock()
            history = []
            while _clock()[0] - a[0] < limit:
                history.append(lb.step()["loss"])
            b = _clock()
            out["methods"]["lbfgs"] = {"loss": forward(lb.params), "evaluations": len(history),
                                       "compile_and_first_step_wall_s": compile_s,
                                       "cpu_s": b[0] - a[0], "wall_s": b[1] - a[1],
                                       "history": history}
            print("lbfgs", out["methods"]["lbfgs"]["loss"], len(history), "steps", flush=True)
        except Exception as err:  # a benchmark reports a failure and goes on
            failed("lbfgs", err)
    if "cma" in methods:
        try:
            import cma
            import equinox as eqx

            dynamic, static = eqx.partition(start, eqx.is_inexact_array)
            leaves, treedef = jax.tree.flatten(dynamic)
            sizes = [int(np.size(x)) for x in leaves]
            frozen = np.concatenate([
                np.full(n, (name == "log_lambda_e" and bool(tuner.frozen))
                        or (name == "switch_logit" and args.hold_switch))
                for n, name in zip(sizes, _leaf_names(start))])
            x0 = np.concatenate([np.ravel(np.asarray(x)) for x in leaves])

            def unflatten(x):
                x = np.where(frozen, x0, x)
                parts, k = [], 0
                for leaf, n in zip(leaves, sizes):
                    parts.append(jax.numpy.asarray(x[k:k + n].reshape(np.shape(leaf))))
                    k += n
                return eqx.combine(jax.tree.unflatten(treedef, parts), static)

            es = cma.CMAEvolutionStrategy(x0[~frozen], args.sigma, {"seed": args.seed + 1,
                                                             "verbose": -9})
            full = x0.copy()
            # CMA-ES ranks by the penalized loss; only a would-be best is checked.
            f = Feasible(budget, rejects=False)
            history = []
            a = _clock()
            while f.n < budget:
                cands = es.ask()
                vals = []
                for z in cands:
                    full[~frozen] = z
                    v = f(unflatten(full))
                    vals.append(v if np.isfinite(v) else 1e12)
                    history.append(f.best)
                es.tell(cands, vals)
            b = _clock()
            best, n_eval = f.best, f.n
            out["methods"]["cma"] = {"loss": best, "evaluations": n_eval, "cpu_s": b[0] - a[0],
                                     "wall_s": b[1] - a[1], "history": history}
            print("cma", best, n_eval, flush=True)
        except Exception as err:  # a benchmark reports a failure and goes on
            failed("cma", err)
    if "random" in methods:
        try:
            a = _clock()
            # An infeasible improvement is a failed step of the (1+1)-ES.
            f = Feasible(budget, rejects=True)
            import equinox as eqx

            held = [k for k, on in (("switch_logit", args.hold_switch),
                                    ("log_lambda_e", bool(tuner.frozen))) if on]

            def search_fn(p, f=f):
                # The held parameters stay at the start, as in Adam and CMA-ES.
                if not held:
                    return f(p)
                return f(eqx.tree_at(lambda q: [getattr(q, k) for k in held], p,
                                     [getattr(start, k) for k in held]))
            rs = tn.random_search(search_fn, start, budget, sigma=args.sigma, seed=args.seed)
            b = _clock()
            out["methods"]["random"] = {"loss": f.best, "evaluations": f.n,
                                        "cpu_s": b[0] - a[0], "wall_s": b[1] - a[1],
                                        "history": rs.history}
            print("random", f.best, f.n, flush=True)
        except Exception as err:  # a benchmark reports a failure and goes on
            failed("random", err)
    for name, m in out["methods"].items():
        if "loss" in m:
            m["ratio_to_untuned"] = m["loss"] / untuned
    if "loss" in out["methods"].get("adam", {}) and "loss" in out["methods"].get("cma", {}):
        out["adam_over_cma"] = out["methods"]["adam"]["loss"] / out["methods"]["cma"]["loss"]
    print(json.dumps({k: v for k, v in out.items() if k != "methods"}, indent=1))
    for name, m in out["methods"].items():
        if "loss" not in m:
            continue
        print(f"| {name} | {m['loss']:.4g} | {m['ratio_to_untuned']:.3f} | {m['evaluations']} "
              f"| {m['cpu_s']:.0f} |")
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))
    return 0


def _leaf_names(params) -> list[str]:
    """The field name of each array leaf of a TunableParams, in flattening order."""
    names = []
    for name in ("log_lambda_e", "switch_logit", "log_q", "log_r", "log_qf", "log_rf",
                 "log_velocity_gain"):
        if getattr(params, name) is not None:
            names.append(name)
    return names


if __name__ == "__main__":
    sys.exit(main())
