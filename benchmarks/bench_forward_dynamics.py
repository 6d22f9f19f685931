"""Cost of the paper robot's forward dynamics, of its pieces, and of compiling ``simulate``.

Sections (each prints JSON lines):

1. ``jf.forward_dynamics`` (closed form) vs the independent autodiff-of-quadrature
   formulation of ``tests/_reference.py`` (imported by path), per state: one call from
   Python (includes dispatch), inside a ``fori_loop`` (the cost an ODE solver sees),
   and ``vmap``-ed over 1024 states.
2. The closed-loop right-hand side's pieces vs batch size B (in-loop cost per state,
   and the number of XLA kernels of each compiled loop body): the mass matrix and
   bias, the plant (``solve_plant``: M, f0, E and M's factorization, with one solve),
   and the whole right-hand side of the composite design in its inverse phase and
   its LQR phase (the phase traced, as in ``jf.simulate``). Only functions that every
   version of jaxflex has are used, so ``PYTHONPATH=<older checkout>`` measures the
   same pieces of older code for a same-machine comparison.
3. Compile time of ``jf.simulate`` for the paper robot (composite, switched), split
   into trace+lower and XLA compile.

Examples::

    python benchmarks/bench_forward_dynamics.py
    python benchmarks/bench_forward_dynamics.py --sections 2 --sizes 1,16,256,1024
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_throughput  # noqa: E402
from bench_throughput import Timer, machine_info  # noqa: E402


def _load_reference():
    path = HERE.parent / "tests" / "_reference.py"
    spec = importlib.util.spec_from_file_location("jaxflex_reference", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def _states(robot, B, seed=0):
    rng = np.random.default_rng(seed)
    n, p, m = robot.n, robot.p, robot.m
    z = rng.normal(size=(B, n))
    z[:, p:] *= 0.02
    zd = rng.normal(size=(B, n))
    zd[:, p:] *= 0.2
    u = rng.normal(size=(B, m))
    return z, zd, u


def per_call(fn, args, repeats=200, min_time=0.3):
    """Median wall time and mean process CPU time of one call from Python, s.

    The call blocks on its result, so this includes Python dispatch.
    """
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    c0 = time.process_time()
    t_end = time.perf_counter() + min_time
    k = 0
    while k < repeats or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        k += 1
        if k > 20 * repeats:
            break
    return float(np.median(times)), (time.process_time() - c0) / k


def in_loop(step, z, zd, u, iters=200):
    """Per-iteration cost of ``step`` (state -> accelerations) inside a ``fori_loop``, s.

    The state is nudged by the result each iteration so nothing can be hoisted.
    Returns (per-iteration wall, per-iteration CPU, compile wall).
    """
    import jax

    def body(_, carry):
        zz, zzd = carry
        a = step(zz, zzd, u)
        return zz + 1e-12 * a, zzd

    f = jax.jit(lambda z, zd: jax.lax.fori_loop(0, iters, body, (z, zd)))
    with Timer() as tc:
        f = f.lower(z, zd).compile()
    jax.block_until_ready(f(z, zd))
    best = None
    for _ in range(3):
        with Timer() as t:
            jax.block_until_ready(f(z, zd))
        if best is None or t.wall < best.wall:
            best = t
    return best.wall / iters, best.cpu / iters, tc.wall


def section1(args, out):
    import jax
    import jax.numpy as jnp

    import jaxflex as jf
    from jaxflex._mechanics import _forward_dynamics

    ref = _load_reference()
    robot = jf.Robot.paper()
    P = ref.from_robot(robot)
    K = jnp.asarray(ref.stiffness_matrix(P))

    def ref_fd(z, zd, u):
        M, h, E = ref.mass_matrix(P, z), ref.bias_forces(P, z, zd), ref.input_matrix(P, z)
        return jnp.linalg.solve(M, E @ u - h - K @ z)

    def jf_fd(z, zd, u):
        return _forward_dynamics(robot, z, zd, u)

    z, zd, u = _states(robot, 1024)
    z1, zd1, u1 = z[0], zd[0], u[0]
    # agreement
    a_jf = np.asarray(jax.jit(jax.vmap(jf_fd))(z, zd, u))
    a_ref = np.asarray(jax.jit(jax.vmap(ref_fd))(z, zd, u))
    agree = float(np.max(np.abs(a_jf - a_ref)) / np.max(np.abs(a_ref)))
    rec = {"section": 1, "max_rel_diff_jf_vs_reference": agree}
    # single call from Python: public API (checks + dispatch) and the jitted core
    for key, fn, a in (("jf_public_call", jf.forward_dynamics, (robot, z1, zd1, u1)),
                       ("jf_jit_call", jax.jit(jf_fd), (z1, zd1, u1)),
                       ("ref_jit_call", jax.jit(ref_fd), (z1, zd1, u1))):
        w, c = per_call(fn, a)
        rec[f"{key}_us"], rec[f"{key}_cpu_us"] = 1e6 * w, 1e6 * c
    # in a loop (what an ODE solver pays per evaluation)
    w, c, _ = in_loop(jf_fd, z1, zd1, u1)
    rec["jf_in_loop_us"], rec["jf_in_loop_cpu_us"] = 1e6 * w, 1e6 * c
    w, c, _ = in_loop(ref_fd, z1, zd1, u1)
    rec["ref_in_loop_us"], rec["ref_in_loop_cpu_us"] = 1e6 * w, 1e6 * c
    # vmapped over 1024 states, per state
    for name, fn in (("jf", jf_fd), ("ref", ref_fd)):
        vf = jax.jit(jax.vmap(fn))
        w, c = per_call(vf, (z, zd, u), repeats=20)
        rec[f"{name}_vmap1024_per_state_us"] = 1e6 * w / 1024
        rec[f"{name}_vmap1024_per_state_cpu_us"] = 1e6 * c / 1024
        w, c, _ = in_loop(jax.vmap(fn), z, zd, u, iters=20)
        rec[f"{name}_vmap1024_in_loop_per_state_us"] = 1e6 * w / 1024
        rec[f"{name}_vmap1024_in_loop_per_state_cpu_us"] = 1e6 * c / 1024
    rec["speedup_vmap1024_cpu"] = (rec["ref_vmap1024_per_state_cpu_us"]
                                   / rec["jf_vmap1024_per_state_cpu_us"])
    rec["speedup_single_in_loop_cpu"] = rec["ref_in_loop_cpu_us"] / rec["jf_in_loop_cpu_us"]
    out.append(rec)
    print(json.dumps(rec), flush=True)


def section2(args, out):
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxflex as jf
    from jaxflex._mechanics import _mass_and_bias
    from jaxflex._plant import closed_loop, solve_plant

    robot = jf.Robot.paper()
    maneuver = jf.Maneuver.paper()
    ctrl = jf.paper_controller(robot, "composite")
    prepared = eqx.filter_jit(lambda c, r, m: c.prepare(r, m))(ctrl, robot, maneuver)
    p, m = robot.p, robot.m

    def mass_and_bias(z, zd, phase):  # every entry of M and h is used
        M, h = _mass_and_bias(robot, z, zd)
        return jnp.sum(M, axis=0) + h

    def plant_solve(z, zd, phase):
        plant = solve_plant(robot, z, zd)
        return plant.acceleration(jnp.ones(m))

    def rhs(z, zd, phase):
        return closed_loop(ctrl, phase, 1.0, z, zd, jnp.zeros(p), robot, maneuver, prepared)[0]

    pieces = {  # each: f(z, zd, phase) -> array; phase is traced
        "mass_and_bias": (mass_and_bias, 0.0),
        "plant_and_one_solve": (plant_solve, 0.0),
        "rhs_inverse_phase": (rhs, 0.0),
        "rhs_lqr_phase": (rhs, 1.0),
    }
    for B in args.sizes:
        z, zd, _ = _states(robot, B)
        rec = {"section": 2, "batch": B}
        iters = max(20, 4000 // B)
        for name, (fn, phase) in pieces.items():
            def one(x, xd, ph, fn=fn):
                return x + 1e-12 * jnp.sum(fn(x, xd, ph))

            f = jax.vmap(one, in_axes=(0, 0, None)) if B > 1 else one
            x0, xd0 = (z, zd) if B > 1 else (z[0], zd[0])

            def loop(x, xd, ph, f=f):
                return jax.lax.fori_loop(0, iters, lambda _, c: f(c, xd, ph), x)

            g = jax.jit(loop).lower(x0, xd0, jnp.asarray(phase)).compile()
            hlo = g.as_text()
            args_ = (x0, xd0, jnp.asarray(phase))
            jax.block_until_ready(g(*args_))
            best = min((_timed(g, *args_) for _ in range(5)), key=lambda t: t[0])
            rec[f"{name}_us"] = 1e6 * best[0] / iters / B
            rec[f"{name}_cpu_us"] = 1e6 * best[1] / iters / B
            rec[f"{name}_kernels"] = {"fusions": hlo.count(" fusion("), "dots": hlo.count(" dot("),
                                      "custom_calls": hlo.count("custom-call(")}
        out.append(rec)
        print(json.dumps(rec), flush=True)


def _timed(g, *x):
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(g(*x))
    return time.perf_counter() - t0, time.process_time() - c0


def section3(args, out):
    import diffrax

    import jaxflex as jf
    from jaxflex._simulate import _simulate_top  # what a top-level simulate() compiles

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    for stab in args.stabilizers:
        ctrl = jf.paper_controller(robot, stab)
        import jax.numpy as jnp

        ts = jnp.linspace(0.0, 20.0, 201)
        sim_args = (robot, maneuver, ctrl, 20.0, ts, diffrax.Tsit5(), 1e-6, 1e-9, None,
                    100_000, diffrax.RecursiveCheckpointAdjoint(), None)
        with Timer() as tl:
            lowered = _simulate_top.lower(*sim_args)
        with Timer() as tc:
            lowered.compile()
        rec = {"section": 3, "stabilizer": stab, "lower_wall": tl.wall, "lower_cpu": tl.cpu,
               "compile_wall": tc.wall, "compile_cpu": tc.cpu,
               "total_wall": tl.wall + tc.wall, "total_cpu": tl.cpu + tc.cpu}
        out.append(rec)
        print(json.dumps(rec), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sections", default="1,2,3", help="which sections to run (1,2,3)")
    ap.add_argument("--sizes", default="1,16,256,1024",
                    help="batch sizes of section 2 (default 1,16,256,1024)")
    ap.add_argument("--stabilizers", default="composite",
                    help="stabilizers whose simulate compile time section 3 measures")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    bench_throughput.add_cache_option(ap)
    args = ap.parse_args(argv)
    bench_throughput.apply_cache_option(args)
    args.sizes = [int(s) for s in args.sizes.split(",") if s]
    args.stabilizers = [s for s in args.stabilizers.split(",") if s]
    import jaxflex

    jaxflex.configure()  # the settings the jaxflex command runs with

    info = machine_info()
    print(json.dumps(info), flush=True)
    out = []
    for s in args.sections.split(","):
        {"1": section1, "2": section2, "3": section3}[s.strip()](args, out)
    if args.json:
        Path(args.json).write_text(json.dumps({"machine": info, "command": " ".join(sys.argv),
                                               "results": out,
                                               "machine_end": machine_info()["uptime"]},
                                              indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
