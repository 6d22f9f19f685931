"""Redraw time of the explorer (``jaxflex.explore``) after its first compile.

Builds the explorer headless (``sync=True``), lets its first run compile, then moves
one control after another (each a change of value, as a click would) and times each
redraw: its parts as the run records them (``Run.timings``: the simulation, the
analysis, the transfer to NumPy, the drawing of the figure) and the whole change
(wall and CPU time of this process). It also counts the compiled programs traced
during the changes (0 expected) and the full draws of the figure (the other
redraws restore the drawn background and draw the run's artists on it).

Example::

    python benchmarks/bench_explore.py                 # the paper robot, 20 s horizon
    python benchmarks/bench_explore.py --horizon 10    # the paper robot, 10 s horizon
    python benchmarks/bench_explore.py --small         # 1 link, 1 mode, 5 s horizon
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np

#: The changes timed, in order (control name, value); each is a change of value.
#: One control off its start at a time, by moderate amounts: a much stiffer design
#: (large Q, small R) takes many more solver steps, and is slower to simulate.
CHANGES = (("t_switch", 6.0), ("t_switch", 5.0), ("lambda_e", 1.5), ("lambda_e", 1.0),
           ("log_q", 0.5), ("log_q", 0.0), ("log_r", 0.5), ("log_r", 0.0), ("mass", 1.2),
           ("mass", 1.0), ("EI", 0.8), ("EI", 1.0), ("payload", 2.0), ("payload", 1.0),
           ("tau", 4.0), ("tau", 5.0))


#: The parts of a redraw, as ``Run.timings`` records them.
PARTS = ("problem", "simulate", "analysis", "transfer", "draw")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true",
                    help="a 1-link, 1-mode robot on a 2 s maneuver, 5 s horizon")
    ap.add_argument("--stabilizer", default="composite",
                    choices=("composite", "decoupled", "velocity"))
    ap.add_argument("--horizon", type=float, default=None,
                    help="the horizon, s: 10, 20 (default) or 30 for the paper robot")
    ap.add_argument("--rounds", type=int, default=1,
                    help="times the list of changes is run through (default 1: 16 changes)")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("--picture", default=None, metavar="PNG",
                    help="after the changes, write Explorer.picture() there (the controls as "
                    "set, drawn by matplotlib, above the explorer's figure)")
    args = ap.parse_args(argv)

    import jax

    import jaxflex as jf

    jf.configure()  # persistent compilation cache, XLA:CPU flags (as the jaxflex command)
    traces = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda name, secs, **kw: traces.append(name) if name.endswith("trace_duration") else None)
    if args.small:
        deg = np.pi / 180
        robot = jf.Robot.paper(n_links=1, n_modes=1)
        maneuver = jf.Maneuver(np.array([0.5, -0.5, 60 * deg, 45 * deg]),
                               np.array([0.0, 0.0, 90 * deg, 90 * deg]), tau=2.0)
        horizons, changes = (5.0,), [(k, v * 0.4 if k in ("t_switch", "tau") else v)
                                     for k, v in CHANGES]
    else:
        robot, maneuver, horizons, changes = None, None, None, list(CHANGES)
    start = time.perf_counter()
    ex = jf.explore(robot, maneuver, horizons=horizons, sync=True)
    with ex.hold():
        ex.controls["stabilizer"].value = args.stabilizer
        if args.horizon is not None:
            ex.controls["horizon"].value = args.horizon
    first = time.perf_counter() - start
    print(f"first run (compiles): {first:.1f} s; {ex.status.value}")
    traces.clear()
    canvas = ex._figure.canvas
    full_draws, draw = [0], canvas.draw

    def counted_draw(*a, **kw):
        full_draws[0] += 1
        return draw(*a, **kw)

    canvas.draw = counted_draw
    load = [os.getloadavg()[0]]
    rows = []
    for name, value in changes * args.rounds:
        drawn = full_draws[0]
        wall, cpu = time.perf_counter(), time.process_time()
        ex.controls[name].value = value
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        run = ex.result
        rows.append(dict(control=name, value=value, wall=wall, cpu=cpu, **run.timings,
                         full_draw=full_draws[0] > drawn, message=run.message))
        print(f"{name:>9} = {value:<5g} redraw {wall:.3f} s wall, {cpu:.3f} s CPU; "
              + ", ".join(f"{k} {run.timings[k]:.3f}" for k in PARTS)
              + (" (full draw)" if rows[-1]["full_draw"] else "") + f" {run.message}")
    load.append(os.getloadavg()[0])
    keys = ("wall", "cpu", *PARTS)
    summary = {k: statistics.median(r[k] for r in rows) for k in keys}
    spread = {k: (min(r[k] for r in rows), max(r[k] for r in rows)) for k in keys}
    summary.update(robot=ex._robot0.label, stabilizer=args.stabilizer,
                   horizon=ex.settings.horizon, n_save=ex._n_save, first_run=first,
                   spread=spread, full_draws=full_draws[0],
                   traces_during_changes=len(traces), load=load, changes=rows)
    print(f"{len(rows)} changes; median redraw {summary['wall']:.3f} s wall (range "
          f"{spread['wall'][0]:.3f}-{spread['wall'][1]:.3f}), {summary['cpu']:.3f} s CPU; "
          "medians of its parts: " + ", ".join(f"{k} {summary[k]:.3f}" for k in PARTS)
          + f"; full draws {full_draws[0]}; programs traced during the changes: {len(traces)};"
          f" load average {load[0]:.1f} before, {load[1]:.1f} after")
    if args.picture:
        ex.picture(args.picture)
        print(f"wrote {args.picture}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
