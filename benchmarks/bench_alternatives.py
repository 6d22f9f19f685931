"""Alternatives to the batch path that jaxflex chose, measured side by side (issue 5).

jaxflex batches maneuvers with ``jax.vmap`` of the single-sample ``simulate`` (each
sample keeps its own adaptive step), under diffrax's default
``RecursiveCheckpointAdjoint``, with XLA:CPU's default code generation (plus the
plain scheduler that ``jaxflex.configure()`` selects). This script measures the
alternatives against that choice, in one process per section:

1. **diffrax's own loop cost** with an empty right-hand side (fixed-step Tsit5, 1000
   steps, the closed loop's state shapes), per sample-step: the three adjoints
   (``RecursiveCheckpointAdjoint``, ``ForwardMode``, ``DirectAdjoint``) under ``vmap``,
   and the batch integrated as ONE ODE (a single state of shape (B, ...)).
2. **The batch as one ODE, with the real closed loop**: the paper maneuver (composite,
   switched at 5 s, Tsit5 rtol 1e-6 atol 1e-9) for B identical samples, integrated as
   one system with a shared step and an error norm that is the largest per-sample RMS
   norm (so every sample meets the tolerance), against ``jf.simulate_batch`` of the
   same batch. Reports steps, run time and the largest difference of the saved states.
3. **XLA:CPU code-generation flags**: the closed-loop right-hand side inside a
   ``fori_loop`` (µs per state, B = 1 and B = 256, both phases of the composite design),
   one subprocess per ``XLA_FLAGS`` setting, repeated ``--repeat`` times interleaved.

Examples::

    python benchmarks/bench_alternatives.py --sections 1,2,3 --json alt.json
    python benchmarks/bench_alternatives.py --sections 2 --batch 64
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_throughput import machine_info  # noqa: E402

FLAG_SETTINGS = (
    "",
    "--xla_cpu_experimental_ynn_fusion_type=",
    "--xla_cpu_opt_preset=FAST_RUNTIME",
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_prefer_vector_width=128",
    "--xla_cpu_prefer_vector_width=512",
)


def _cpu_ticks():
    """``(steal, total)`` jiffies of all CPUs (``/proc/stat``), or None off Linux."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return fields[7], sum(fields[:8])


def _best(f, *args, repeat=3):
    import jax

    jax.block_until_ready(f(*args))
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def section1(args, out):
    import diffrax
    import jax
    import jax.numpy as jnp

    n, p, nstep, dt = 9, 5, 1000, 4.6e-3

    def field(t, s, _):
        z, zd, xs, _ = s
        return zd, -z, z[..., :p], jnp.sum(z**2, axis=-1)

    adjoints = {"recursive_checkpoint": diffrax.RecursiveCheckpointAdjoint(),
                "forward_mode": diffrax.ForwardMode(), "direct": diffrax.DirectAdjoint()}

    def solve(z, zd, adjoint):
        s0 = (z, zd, jnp.zeros(z.shape[:-1] + (p,)), jnp.zeros(z.shape[:-1]))
        sol = diffrax.diffeqsolve(diffrax.ODETerm(field), diffrax.Tsit5(), 0.0, nstep * dt, dt,
                                  s0, saveat=diffrax.SaveAt(t1=True), max_steps=nstep + 10,
                                  throw=False, adjoint=adjoint)
        return sol.ys[0]

    cases = [(name, "vmap") for name in adjoints] + [("recursive_checkpoint", "one_system")]
    for B in args.sizes:
        z = jnp.ones((B, n))
        for name, mode in cases:
            adj = adjoints[name]
            fn = (lambda a, b, adj=adj: solve(a, b, adj)) if mode == "one_system" else \
                jax.vmap(lambda a, b, adj=adj: solve(a, b, adj))
            t0 = time.perf_counter()
            c = jax.jit(fn).lower(z, z).compile()
            tc = time.perf_counter() - t0
            run = _best(c, z, z)
            rec = {"section": 1, "batch": B, "adjoint": name, "mode": mode, "compile_s": tc,
                   "run_s": run, "us_per_sample_step": 1e6 * run / nstep / B}
            out.append(rec)
            print(json.dumps(rec), flush=True)


