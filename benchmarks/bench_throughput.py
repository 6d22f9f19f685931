"""Throughput of the paper maneuver: jaxflex (batched, several solvers) vs the SciPy baseline.

Unit of work: the paper maneuver (``jf.Maneuver.paper()``, 20 s, inverse control then
the composite LQR switched in at 5 s), 201 save points.

For each solver setting and batch size B the script compiles ONE program (ahead of
time, ``jit(...).lower(...).compile()``, timed separately), runs it, and reports
maneuvers/s after compilation, the solver steps, and the cost of one vmapped solver
step (wall time / the batch's largest step count: under ``vmap`` the adaptive
``while_loop`` runs until its slowest sample is done). The SciPy baseline
(``benchmarks/scipy_baseline.py``, RK45 rtol 1e-6 atol 1e-9) runs in the same process,
and the JAX result is compared with it (max tip-deflection difference).

Every time is given as wall clock AND process CPU time: the machine may be shared,
and the CPU time is the less load-sensitive of the two (XLA's CPU runtime may use
more than one thread, so CPU time can exceed wall time on an idle machine).

Examples::

    python benchmarks/bench_throughput.py --sizes 1,16,256 --solvers tsit5,dopri5,fixed
    python benchmarks/bench_throughput.py --sizes 256 --modes vmap,map --scatter
    python benchmarks/bench_throughput.py --sizes 4096 --solvers tsit5 --json out.json
    python benchmarks/bench_throughput.py --sizes 1,16,256 --solvers tsit5,default --peer
    python benchmarks/bench_throughput.py --sizes 16,256 --solvers default \
        --modes vmap,spread --cpu-devices all --peer --no-scipy
    python benchmarks/bench_throughput.py --sizes 1 --solvers tsit5,default \
        --count composite,decoupled,velocity --no-scipy

``--peer`` times the Numba peer (benchmarks/numba_peer.py: the same maneuver, SciPy's
RK45 step control, by hand) at each batch size just before jaxflex's run, in the same
process; ``--count`` counts the right-hand-side evaluations and Jacobians per phase of
one maneuver at run time.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def machine_info() -> dict:
    """nproc, CPU model, load average (uptime), python/jax versions, device list."""
    import jax

    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        up = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    except OSError:
        up = str(os.getloadavg())
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "nproc": os.cpu_count(),
        "cpu": model,
        "uptime": up,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "devices": [str(d) for d in jax.devices()],
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }


def add_cache_option(ap: argparse.ArgumentParser) -> None:
    """``--cache``: by default the persistent compilation cache is off, so that the
    reported compile times are real compiles (call :func:`apply_cache_option`)."""
    ap.add_argument("--cache", action="store_true",
                    help="allow jaxflex's persistent compilation cache (default: off, so "
                         "that compile times are real compiles, not cache loads)")


def apply_cache_option(args) -> None:
    """Switch jaxflex's compilation cache off unless ``--cache``; before jaxflex is imported."""
    if not args.cache:
        os.environ["JAXFLEX_COMPILATION_CACHE"] = "0"


def finish(out: dict, path: str | None, indent: int = 2) -> int:
    """Stamp the end-of-run load on ``out``, write it to ``path`` (if given) as JSON."""
    out["machine_end"] = machine_info()["uptime"]
    if path:
        Path(path).write_text(json.dumps(out, indent=indent))
    return 0


class Timer:
    """Wall clock and process CPU time of a block."""

    def __enter__(self):
        self.w0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.w0
        self.cpu = time.process_time() - self.c0


