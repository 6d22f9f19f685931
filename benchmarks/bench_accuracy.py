"""Accuracy of each solver setting on the paper maneuver against a tight-tolerance reference.

Reference: jaxflex with Dopri8 at rtol 1e-11, atol 1e-13 (``--reference`` changes it),
checked against an INDEPENDENT tight solution, the SciPy baseline
(``benchmarks/scipy_baseline.py``) with DOP853 at rtol 1e-11, atol 1e-13. Every setting
of ``bench_throughput.SOLVERS`` (and the SciPy baseline at its benchmark tolerance,
RK45 rtol 1e-6 atol 1e-9) is then scored by its maximum tip-deflection error over the
201 save points of the 20 s maneuver, and by its maximum output error, per stabilizer
(``--stabilizers``: the composite design by default; the SciPy baseline covers it alone).

Examples::

    python benchmarks/bench_accuracy.py
    python benchmarks/bench_accuracy.py --solvers tsit5,fixed,fixed4 --json acc.json
    python benchmarks/bench_accuracy.py --solvers tsit5-1e-7,default7,stiff7 \
        --stabilizers composite,decoupled,velocity --no-scipy
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import bench_throughput  # noqa: E402
from bench_throughput import (  # noqa: E402
    SOLVERS,
    build_batched,
    machine_info,
    paper_problem,
    time_run,
)

SOLVERS = dict(SOLVERS)
SOLVERS["dopri8-tight"] = (lambda d: d.Dopri8(), dict(rtol=1e-11, atol=1e-13))
SOLVERS["tsit5-1e-7"] = (lambda d: d.Tsit5(), dict(rtol=1e-7, atol=1e-9))  # simulate default
SOLVERS["tsit5-1e-5"] = (lambda d: d.Tsit5(), dict(rtol=1e-5, atol=1e-8))
SOLVERS["fixed2"] = (lambda d: d.Tsit5(), dict(dt=2e-3))


def _errors(tip, y, ref_tip, ref_y):
    return dict(max_tip_error=float(np.max(np.abs(tip - ref_tip))),
                max_output_error=float(np.max(np.abs(y - ref_y))))


def score(stabilizer, args, out):
    """The reference and every setting of ``args.solvers`` for one stabilizer."""
    robot, maneuver, controller = paper_problem(stabilizer)
    scipy = args.scipy and stabilizer == "composite"

    def solve(name):
        run, comp = build_batched(robot, maneuver, controller, name, 1)
        t, traj = time_run(run, 2)
        return (np.asarray(traj.tip_deflection[0]), np.asarray(traj.y[0]),
                np.asarray(traj.phase_steps[0]).tolist(), int(traj.status[0]), t, comp)

    ref_tip, ref_y, ref_steps, ref_status, t_ref, _ = solve(args.reference)
    assert ref_status == 0, ref_status
    rec = {"stabilizer": stabilizer, "setting": args.reference, "role": "reference",
           "steps": ref_steps, "run_cpu": t_ref.cpu, "run_wall": t_ref.wall}
    if scipy:
        import scipy_baseline as sb

        ts = np.linspace(0.0, 20.0, 201)
        tight = sb.run_paper("composite", rtol=1e-11, atol=1e-13, method="DOP853", t_eval=ts)
        rec["vs_scipy_dop853_tight"] = _errors(tight["tip"], tight["y"], ref_tip, ref_y)
        base = sb.run_paper("composite", rtol=1e-6, atol=1e-9, t_eval=ts)
        brec = {"stabilizer": stabilizer, "setting": "scipy RK45 rtol 1e-6 atol 1e-9",
                "role": "baseline", "nfev": base["nfev"], "cpu": base["cpu_time"],
                "wall": base["wall_time"], **_errors(base["tip"], base["y"], ref_tip, ref_y)}
    out["results"].append(rec)
    print(json.dumps(rec), flush=True)
    if scipy:
        out["results"].append(brec)
        print(json.dumps(brec), flush=True)
    for name in args.solvers:
        tip, y, steps, status, t, comp = solve(name)
        rec = {"stabilizer": stabilizer, "setting": name,
               "options": {k: v for k, v in SOLVERS[name][1].items()},
               "status": status, "steps": steps, "run_cpu": t.cpu, "run_wall": t.wall,
               "compile_cpu": comp["lower_cpu"] + comp["compile_cpu"],
               **_errors(tip, y, ref_tip, ref_y)}
        out["results"].append(rec)
        print(json.dumps(rec), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--solvers", default="tsit5,dopri5,tsit5-1e-7,tsit5-1e-5,fixed,fixed2,fixed4",
                    help=f"settings to score, from {sorted(SOLVERS)}")
    ap.add_argument("--reference", default="dopri8-tight", help="the jaxflex reference setting")
    ap.add_argument("--no-scipy", dest="scipy", action="store_false",
                    help="skip the SciPy solutions (independent check and baseline)")
    ap.add_argument("--stabilizers", default="composite",
                    help="comma-separated stabilizers of the maneuver (default composite)")
    ap.add_argument("--json", default=None, help="write the results to this JSON file")
    bench_throughput.add_cache_option(ap)
    args = ap.parse_args(argv)
    bench_throughput.apply_cache_option(args)
    args.solvers = [s for s in args.solvers.split(",") if s]
    bench_throughput.SOLVERS.update(SOLVERS)
    import jaxflex

    jaxflex.configure()  # the settings the jaxflex command runs with

    info = machine_info()
    print(json.dumps(info), flush=True)
    out = {"machine": info, "command": " ".join(sys.argv), "results": []}
    for stabilizer in args.stabilizers.split(","):
        score(stabilizer, args, out)
    return bench_throughput.finish(out, args.json, indent=1)


if __name__ == "__main__":
    sys.exit(main())