def _one_system(robot, maneuver, controller, B, ts, t_s, t_final, rtol, atol):
    """The batch as ONE ODE: shared steps, error norm = the largest per-sample RMS norm."""
    import diffrax
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxflex._maneuver import reference
    from jaxflex._plant import closed_loop

    p = robot.p

    def run(z0, zd0, gains):
        def field(t, s, phase):
            z, zd, xs, J = s

            def one(zi, zdi, xsi, g):
                return closed_loop(controller, phase, t, zi, zdi, xsi, robot, maneuver, g)[0]

            zdd = jax.vmap(one)(z, zd, xs, gains)
            return zd, zdd, z[:, :p] - reference(maneuver, t)[0], jnp.zeros_like(J)

        def norm(y):
            leaves = jax.tree.leaves(y)
            sq = sum(jnp.sum(x.reshape(B, -1) ** 2, axis=1) for x in leaves)
            size = sum(int(np.prod(x.shape[1:])) for x in leaves)
            return jnp.sqrt(jnp.max(sq) / size)

        control = diffrax.PIDController(rtol=rtol, atol=atol, norm=norm,
                                        jump_ts=jnp.atleast_1d(maneuver.tau))
        state = (z0, zd0, jnp.zeros((B, p)), jnp.zeros(B))
        saved, steps = [], 0
        for t0, t1, phase in ((0.0, t_s, 0.0), (t_s, t_final, 1.0)):
            sol = diffrax.diffeqsolve(
                diffrax.ODETerm(field), diffrax.Tsit5(), t0, t1, 1e-4, state,
                args=jnp.asarray(phase), saveat=diffrax.SaveAt(ts=jnp.clip(ts, t0, t1), t1=True),
                stepsize_controller=control, max_steps=100_000, throw=False)
            state = jax.tree.map(lambda x: x[-1], sol.ys)
            saved.append(sol.ys[0][:-1])
            steps = steps + sol.stats["num_steps"]
        pick = (ts > t_s).astype(jnp.int32)
        z = jnp.where(pick[:, None, None] == 1, saved[1], saved[0])  # (T, B, n)
        return jnp.swapaxes(z, 0, 1), steps

    return jax.jit(run)


def section2(args, out):
    import jax
    import jax.numpy as jnp

    import jaxflex as jf

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    controller = jf.paper_controller(robot, "composite")
    B, t_final, t_s = args.batch, 20.0, 5.0
    ts = jnp.linspace(0.0, t_final, 201)
    gains = jax.jit(lambda: controller.prepare(robot, maneuver))()
    z0, zd0 = maneuver.initial_state(robot)
    Z0, ZD0 = jnp.tile(z0, (B, 1)), jnp.tile(zd0, (B, 1))
    G = jax.tree.map(lambda x: jnp.tile(x, (B,) + (1,) * x.ndim), gains)
    fn = _one_system(robot, maneuver, controller, B, ts, t_s, t_final, 1e-6, 1e-9)
    t0 = time.perf_counter()
    c = fn.lower(Z0, ZD0, G).compile()
    compile_one = time.perf_counter() - t0
    run_one = _best(c, Z0, ZD0, G, repeat=2)
    z_one, steps_one = c(Z0, ZD0, G)

    maneuvers = jax.tree.map(lambda x: jnp.tile(jnp.asarray(x), (B,) + (1,) * jnp.ndim(x)),
                             maneuver)

    def batch():
        return jf.simulate_batch(robot, maneuvers, controller, t_final=t_final, n_save=201,
                                 rtol=1e-6, atol=1e-9)

    t0 = time.perf_counter()
    jax.block_until_ready(batch().z)
    first_vmap = time.perf_counter() - t0
    run_vmap = _best(lambda: batch().z, repeat=2)
    traj = batch()
    rec = {"section": 2, "batch": B,
           "one_system": {"compile_s": compile_one, "run_s": run_one, "steps": int(steps_one)},
           "vmap_simulate_batch": {"first_call_s": first_vmap, "run_s": run_vmap,
                                   "steps": int(traj.num_steps[0])},
           "max_abs_state_difference": float(jnp.max(jnp.abs(z_one - traj.z)))}
    out.append(rec)
    print(json.dumps(rec), flush=True)