SOLVERS = {
    # name: (solver factory, simulate kwargs)
    "default": (lambda d: "per_phase", dict(rtol=1e-6, atol=1e-9)),  # jaxflex's choice per phase
    "default7": (lambda d: "per_phase", dict(rtol=1e-7, atol=1e-9)),  # ... at simulate's tolerances
    "tsit5": (lambda d: d.Tsit5(), dict(rtol=1e-6, atol=1e-9)),
    # Tsit5, then StiffSwitch after the switch whatever the stabilizer (per_phase keeps
    # Tsit5 for the decoupled and velocity designs), and variants of its settings.
    "stiff": (lambda d: _stiff(d), dict(rtol=1e-6, atol=1e-9)),
    "stiff7": (lambda d: _stiff(d), dict(rtol=1e-7, atol=1e-9)),
    "stiff-s9": (lambda d: _stiff(d, safety=0.9), dict(rtol=1e-6, atol=1e-9)),
    "stiff-s6": (lambda d: _stiff(d, safety=0.6), dict(rtol=1e-6, atol=1e-9)),
    "stiff-c3": (lambda d: _stiff(d, chord_iterations=3), dict(rtol=1e-6, atol=1e-9)),
    "stiff-k05": (lambda d: _stiff(d, contraction=0.5), dict(rtol=1e-6, atol=1e-9)),
    "tsit5-7": (lambda d: d.Tsit5(), dict(rtol=1e-7, atol=1e-9)),
    "dopri5": (lambda d: d.Dopri5(), dict(rtol=1e-6, atol=1e-9)),
    "fixed": (lambda d: d.Tsit5(), dict(dt=1e-3)),  # fixed-step Tsit5, dt = 1 ms
    "fixed4": (lambda d: d.Tsit5(), dict(dt=4e-3)),  # fixed-step Tsit5, dt = 4 ms
    "tight": (lambda d: d.Tsit5(), dict(rtol=1e-10, atol=1e-12)),
    # PROTOTYPES of a change to the lead's _simulate.py: a PI step-size controller
    # (diffrax.PIDController(pcoeff, icoeff)) instead of the default I controller.
    "tsit5-pi33": (lambda d: d.Tsit5(), dict(rtol=1e-6, atol=1e-9, _pid=(0.3, 0.3))),
    "tsit5-pi43": (lambda d: d.Tsit5(), dict(rtol=1e-6, atol=1e-9, _pid=(0.4, 0.3))),
}


def _stiff(diffrax, **settings):
    import jaxflex as jf

    return diffrax.Tsit5(), jf.StiffSwitch(**settings)


class _patched_pid:
    """Within the block, ``diffrax.PIDController`` gets default ``pcoeff``/``icoeff``
    (the lead's ``_simulate`` builds its controller from ``diffrax.PIDController``)."""

    def __init__(self, pid):
        self.pid = pid

    def __enter__(self):
        import diffrax

        self.original = diffrax.PIDController
        if self.pid is not None:
            p, i = self.pid
            original = self.original

            def patched(*args, **kwargs):
                kwargs.setdefault("pcoeff", p)
                kwargs.setdefault("icoeff", i)
                return original(*args, **kwargs)

            diffrax.PIDController = patched

    def __exit__(self, *exc):
        import diffrax

        diffrax.PIDController = self.original


def paper_problem(stabilizer="composite"):
    import jaxflex as jf

    robot = jf.Robot.paper()
    return robot, jf.Maneuver.paper(), jf.paper_controller(robot, stabilizer)


def build_batched(robot, maneuver, controller, solver_name, batch, *, mode="vmap",
                  t_final=20.0, n_save=201):
    """Compile B copies of the maneuver; returns (run, info) with run() -> traj (host)."""
    import diffrax
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import jaxflex as jf

    make, kw = SOLVERS[solver_name]
    kw = dict(kw, solver=make(diffrax), n_save=n_save, max_steps=100_000)
    pid = kw.pop("_pid", None)
    if mode == "spread":
        return _build_spread(robot, maneuver, controller, kw, batch, t_final, pid)
    params, static = eqx.partition((robot, controller), eqx.is_array)

    def one(man, params):
        r, c = eqx.combine(params, static)
        return jf.simulate(r, man, c, t_final, throw=False, **kw)

    # The library's options for its forward programs (jaxflex/_xla.py), as a top-level
    # simulate() or monte_carlo gets them.
    from jaxflex._xla import FORWARD_COMPILER_OPTIONS

    jit = functools.partial(jax.jit, compiler_options=FORWARD_COMPILER_OPTIONS)
    if batch == 1:
        fn = jit(lambda man, params: jax.tree.map(lambda x: x[None], one(man, params)))
        man_in = maneuver
    else:
        man_in = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), maneuver)
        if mode == "vmap":
            fn = jit(jax.vmap(one, in_axes=(0, None)))
        elif mode == "map":  # sequential over the batch: no masking, no slowest-sample wait
            fn = jit(lambda man, params: jax.lax.map(lambda m: one(m, params), man))
        elif mode.startswith("map"):  # "map16": lax.map over vmapped groups of 16
            k = int(mode[3:])
            fn = jit(lambda man, params: jax.lax.map(lambda m: one(m, params), man,
                                                     batch_size=k))
        else:
            raise ValueError(mode)
    with Timer() as t_lower, _patched_pid(pid):  # the trace happens here
        lowered = fn.lower(man_in, params)
    with Timer() as t_comp:
        compiled = lowered.compile()
    info = dict(lower_wall=t_lower.wall, lower_cpu=t_lower.cpu, compile_wall=t_comp.wall,
                compile_cpu=t_comp.cpu)

    def run():
        return jax.block_until_ready(compiled(man_in, params))

    return run, info


