"""Where the time of one solver step goes: right-hand side vs diffrax's own bookkeeping.

Unit of work: the paper maneuver's stabilizer phase (paper robot, composite LQR, phase
1 of ``jaxflex._plant.closed_loop``), ONE maneuver (B = 1), Tsit5. Each variant
is one ``diffrax.diffeqsolve`` compiled ahead of time (compile timed apart) and run
``--repeats`` times; reported: run CPU/wall time per accepted step.

Variants (fixed step ``--dt``, so that every variant takes the same number of steps,
except the two adaptive ones, which take the step count of ``jf.simulate``):

- ``rhs-only``: the closed-loop right-hand side alone, 6 calls per step (a Tsit5 step
  evaluates it 6 times: FSAL), in a ``fori_loop``: the floor of any step.
- ``full``: what ``jf.simulate`` asks diffrax for: ``Event`` (divergence check),
  ``SaveAt(ts=201 points, t1=True)``.
- ``no-event``: the same without the ``Event``.
- ``no-event-t1``: and saving only ``t1``.
- ``trivial-full`` / ``trivial-bare``: a linear right-hand side of the same state
  shapes (``zdd = -z``), with and without Event/SaveAt: diffrax's per-step overhead.
- ``adaptive``: ``PIDController(rtol 1e-6, atol 1e-9, jump_ts=[tau])`` as
  ``jf.simulate``; ``adaptive-pi``: the same with ``pcoeff = 0.3, icoeff = 0.3``.

Example::

    python benchmarks/bench_step_overhead.py --json step_overhead.json
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--t-final", type=float, default=15.0,
                    help="length of the (stabilizer-phase) solve, s (15)")
    ap.add_argument("--dt", type=float, default=4.6e-3,
                    help="fixed step of the fixed-step variants, s (4.6e-3: the mean "
                         "adaptive step on the paper maneuver)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per variant (3)")
    ap.add_argument("--variants", default="", help="comma-separated subset (default all)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    args = ap.parse_args(argv)
    os.environ.setdefault("JAXFLEX_COMPILATION_CACHE", "0")  # real compiles

    import bench_throughput
    import diffrax
    import jax
    import jax.numpy as jnp
    import numpy as np
    from bench_throughput import Timer, machine_info

    import jaxflex as jf
    from jaxflex._plant import closed_loop

    robot = jf.Robot.paper()
    maneuver = jf.Maneuver.paper()
    controller = jf.paper_controller(robot, "composite")
    prepared = controller.prepare(robot, maneuver)
    z0, zd0 = maneuver.initial_state(robot)
    p = robot.p
    state0 = (z0, zd0 + 0.01, jnp.zeros(p), jnp.zeros(()))
    t0, t1 = 5.0, 5.0 + args.t_final

    def real(t, state, args_):
        z, zd, xs, _ = state
        zdd, u = closed_loop(controller, 1.0, t, z, zd, xs, robot, maneuver, prepared)
        return zd, zdd, z[:p] - jf.reference(maneuver, t)[0], jnp.sum(u**2)

    def trivial(t, state, args_):
        z, zd, xs, _ = state
        return zd, -z, z[:p], jnp.sum(z**2)

    def diverged(t, y, args_, **kwargs):
        return jnp.max(jnp.abs(y[0])) > 1e6

    ts = jnp.linspace(t0, t1, 201)

    def solve(vf, *, event=True, dense=True, adaptive=False, pi=False):
        if adaptive:
            kw = dict(pcoeff=0.3, icoeff=0.3) if pi else {}
            control = diffrax.PIDController(rtol=1e-6, atol=1e-9,
                                            jump_ts=jnp.atleast_1d(maneuver.tau), **kw)
            dt0 = 1e-4
        else:
            control, dt0 = diffrax.ConstantStepSize(), args.dt

        def run(state):
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(vf), diffrax.Tsit5(), t0, t1, dt0, state,
                saveat=diffrax.SaveAt(ts=ts, t1=True) if dense else diffrax.SaveAt(t1=True),
                stepsize_controller=control, max_steps=100_000,
                event=diffrax.Event(diverged) if event else None, throw=False,
            )
            return sol.ys, sol.stats["num_steps"]

        return run

    n_fixed = int(np.ceil(args.t_final / args.dt))

    def rhs_only(state):
        def body(i, acc):
            t = t0 + i * args.dt
            out = real(t, jax.tree.map(lambda a, b: a + 1e-12 * b, state, acc), None)
            return jax.tree.map(lambda a, b: a + b, acc, out)

        acc = jax.lax.fori_loop(0, 6 * n_fixed, body, jax.tree.map(jnp.zeros_like, state))
        return acc, jnp.asarray(n_fixed)

    variants = {
        "rhs-only": rhs_only,
        "full": solve(real),
        "no-event": solve(real, event=False),
        "no-event-t1": solve(real, event=False, dense=False),
        "trivial-full": solve(trivial),
        "trivial-bare": solve(trivial, event=False, dense=False),
        "adaptive": solve(real, adaptive=True),
        "adaptive-pi": solve(real, adaptive=True, pi=True),
    }
    chosen = [v for v in args.variants.split(",") if v] or list(variants)
    out = {"machine": machine_info(), "args": vars(args), "results": []}
    print(f"{'variant':14s} {'compile CPU s':>13s} {'steps':>6s} {'run CPU s':>9s} "
          f"{'CPU us/step':>11s} {'wall us/step':>12s}", flush=True)
    for name in chosen:
        fn = jax.jit(variants[name])
        with Timer() as tc:
            compiled = fn.lower(state0).compile()
        best = None
        for _ in range(args.repeats):
            with Timer() as tr:
                ys, steps = jax.block_until_ready(compiled(state0))
            if best is None or tr.cpu < best.cpu:
                best = tr
        steps = int(steps)
        rec = dict(variant=name, compile_cpu=tc.cpu, compile_wall=tc.wall, steps=steps,
                   run_cpu=best.cpu, run_wall=best.wall,
                   cpu_us_per_step=1e6 * best.cpu / steps,
                   wall_us_per_step=1e6 * best.wall / steps)
        out["results"].append(rec)
        print(f"{name:14s} {tc.cpu:13.1f} {steps:6d} {best.cpu:9.3f} "
              f"{rec['cpu_us_per_step']:11.1f} {rec['wall_us_per_step']:12.1f}", flush=True)
    return bench_throughput.finish(out, args.json, indent=2)


if __name__ == "__main__":
    sys.exit(main())