_RHS_PROBE = r"""
import json, time, jax, jax.numpy as jnp
import jaxflex as jf
from jaxflex._plant import closed_loop
robot, man = jf.Robot.paper(), jf.Maneuver.paper()
ctrl = jf.paper_controller(robot, "composite")
z0, zd0 = man.initial_state(robot)
p = robot.p
gains = jax.jit(lambda: ctrl.prepare(robot, man))()
rec = {}
for B in (1, 256):
    nit = 3000 if B == 1 else 100
    def loop(z, zd, ph):
        def body(i, c):
            z, zd = c
            zdd, u = closed_loop(ctrl, ph, 1.0 + 1e-6 * i, z, zd, jnp.zeros(p), robot, man, gains)
            return z + 1e-9 * zd + 1e-12 * zdd, zd + 1e-9 * zdd + 1e-12 * jnp.sum(u)
        return jax.lax.fori_loop(0, nit, body, (z, zd))
    f = jax.jit(jax.vmap(loop, in_axes=(0, 0, None)) if B > 1 else loop)
    x = (z0 + 0.01, zd0) if B == 1 else (
        jnp.tile(z0 + 0.01, (B, 1)) + 1e-3 * jnp.arange(B)[:, None], jnp.tile(zd0, (B, 1)))
    t0 = time.perf_counter(); c = f.lower(*x, jnp.asarray(0.0)).compile()
    rec[f"compile_s_B{B}"] = time.perf_counter() - t0
    for ph in (0.0, 1.0):
        jax.block_until_ready(c(*x, jnp.asarray(ph)))
        best = float("inf")
        for _ in range(7):
            t0 = time.perf_counter(); jax.block_until_ready(c(*x, jnp.asarray(ph)))
            best = min(best, time.perf_counter() - t0)
        rec[f"us_per_state_B{B}_{'lqr' if ph else 'inverse'}"] = 1e6 * best / nit / B
print(json.dumps(rec))
"""


def section3(args, out):
    for rep in range(args.repeat):
        for flags in FLAG_SETTINGS:
            env = dict(os.environ, XLA_FLAGS=flags, JAXFLEX_COMPILATION_CACHE="0")
            res = subprocess.run([sys.executable, "-c", _RHS_PROBE], env=env,
                                 capture_output=True, text=True, timeout=900)
            if res.returncode != 0:
                rec = {"section": 3, "repeat": rep, "flags": flags,
                       "error": res.stderr.strip().splitlines()[-1:]}
            else:
                rec = {"section": 3, "repeat": rep, "flags": flags,
                       **json.loads(res.stdout.strip().splitlines()[-1])}
            out.append(rec)
            print(json.dumps(rec), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sections", default="1,2,3", help="which sections to run (1,2,3)")
    ap.add_argument("--sizes", default="16,256", help="batch sizes of section 1")
    ap.add_argument("--batch", type=int, default=64, help="batch size of section 2")
    ap.add_argument("--repeat", type=int, default=2, help="rounds of section 3")
    ap.add_argument("--json", help="write the results to this JSON file")
    args = ap.parse_args()
    args.sizes = [int(s) for s in args.sizes.split(",")]
    os.environ.setdefault("JAXFLEX_COMPILATION_CACHE", "0")
    import jaxflex  # before JAX starts: float64, then jaxflex's XLA flags

    jaxflex.configure()

    out = [machine_info()]
    print(json.dumps(out[0]), flush=True)
    ticks0 = _cpu_ticks()
    sections = {"1": section1, "2": section2, "3": section3}
    for s in args.sections.split(","):
        sections[s.strip()](args, out)
    out[0]["uptime_end"] = os.popen("uptime").read().strip()
    ticks1 = _cpu_ticks()
    if ticks0 and ticks1 and ticks1[1] > ticks0[1]:
        # CPU time the hypervisor took from this machine during the run (all processes)
        out[0]["steal_fraction"] = (ticks1[0] - ticks0[0]) / (ticks1[1] - ticks0[1])
        print(json.dumps({"steal_fraction": out[0]["steal_fraction"]}), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
