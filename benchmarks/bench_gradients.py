r"""Cost of one gradient of the closed-loop loss vs one forward simulation, per adjoint.

Unit of work: the tuner's loss (``tuning.closed_loop_loss``, default ``LossWeights``)
of one maneuver under the composite stabilizer, as a function of all its tuned gains
(``lambda_e``, ``t_s``, ``diag Q``, ``diag R``). For each diffrax adjoint the script
compiles the forward loss and its gradient separately (compile times reported
apart), then times ``--repeats`` calls of each and reports the ratio
``gradient / forward`` (target <= 5). Accuracy: the gradient of every adjoint is
compared with the first one, and, per parameter group, its directional derivative
along a random direction with a central finite difference of the forward loss at
tight tolerances (``--fd-rtol``); ``--tight-grad`` adds the gradient at that tolerance.

Adjoints: ``recursive`` = ``RecursiveCheckpointAdjoint()`` (diffrax's default, log2
(max_steps) checkpoints), ``recursive-K`` = the same with K checkpoints,
``direct`` = ``DirectAdjoint()``. ``BacksolveAdjoint`` is attempted and its error
reported: jaxflex's solve uses a diffrax ``Event`` and closes over the gains.

Times are wall clock and process CPU time (the machine may be shared; report the
load). Examples::

    python benchmarks/bench_gradients.py --robot paper --t-final 8 \
        --adjoints recursive,recursive-2000
    python benchmarks/bench_gradients.py --robot tiny --adjoints recursive,direct,backsolve
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_throughput import Timer, machine_info  # noqa: E402


def problem(kind: str, t_final: float):
    import jaxflex as jf

    deg = np.pi / 180
    if kind == "paper":
        robot, maneuver, t_s = jf.Robot.paper(), jf.Maneuver.paper(), 5.0
    elif kind == "tiny":  # one link, one mode: the test suite's problem
        robot = jf.Robot.paper(n_links=1, n_modes=1)
        maneuver = jf.Maneuver(np.array([0.5, -0.5, 60 * deg, 45 * deg]),
                               np.array([0.0, 0.0, 90 * deg, 90 * deg]), tau=2.0,
                               zd0=np.array([0.05, -0.05, 0.02, 0.03, 0.0]))
        t_s = 0.5 * t_final
    else:
        raise SystemExit(f"--robot {kind!r}: expected paper or tiny")
    return robot, maneuver, t_s


def parse_adjoint(name: str):
    import diffrax

    if name == "recursive":
        return "recursive", None, diffrax.RecursiveCheckpointAdjoint()
    if name.startswith("recursive-"):
        k = int(name.split("-", 1)[1])
        return "recursive", k, diffrax.RecursiveCheckpointAdjoint(checkpoints=k)
    if name == "direct":
        return "direct", None, diffrax.DirectAdjoint()
    if name == "backsolve":
        return None, None, diffrax.BacksolveAdjoint()
    raise SystemExit(f"unknown adjoint {name!r}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--robot", default="paper", help="paper (2 links, 2 modes) or tiny")
    ap.add_argument("--t-final", type=float, default=20.0, help="horizon, s")
    ap.add_argument("--adjoints", default="recursive,recursive-4000,direct,backsolve",
                    help="comma-separated: recursive, recursive-K, direct, backsolve")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls of each function")
    ap.add_argument("--rtol", type=float, default=1e-7, help="ODE tolerance (atol = rtol/100)")
    ap.add_argument("--fd-rtol", type=float, default=1e-10,
                    help="ODE tolerance of the finite-difference reference")
    ap.add_argument("--n-save", type=int, default=101)
    ap.add_argument("--tight-grad", action="store_true",
                    help="also compare the gradient at --fd-rtol with the FD")
    ap.add_argument("--json", default=None, help="write the results to this file")
    args = ap.parse_args(argv)

    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxflex as jf
    import tuning as tn

    info = machine_info()
    print(json.dumps(info), flush=True)
    robot, maneuver, t_s = problem(args.robot, args.t_final)
    params = tn.TunableParams.paper(robot, "composite", t_s, (0.05 * args.t_final,
                                                               0.95 * args.t_final))
    weights = tn.LossWeights()
    # One random unit direction per parameter group (zero on the other groups).
    rng = np.random.default_rng(0)
    groups = [f for f in ("log_lambda_e", "switch_logit", "log_q", "log_r")
              if getattr(params, f) is not None]
    zero = jax.tree.map(jnp.zeros_like, params)

    def direction_of(field):
        x = np.asarray(getattr(params, field))
        d = rng.standard_normal(x.shape)
        d = d / np.linalg.norm(d) if d.ndim else np.asarray(1.0)
        return eqx.tree_at(lambda p: getattr(p, field), zero, jnp.asarray(d))

    directions = {f: direction_of(f) for f in groups}

    def make_loss(adjoint, rtol):
        def loss(p):
            ctrl = p.to_controller(robot)
            cost = tn.running_cost(weights, robot)
            traj = jf.simulate(robot, maneuver, ctrl, args.t_final, n_save=args.n_save,
                               rtol=rtol, atol=rtol / 100, adjoint=adjoint, running_cost=cost,
                               throw=False)
            x_err = jnp.concatenate([traj.z[-1] - maneuver.target_state(robot), traj.zd[-1]])
            return traj.cost + weights.terminal * jnp.sum(x_err**2), traj.num_steps
        return loss

    def timed(fn, *a):
        with Timer() as t:
            out = jax.block_until_ready(fn(*a))
        return out, t

    results = {"machine": info, "args": vars(args), "adjoints": {}}
    # The forward simulation: the loss with the default adjoint, not differentiated.
    fwd = eqx.filter_jit(make_loss(None, args.rtol))
    (val, steps), tc = timed(fwd, params)
    runs = [timed(fwd, params)[1] for _ in range(args.repeats)]
    fwd_wall = float(np.median([t.wall for t in runs]))
    fwd_cpu = float(np.median([t.cpu for t in runs]))
    results["forward"] = {"loss": float(val), "num_steps": int(steps),
                          "compile_plus_first_wall_s": tc.wall, "wall_s": fwd_wall,
                          "cpu_s": fwd_cpu}
    print(f"forward: loss {float(val):.10g}, {int(steps)} steps, compile+first {tc.wall:.1f} s, "
          f"run {fwd_wall:.3f} s wall / {fwd_cpu:.3f} s cpu", flush=True)

    # Finite-difference references of the directional derivatives, tight tolerances.
    fd_loss = eqx.filter_jit(make_loss(None, args.fd_rtol))
    h = 1e-4

    def shifted(d, s):
        return jax.tree.map(lambda x, dx: x + s * dx, params, d)

    fd = {}
    with Timer() as t_fd:
        for f, d in directions.items():
            fd[f] = (float(fd_loss(shifted(d, h))[0]) - float(fd_loss(shifted(d, -h))[0])) / (2 * h)
    results["fd_directional"] = fd
    print(f"central FD per group (rtol {args.fd_rtol:g}, h {h:g}; {t_fd.wall:.0f} s): {fd}",
          flush=True)

    def directional(g):
        return {f: float(sum(jnp.sum(a * b) for a, b in zip(jax.tree.leaves(g),
                                                             jax.tree.leaves(d))))
                for f, d in directions.items()}

    def rel_errors(dd):
        return {f: abs(dd[f] - fd[f]) / abs(fd[f]) if fd[f] != 0 else float("nan") for f in fd}

    ref = None
    for name in args.adjoints.split(","):
        _, _, adjoint = parse_adjoint(name)
        grad = eqx.filter_jit(eqx.filter_grad(lambda p, a=adjoint: make_loss(a, args.rtol)(p)[0]))
        try:
            g, tc = timed(grad, params)
        except Exception as err:  # noqa: BLE001 - the benchmark reports any failure
            msg = f"{type(err).__name__}: {str(err).splitlines()[0]}"
            results["adjoints"][name] = {"error": msg}
            print(f"{name}: FAILED ({msg})", flush=True)
            continue
        runs = [timed(grad, params)[1] for _ in range(args.repeats)]
        wall = float(np.median([t.wall for t in runs]))
        cpu = float(np.median([t.cpu for t in runs]))
        flat = np.concatenate([np.ravel(x) for x in jax.tree.leaves(g)])
        dd = directional(g)
        if ref is None:
            ref = flat
        rel_vs_first = float(np.linalg.norm(flat - ref) / np.linalg.norm(ref))
        errs = rel_errors(dd)
        entry = {"compile_plus_first_wall_s": tc.wall, "wall_s": wall, "cpu_s": cpu,
                 "ratio_wall": wall / fwd_wall, "ratio_cpu": cpu / fwd_cpu,
                 "directional": dd, "rel_err_vs_fd": errs,
                 "rel_diff_vs_first_adjoint": rel_vs_first}
        results["adjoints"][name] = entry
        print(f"{name}: compile+first {tc.wall:.1f} s, gradient {wall:.3f} s wall / {cpu:.3f} s "
              f"cpu, ratio {wall / fwd_wall:.2f} (wall) {cpu / fwd_cpu:.2f} (cpu); rel diff vs "
              f"first {rel_vs_first:.2e}; rel err vs FD per group "
              + ", ".join(f"{f} {e:.1e}" for f, e in errs.items()), flush=True)
    if args.tight_grad:
        # The same gradient at the FD's tolerance: separates the gradient's correctness
        # from the discretization error of the working tolerance.
        grad = eqx.filter_jit(eqx.filter_grad(lambda p: make_loss(None, args.fd_rtol)(p)[0]))
        g = grad(params)
        errs = rel_errors(directional(g))
        results["tight_gradient_rel_err_vs_fd"] = errs
        print("gradient at the FD tolerance: rel err vs FD per group "
              + ", ".join(f"{f} {e:.1e}" for f, e in errs.items()), flush=True)
    results["machine"]["uptime_end"] = machine_info()["uptime"]
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