def _build_spread(robot, maneuver, controller, kw, batch, t_final, pid):
    """``jf.simulate_batch`` of B copies, spread over every device JAX sees (one per
    core after ``jaxflex.configure()``); its first call compiles and runs, so the
    compile time is the first call's wall time minus that of the timed run
    (``first_call_wall``, subtracted in :func:`bench`)."""
    import jax
    import jax.numpy as jnp

    import jaxflex as jf

    mans = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), maneuver)

    def run():
        return jax.block_until_ready(
            jf.simulate_batch(robot, mans, controller, t_final, **kw))

    with Timer() as first, _patched_pid(pid):
        run()
    return run, dict(first_call_wall=first.wall, first_call_cpu=first.cpu,
                     devices=len(jax.devices()))


def time_run(run, repeats):
    best = None
    for _ in range(repeats):
        with Timer() as t:
            out = run()
        if best is None or t.wall < best[0].wall:
            best = (t, out)
    return best


def scipy_reference(t_final=20.0, n_save=201, rtol=1e-6, atol=1e-9, repeats=1):
    import scipy_baseline as sb

    ts = np.linspace(0.0, t_final, n_save)
    best = None
    for _ in range(repeats):
        res = sb.run_paper("composite", t_final=t_final, rtol=rtol, atol=atol, t_eval=ts)
        if best is None or res["wall_time"] < best["wall_time"]:
            best = res
    return best


def load_peer(threads):
    """The Numba peer (benchmarks/numba_peer.py), its model and a compiled first call."""
    import numba
    import numba_peer as peer

    numba.set_num_threads(threads)
    mdl, P, C, x0 = peer.setup()
    ts = np.linspace(0.0, 20.0, 201)
    with Timer() as t:
        peer.run_numba(mdl, P, C, x0, ts)
        peer.maneuver_batch(np.tile(x0, (2, 1)), ts, 5.0, 20.0, 1e-6, 1e-9, P, C,
                            np.zeros((2, ts.size, x0.size)), mdl["nrow"],
                            np.zeros((2, 3), np.int64))
    return peer, (mdl, P, C, x0, ts), dict(compile_wall=t.wall, compile_cpu=t.cpu,
                                           threads=numba.get_num_threads())


def time_peer(peer, model, size, repeats):
    """One maneuver (size 1) or ``size`` copies in parallel (prange), as the jaxflex batch."""
    mdl, P, C, x0, ts = model
    best = None
    for _ in range(repeats):
        if size == 1:
            Z, (nfev, acc, rej), wall, cpu = peer.run_numba(mdl, P, C, x0, ts)
            stats = np.array([[nfev, acc, rej]])
        else:
            ys = np.zeros((size, ts.size, x0.size))
            stats = np.zeros((size, 3), np.int64)
            with Timer() as t:
                peer.maneuver_batch(np.tile(x0, (size, 1)), ts, 5.0, 20.0, 1e-6, 1e-9, P, C, ys,
                                    mdl["nrow"], stats)
            wall, cpu = t.wall, t.cpu
        if best is None or wall < best["run_wall"]:
            best = dict(run_wall=wall, run_cpu=cpu, nfev=int(stats[0, 0]),
                        steps=int(stats[0, 1] + stats[0, 2]))
    return dict(best, batch=size, maneuvers_per_s_wall=size / best["run_wall"],
                maneuvers_per_s_cpu=size / best["run_cpu"],
                us_per_rhs_cpu=1e6 * best["run_cpu"] / best["nfev"] / size)


