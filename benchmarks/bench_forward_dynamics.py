"""Cost of the paper robot's forward dynamics, of its pieces, and of compiling ``simulate``.

Sections (each prints JSON lines):

1. ``jf.forward_dynamics`` (closed form) vs the independent autodiff-of-quadrature
   formulation of ``tests/_reference.py`` (imported by path), per state: one call from
   Python (includes dispatch), inside a ``fori_loop`` (the cost an ODE solver sees),
   and ``vmap``-ed over 1024 states.
2. The closed-loop right-hand side's pieces vs batch size B (in-loop cost per state):
   mass matrix and bias, LAPACK Cholesky solve (``cho_factor``/``cho_solve``), LU
   solve of the p x p decoupling matrix, the whole closed-loop right-hand side; and
   PROTOTYPES of replacements for the lead's files (not used by jaxflex): an unrolled
   pure-``jnp`` Cholesky solve, an unrolled Gauss elimination for D, and the
   closed-loop right-hand side built from them.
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


# ------------------------------------------------------------------ prototypes
def chol_solve_unrolled(M, b):
    """Cholesky solve of SPD ``M x = b`` unrolled over columns (pure jnp, batch-friendly).

    Every operation is elementwise or a tiny dot over the static size n, so under
    ``vmap`` the batch is the vectorized (SIMD) dimension instead of a loop of
    LAPACK calls.
    """
    import jax.numpy as jnp

    n = M.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s = s - L[j][k] * L[j][k]
        d = jnp.sqrt(s)
        L[j][j] = d
        inv = 1.0 / d
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s * inv
    # forward substitution L y = b, back substitution L^T x = y (b: (n,) or (n, k))
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = s - L[i][k] * y[k]
        y[i] = s / L[i][i]
    x = [None] * n
    for i in reversed(range(n)):
        s = y[i]
        for k in range(i + 1, n):
            s = s - L[k][i] * x[k]
        x[i] = s / L[i][i]
    return jnp.stack(x)


def gauss_solve_unrolled(A, b):
    """``A x = b`` by unrolled Gauss elimination with partial pivoting (small A, pure jnp)."""
    import jax.numpy as jnp

    n = A.shape[-1]
    Ab = jnp.concatenate([A, b.reshape(n, -1)], axis=1)
    for j in range(n):
        piv = j + jnp.argmax(jnp.abs(Ab[j:, j]))
        rows = jnp.arange(n)
        swap = jnp.where(rows == j, piv, jnp.where(rows == piv, j, rows))
        Ab = Ab[swap]
        pivot_row = Ab[j] / Ab[j, j]
        factors = jnp.where(rows == j, 0.0, Ab[:, j])
        Ab = Ab - factors[:, None] * pivot_row[None, :]
        Ab = jnp.where((rows == j)[:, None], pivot_row[None, :], Ab)
    x = Ab[:, n:]
    return x.reshape(b.shape)


def closed_loop_rhs(robot, maneuver, controller, prepared, *, spd_solve=None,
                    small_solve=None):
    """The lead's closed-loop right-hand side, with optional replacements of the solves.

    With ``spd_solve=None, small_solve=None`` it calls ``jaxflex._controllers.closed_loop``
    unchanged; otherwise it re-assembles the same computation (``solve_plant`` +
    inverse control + the composite LQR switch) with the given solvers.
    """
    import jax.numpy as jnp

    from jaxflex._controllers import Plant, closed_loop
    from jaxflex._maneuver import reference
    from jaxflex._mechanics import (
        _damping_diag,
        _input_matrix,
        _mass_and_bias,
        _stiffness_diag,
    )

    if spd_solve is None and small_solve is None:
        def rhs(phase, t, z, zd, xs):
            return closed_loop(controller, phase, t, z, zd, xs, robot, maneuver, prepared)
        return rhs

    def rhs(phase, t, z, zd, xs):
        p = robot.p
        M, h = _mass_and_bias(robot, z, zd)
        elastic = _stiffness_diag(robot) * z[p:] + _damping_diag(robot) * zd[p:]
        f0 = -h - jnp.concatenate([jnp.zeros(p), elastic])
        E = _input_matrix(robot, z)
        S = spd_solve(M, jnp.concatenate([f0[:, None], E], axis=1))
        plant = Plant(S0=S[:, 0], SE=S[:, 1:], E=E)
        # inverse control (u_f = 0 for the composite design), as jaxflex.inverse_control
        a = plant.S0[:p]
        D = plant.SE[:p, :p]
        y_r, yd_r, ydd_r = reference(maneuver, t)
        e, ed = z[:p] - y_r, zd[:p] - yd_r
        lam = controller.lambda_e
        v = ydd_r - 3.0 * lam * ed - 3.0 * lam**2 * e - lam**3 * xs
        u_r = small_solve(D, v - a)
        u_inv = jnp.concatenate([u_r, jnp.zeros(robot.n_actuators)])
        x_err = jnp.concatenate([z - maneuver.target_state(robot), zd])
        u_lqr = -prepared["F"] @ x_err
        u = jnp.where(phase > 0.5, u_lqr, u_inv)
        return plant.acceleration(u), u

    return rhs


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
    from jaxflex._mechanics import _mass_and_bias, _spd_solve

    robot = jf.Robot.paper()
    maneuver = jf.Maneuver.paper()
    ctrl = jf.paper_controller(robot, "composite")
    prepared = eqx.filter_jit(lambda c, r, m: c.prepare(r, m))(ctrl, robot, maneuver)
    rhs_lead = closed_loop_rhs(robot, maneuver, ctrl, prepared)
    rhs_proto = closed_loop_rhs(robot, maneuver, ctrl, prepared,
                                spd_solve=chol_solve_unrolled, small_solve=gauss_solve_unrolled)
    rhs_chol_only = closed_loop_rhs(robot, maneuver, ctrl, prepared,
                                    spd_solve=chol_solve_unrolled,
                                    small_solve=jnp.linalg.solve)
    n, p, m = robot.n, robot.p, robot.m
    rng = np.random.default_rng(1)

    def spd(B):
        z, zd, _ = _states(robot, B)
        Ms = np.stack([np.asarray(jf.mass_matrix(robot, zi)) for zi in z[: min(B, 8)]])
        return np.resize(Ms, (B, n, n))

    pieces = {
        # each: f(z, zd, u) -> array shaped like z (so in_loop can nudge z)
        "mass_and_bias": lambda z, zd, u: _mass_and_bias(robot, z, zd)[1],
        "closed_loop_rhs_lead": lambda z, zd, u: rhs_lead(1.0 * (u[0] > 9), 1.0, z, zd,
                                                          u[:p])[0],
        "closed_loop_rhs_proto": lambda z, zd, u: rhs_proto(1.0 * (u[0] > 9), 1.0, z, zd,
                                                            u[:p])[0],
        "closed_loop_rhs_proto_chol_only": lambda z, zd, u: rhs_chol_only(
            1.0 * (u[0] > 9), 1.0, z, zd, u[:p])[0],
    }
    for B in args.sizes:
        z, zd, u = _states(robot, B)
        Ms = spd(B)
        rhsb = rng.normal(size=(B, n, 1 + m))
        Ds = rng.normal(size=(B, p, p)) + 3 * np.eye(p)
        vs = rng.normal(size=(B, p))
        rec = {"section": 2, "batch": B}

        def loop(fn, *xs, iters=max(10, 2000 // B)):
            # in-loop per-state cost of fn(x, *rest) on the batch (vmapped when B > 1);
            # the first argument is nudged by the result so nothing is hoisted
            def one(x, *rest):
                return x + 1e-12 * jnp.sum(fn(x, *rest))

            f = jax.vmap(one) if B > 1 else one
            xs = [x if B > 1 else x[0] for x in xs]

            def body(_, carry):
                return f(carry, *xs[1:])

            g = jax.jit(lambda x0: jax.lax.fori_loop(0, iters, body, x0)).lower(xs[0]).compile()
            jax.block_until_ready(g(xs[0]))
            best = min((_timed(g, xs[0]) for _ in range(3)), key=lambda t: t[0])
            return 1e6 * best[0] / iters / B, 1e6 * best[1] / iters / B

        timings = {
            "cho_solve_lapack": (_spd_solve, Ms, rhsb),
            "cho_solve_unrolled": (chol_solve_unrolled, Ms, rhsb),
            "lu_solve_lapack": (jnp.linalg.solve, Ds, vs),
            "gauss_unrolled": (gauss_solve_unrolled, Ds, vs),
        }
        timings.update({name: (fn, z, zd, u) for name, fn in pieces.items()})
        for name, (fn, *xs) in timings.items():
            w, c = loop(fn, *xs)
            rec[f"{name}_us"], rec[f"{name}_cpu_us"] = w, c
        out.append(rec)
        print(json.dumps(rec), flush=True)
    # agreement of the prototype right-hand side with the lead's
    z, zd, u = _states(robot, 64)
    a = jax.jit(jax.vmap(pieces["closed_loop_rhs_lead"]))(z, zd, u)
    b = jax.jit(jax.vmap(pieces["closed_loop_rhs_proto"]))(z, zd, u)
    rec = {"section": 2, "proto_vs_lead_max_rel_diff":
           float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a)))}
    out.append(rec)
    print(json.dumps(rec), flush=True)


def _timed(g, x):
    import jax

    t0, c0 = time.perf_counter(), time.process_time()
    jax.block_until_ready(g(x))
    return time.perf_counter() - t0, time.process_time() - c0


def section3(args, out):
    import diffrax

    import jaxflex as jf
    from jaxflex._simulate import _simulate_jit

    robot, maneuver = jf.Robot.paper(), jf.Maneuver.paper()
    for stab in args.stabilizers:
        ctrl = jf.paper_controller(robot, stab)
        import jax.numpy as jnp

        ts = jnp.linspace(0.0, 20.0, 201)
        sim_args = (robot, maneuver, ctrl, 20.0, ts, diffrax.Tsit5(), 1e-6, 1e-9, None,
                    100_000, diffrax.RecursiveCheckpointAdjoint(), None)
        with Timer() as tl:
            lowered = _simulate_jit.lower(*sim_args)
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
    import jaxflex  # noqa: F401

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
