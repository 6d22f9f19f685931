"""One XLA:CPU device against several: ``simulate_batch`` and ``jaxflex montecarlo``.

Each case runs in a fresh process whose device count is set with
``XLA_FLAGS=--xla_force_host_platform_device_count=D`` (which
:func:`jaxflex.configure` keeps), with jaxflex's persistent compilation cache off, so
that every compile is a real one. Optionally the process is pinned to fewer cores
(``taskset``), which shows how many cores ONE device already keeps busy.

* ``simulate_batch``: B copies of the paper maneuver (``jf.Maneuver.paper()``,
  composite, 20 s, rtol 1e-6, atol 1e-9, 201 save points), spread over every device
  (``devices=None``). The first call compiles and runs; the later calls only run.
  Compile is the first call's time less the fastest later call's.
* ``montecarlo``: ``jaxflex montecarlo --n N --no-plots --no-progress`` in a
  subprocess; its ``summary.json`` reports compile and run apart.

Every time is wall clock and process CPU (the child's user + system time): CPU time
above wall time means more than one core was busy.

Examples::

    python benchmarks/bench_devices.py --cases batch:1,batch:2 --json devices.json
    python benchmarks/bench_devices.py --cases mc:1,mc:2 --n 256
    python benchmarks/bench_devices.py --cases batch:1@0,batch:2@0   # pinned to core 0
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

_BATCH_CHILD = """
import json, os, sys, time
import jaxflex as jf
jf.configure()
import jax, jax.numpy as jnp

size, repeats = {size}, {repeats}
robot = jf.Robot.paper()
controller = jf.paper_controller(robot, "composite")
man = jax.tree.map(lambda x: jnp.broadcast_to(x, (size,) + x.shape), jf.Maneuver.paper())

def call():
    w, c = time.perf_counter(), time.process_time()
    traj = jax.block_until_ready(jf.simulate_batch(robot, man, controller, 20.0,
                                                   rtol=1e-6, atol=1e-9))
    return traj, time.perf_counter() - w, time.process_time() - c

calls = [call() for _ in range(1 + repeats)]
traj = calls[0][0]
print(json.dumps(dict(
    devices=len(jax.devices()), calls_wall=[c[1] for c in calls],
    calls_cpu=[c[2] for c in calls],
    ok=int((traj.status == 0).sum()), max_steps=int(traj.num_steps.max()),
    tip_max=float(jnp.abs(traj.tip_deflection).max()))))
"""


def _child_env(devices: int) -> dict:
    env = dict(os.environ, JAXFLEX_COMPILATION_CACHE="0", JAX_PLATFORMS="cpu")
    flags = [f for f in env.get("XLA_FLAGS", "").split()
             if "xla_force_host_platform_device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + [f"--xla_force_host_platform_device_count={devices}"])
    return env


def _run(cmd: list[str], env: dict, cores: str | None) -> tuple[str, float]:
    """Run ``cmd`` (pinned to ``cores`` with taskset); returns its stdout and wall seconds."""
    if cores is not None:
        cmd = ["taskset", "-c", cores, *cmd]
    w0 = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=ROOT)
    if proc.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return proc.stdout, time.perf_counter() - w0


def _children_cpu() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def batch_case(devices: int, cores: str | None, size: int, repeats: int) -> dict:
    c0 = _children_cpu()
    out, wall = _run([sys.executable, "-c", _BATCH_CHILD.format(size=size, repeats=repeats)],
                        _child_env(devices), cores)
    got = json.loads(out.strip().splitlines()[-1])
    run_wall, run_cpu = min(got["calls_wall"][1:]), min(got["calls_cpu"][1:])
    return dict(case="simulate_batch", cores=cores, batch=size,
                compile_wall=got["calls_wall"][0] - run_wall,
                compile_cpu=got["calls_cpu"][0] - run_cpu,
                run_wall=run_wall, run_cpu=run_cpu, per_maneuver_wall=run_wall / size,
                process_wall=wall, process_cpu=_children_cpu() - c0, **{
                    k: got[k] for k in ("devices", "calls_wall", "calls_cpu", "ok",
                                        "max_steps", "tip_max")})


def mc_case(devices: int, cores: str | None, n: int, chunk: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "jaxflex.cli._main", "montecarlo", "--n", str(n),
               "--chunk", str(chunk), "--no-plots", "--no-progress", "--out", tmp]
        c0 = _children_cpu()
        out, wall = _run(cmd, _child_env(devices), cores)
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    timing = summary["timing"]
    return dict(case="montecarlo", devices=len(summary["devices"]), cores=cores, n=n,
                chunk=summary["chunk"], command=" ".join(cmd[1:-1]) + " DIR",
                compile_wall=timing["compile_s"], compile_cpu=timing["compile_cpu_s"],
                run_wall=timing["run_s"], run_cpu=timing["run_cpu_s"],
                rerun_s=timing["rerun_s"], n_rerun=timing["n_rerun"],
                maneuvers_per_s=timing["maneuvers_per_s"], counts=summary["counts"],
                process_wall=wall, process_cpu=_children_cpu() - c0,
                stdout=out.strip().splitlines()[-4:])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--cases", default="batch:1,batch:2,mc:1,mc:2",
                    help="comma-separated KIND:DEVICES[@CORES], KIND in {batch, mc}; "
                         "@CORES pins the process with taskset -c CORES")
    ap.add_argument("--batch", type=int, default=256, help="simulate_batch size")
    ap.add_argument("--repeats", type=int, default=2, help="simulate_batch calls after the first")
    ap.add_argument("--n", type=int, default=256, help="montecarlo samples")
    ap.add_argument("--chunk", type=int, default=256, help="montecarlo chunk")
    ap.add_argument("--json", default=None, help="write the records here")
    args = ap.parse_args(argv)

    import subprocess as sp

    commit = sp.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                    cwd=ROOT).stdout.strip()
    records = []
    for case in args.cases.split(","):
        kind, _, rest = case.partition(":")
        devices, _, cores = rest.partition("@")
        load = os.getloadavg()[0]
        if kind == "batch":
            rec = batch_case(int(devices), cores or None, args.batch, args.repeats)
        elif kind == "mc":
            rec = mc_case(int(devices), cores or None, args.n, args.chunk)
        else:
            raise SystemExit(f"--cases {case}: expected batch:D or mc:D")
        rec.update(load_before=load, load_after=os.getloadavg()[0],
                   date=time.strftime("%Y-%m-%d %H:%M:%S"), commit=commit)
        records.append(rec)
        print(json.dumps({k: v for k, v in rec.items() if k not in ("stdout",)}), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