def count_work(stabilizer, solver_name, t_final=20.0):
    """RHS evaluations and Jacobians of one maneuver, per phase, counted at run time: the
    closed loop and the StiffSwitch Jacobian report each call through a debug callback
    (a separate, uncached program; a Jacobian's own evaluation is counted apart)."""
    import diffrax
    import jax

    import jaxflex as jf
    from jaxflex import _simulate, _solvers

    counts = {"rhs": [0, 0], "jacobian": [0, 0]}

    def bump(kind, phase):
        counts[kind][int(phase > 0.5)] += 1

    original_loop, original_jac = _simulate.closed_loop, _solvers._jacobian

    def counted_loop(controller, phase, *a):
        jax.debug.callback(lambda ph: bump("rhs", ph), phase)
        return original_loop(controller, phase, *a)

    def counted_jac(f, t, y):
        jax.debug.callback(lambda: bump("jacobian", 1.0))
        jac = original_jac(f, t, y)
        return jac

    robot, maneuver, controller = paper_problem(stabilizer)
    make, kw = SOLVERS[solver_name]
    _simulate.closed_loop, _solvers._jacobian = counted_loop, counted_jac
    try:
        traj = jax.jit(lambda: jf.simulate(robot, maneuver, controller, t_final, throw=False,
                                           solver=make(diffrax), **kw))()
        jax.block_until_ready(traj)
    finally:
        _simulate.closed_loop, _solvers._jacobian = original_loop, original_jac
    # Each Jacobian's forward pass runs the closed loop once more: counted under "rhs".
    rhs = [r - j for r, j in zip(counts["rhs"], counts["jacobian"])]
    return dict(stabilizer=stabilizer, solver=solver_name, rhs=rhs, jacobians=counts["jacobian"],
                steps=np.asarray(traj.phase_steps).tolist(), status=int(traj.status))


def bench(args) -> dict:
    import jax

    robot, maneuver, controller = paper_problem()
    out = {"machine": machine_info(), "command": " ".join(sys.argv), "runs": []}
    print(json.dumps(out["machine"], indent=1), flush=True)

    base = None
    if args.scipy:
        base = scipy_reference(repeats=args.scipy_repeats)
        out["scipy"] = dict(wall=base["wall_time"], cpu=base["cpu_time"], nfev=base["nfev"],
                            maneuvers_per_s_wall=1.0 / base["wall_time"],
                            maneuvers_per_s_cpu=1.0 / base["cpu_time"],
                            peak_tip=np.max(np.abs(base["tip"]), axis=0).tolist())
        print(f"scipy baseline: wall {base['wall_time']:.3f} s  cpu {base['cpu_time']:.3f} s  "
              f"nfev {base['nfev']}", flush=True)

    peer = None
    if args.peer:
        peer, model, info = load_peer(args.peer_threads)
        out["peer"] = dict(info, runs=[])
        print("numba peer:", json.dumps(info), flush=True)

    for stabilizer in args.count:
        for solver in args.solvers:
            rec = count_work(stabilizer, solver)
            out.setdefault("counts", []).append(rec)
            print("count:", json.dumps(rec), flush=True)

    for solver in args.solvers:
        for size in args.sizes:
            if peer is not None:  # interleaved: the peer's run just before jaxflex's
                rec = time_peer(peer, model, size, args.repeats if size <= 16 else args.big_repeats)
                out["peer"]["runs"].append(dict(rec, before_solver=solver))
                print("peer:", json.dumps(rec), flush=True)
            for mode in args.modes if size > 1 else ["vmap"]:
                run, info = build_batched(robot, maneuver, controller, solver, size, mode=mode)
                reps = args.repeats if size <= 16 else args.big_repeats
                t, traj = time_run(run, reps)
                steps = np.asarray(traj.num_steps)
                status = np.asarray(traj.status)
                if "first_call_wall" in info:  # mode spread: compile = first - run
                    info = dict(info, compile_wall=info["first_call_wall"] - t.wall,
                                compile_cpu=info["first_call_cpu"] - t.cpu)
                rec = dict(solver=solver, batch=size, mode=mode, **info,
                           rejected_max=int(np.asarray(traj.num_rejected).max()),
                           run_wall=t.wall,
                           run_cpu=t.cpu, maneuvers_per_s_wall=size / t.wall,
                           maneuvers_per_s_cpu=size / t.cpu, steps_max=int(steps.max()),
                           steps_mean=float(steps.mean()), n_ok=int(np.sum(status == 0)),
                           step_wall_us=1e6 * t.wall / steps.max(),
                           sample_step_wall_us=1e6 * t.wall / steps.max() / size,
                           peak_tip=np.max(np.abs(np.asarray(traj.tip_deflection[0])),
                                           axis=0).tolist())
                if base is not None:
                    tip = np.asarray(traj.tip_deflection[0])
                    rec["max_tip_diff_vs_scipy"] = float(np.max(np.abs(tip - base["tip"])))
                    rec["speedup_wall"] = rec["maneuvers_per_s_wall"] * base["wall_time"]
                    rec["speedup_cpu"] = rec["maneuvers_per_s_cpu"] * base["cpu_time"]
                out["runs"].append(rec)
                print(json.dumps(rec), flush=True)
                del run, traj
                jax.clear_caches()

    if args.scatter:
        import jaxflex as jf
        from jaxflex._montecarlo import monte_carlo

        sizes = ([int(s) for s in args.scatter_sizes.split(",") if s]
                 if args.scatter_sizes else [s for s in args.sizes if s > 1])
        for size in sizes:
            res = monte_carlo(robot, controller, size, chunk=args.chunk or size, seed=0,
                              progress=True, save_tips=False, rtol=1e-6, atol=1e-9)
            steps = np.asarray(res.num_steps)
            tm = res.summary["timing"]
            rec = dict(solver="tsit5", batch=size, mode="vmap-scatter",
                       chunk=args.chunk or size, devices=len(jax.devices()),
                       status_counts=res.summary.get("counts"),
                       compile_wall=tm["compile_s"], compile_cpu=tm["compile_cpu_s"],
                       run_wall=tm["run_s"], run_cpu=tm["run_cpu_s"],
                       batch_max_steps=tm["batch_max_steps"], n_rerun=tm["n_rerun"],
                       rerun_wall=tm["rerun_s"],  # the stragglers alone, compile included
                       maneuvers_per_s_wall=size / (tm["run_s"] + tm["rerun_s"]),
                       maneuvers_per_s_cpu=size / tm["run_cpu_s"],
                       sample_step_cpu_us=1e6 * tm["run_cpu_s"] / steps.max() / size,
                       steps_max=int(steps.max()),
                       steps_mean=float(steps.mean()),
                       wasted_fraction=float(1.0 - steps.mean() / steps.max()),
                       n_ok=int(np.sum(res.ok)),
                       step_wall_us=1e6 * tm["run_s"] / steps.max())
            out["runs"].append(rec)
            print(json.dumps(rec), flush=True)
            del jf
    out["machine_end"] = machine_info()["uptime"]
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="1,16,256",
                    help="comma-separated batch sizes (default 1,16,256; 4096 takes long)")
    ap.add_argument("--solvers", default="tsit5,dopri5,fixed",
                    help=f"comma-separated solver settings from {sorted(SOLVERS)} "
                         "(default tsit5,dopri5,fixed)")
    ap.add_argument("--modes", default="vmap",
                    help="batching: vmap (one program, one device), map (lax.map, "
                         "sequential), mapK (lax.map over vmapped groups of K), spread "
                         "(jaxflex.simulate_batch over every device: see --cpu-devices); "
                         "comma-separated (default vmap)")
    ap.add_argument("--cpu-devices", default=None,
                    help="call jaxflex.configure(cpu_devices=...) first ('all': one "
                         "device per core, as the jaxflex command does; default: JAX's "
                         "setting, one CPU device)")
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats for B <= 16 (3)")
    ap.add_argument("--big-repeats", type=int, default=1, help="timed repeats for B > 16 (1)")
    ap.add_argument("--no-scipy", dest="scipy", action="store_false",
                    help="skip the SciPy baseline")
    ap.add_argument("--scipy-repeats", type=int, default=1, help="SciPy baseline repeats (1)")
    ap.add_argument("--scatter", action="store_true",
                    help="also run monte_carlo batches (scattered samples) of each size > 1")
    ap.add_argument("--scatter-sizes", default=None,
                    help="sizes of the monte_carlo batches (default: --sizes > 1)")
    ap.add_argument("--chunk", type=int, default=None,
                    help="monte_carlo chunk (default: the whole batch in one chunk); the "
                         "chunk is spread over every device JAX sees, e.g. with "
                         "XLA_FLAGS=--xla_force_host_platform_device_count=2")
    ap.add_argument("--peer", action="store_true",
                    help="time the Numba peer (benchmarks/numba_peer.py) at each size, "
                         "interleaved with jaxflex's runs (needs the bench extra)")
    ap.add_argument("--peer-threads", type=int, default=os.cpu_count(),
                    help="threads of the peer's parallel batch (default: every core)")
    ap.add_argument("--count", default="",
                    help="comma-separated stabilizers (composite,decoupled,velocity) whose "
                         "right-hand-side evaluations and Jacobians per phase are counted, "
                         "B = 1, per solver setting")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    add_cache_option(ap)
    args = ap.parse_args(argv)
    apply_cache_option(args)
    args.sizes = [int(s) for s in args.sizes.split(",") if s]
    args.solvers = [s for s in args.solvers.split(",") if s]
    args.modes = [s for s in args.modes.split(",") if s]
    args.count = [s for s in args.count.split(",") if s]
    import jaxflex  # (float64)

    if args.cpu_devices is not None:
        count = args.cpu_devices if args.cpu_devices == "all" else int(args.cpu_devices)
        jaxflex.configure(compilation_cache=args.cache, cpu_devices=count)

    out = bench(args)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
