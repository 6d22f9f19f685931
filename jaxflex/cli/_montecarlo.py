"""``jaxflex montecarlo``: scattered paper maneuvers, metrics, summary and plots.

Writes into ``--out``: ``results.npz`` (per-sample inputs, metrics, statuses and
reasons; see :func:`jaxflex._montecarlo.save_npz`), ``summary.json`` (counts per
status, failures with reasons, percentiles of every metric, timings, the options
used) and the PNG plots ``histograms.png``, ``tip_envelope.png``, ``scatter.png``.
"""

from __future__ import annotations

import json
import sys

from ._main import (
    STABILIZERS,
    UsageError,
    check_t_switch,
    cpu_devices,
    finite_float,
    host_port,
    int_in_range,
    out_dir,
    seed,
)

# Bounds of the options (jaxflex.monte_carlo checks n and n_save against the same
# limits, and n * n_save against the memory available, before compiling).
MAX_N = 100_000_000  # jaxflex._montecarlo.MAX_N
MAX_N_SAVE = 1_000_000  # jaxflex._montecarlo.MAX_N_SAVE
MAX_CHUNK = 65_536  # samples per compiled batch
MAX_T = 1e6  # s, simulated time
MAX_STEPS = 100_000_000  # solver steps per phase
MAX_PROCESSES = 65_536  # processes of one jax.distributed run


def _tsit5():
    import diffrax  # imported when a run starts, not for --help

    return diffrax.Tsit5()


#: --solver: the ``solver=`` of jaxflex.simulate (None: its choice per phase).
_SOLVERS = {"per-phase": lambda: None, "tsit5": _tsit5}


def add_parser(subparsers):
    parser = subparsers.add_parser(
        "montecarlo",
        help="Monte Carlo of scattered paper maneuvers (metrics, summary, plots)",
        description=(
            "Simulate N paper maneuvers of the paper robot (EI = 60 N m^2) with scattered "
            "initial outputs (+-0.5 m, +-5 deg), initial rates and modal deflections, target "
            "offsets (+-0.5 m, +-5 deg) and +-20%% masses, EI and payload (jaxflex.Scatter "
            "defaults); the LQR gains are re-solved for every sample. Failed samples are "
            "reported, never fatal."
        ),
    )
    parser.add_argument("--n", type=int_in_range(1, MAX_N), required=True,
                        help="number of samples (required)")
    parser.add_argument("--stabilizer", default="composite", choices=STABILIZERS,
                        help="stabilizer switched in after the inverse controller "
                             "(default: composite)")
    parser.add_argument("--t-switch", type=finite_float(0, MAX_T), default=5.0,
                        help="switching time, s (default: 5)")
    parser.add_argument("--gains", metavar="FILE", default=None,
                        help="a gains file (tuned.json of jaxflex tune, or the explorer's "
                             "export): run that design; its stabilizer and t_s replace "
                             "--stabilizer and --t-switch")
    parser.add_argument("--seed", type=seed, default=0,
                        help="random seed; sample i uses fold_in(key(seed), i) (default: 0)")
    parser.add_argument("--chunk", type=int_in_range(1, MAX_CHUNK), default=256,
                        help="samples per compiled batch, rounded up to a multiple of the "
                             "device count (default: 256)")
    parser.add_argument("--t-final", type=finite_float(0, MAX_T, low_open=True), default=20.0,
                        help="simulated time per sample, s (default: 20)")
    parser.add_argument("--n-save", type=int_in_range(2, MAX_N_SAVE), default=201,
                        help="save points per sample, metrics use them (default: 201)")
    parser.add_argument("--rtol", type=finite_float(0, 1, low_open=True), default=1e-7,
                        help="relative tolerance of the adaptive solver (default: 1e-7)")
    parser.add_argument("--atol", type=finite_float(0, 1, low_open=True), default=1e-9,
                        help="absolute tolerance of the adaptive solver (default: 1e-9)")
    parser.add_argument("--max-steps", type=int_in_range(1, MAX_STEPS), default=100_000,
                        help="solver step limit per phase of a sample (default: 100000)")
    parser.add_argument("--solver", choices=("per-phase", "tsit5"), default="per-phase",
                        help="per-phase: jaxflex.simulate's choice (Tsit5, then StiffSwitch "
                             "after the composite switch); tsit5: Tsit5 in both phases, "
                             "whose programs compile in a fraction of the time (default: "
                             "per-phase)")
    parser.add_argument("--batch-max-steps", type=int_in_range(1, MAX_STEPS), default=None,
                        help="step budget per phase of a sample inside a batch; a sample "
                             "that exhausts it is finished alone afterwards with "
                             "--max-steps, so one slow sample does not hold its batch "
                             "(default: 1000 per simulated second, at least 2000)")
    parser.add_argument("--out", default="montecarlo",
                        help="output folder, created if missing (default: ./montecarlo)")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.add_argument("--cpu-devices", type=cpu_devices, default=None,
                        help="XLA:CPU devices of this process: 'all' (one per usable core) "
                             "or a count; the user's XLA_FLAGS "
                             "--xla_force_host_platform_device_count wins (default: "
                             "jaxflex.configure's, one per usable core)")
    hosts = parser.add_argument_group(
        "several processes (jax.distributed)",
        "Run the SAME command on every host (or terminal), each with its own --process-id; "
        "the samples are spread over the devices of all processes, and only process 0 "
        "writes --out and prints the summary. The three options go together.")
    hosts.add_argument("--coordinator", type=host_port, default=None, metavar="HOST:PORT",
                       help="address of process 0, which listens on PORT")
    hosts.add_argument("--num-processes", type=int_in_range(1, MAX_PROCESSES), default=None,
                       help="number of processes")
    hosts.add_argument("--process-id", type=int_in_range(0, MAX_PROCESSES - 1), default=None,
                       help="this process's index, 0 .. --num-processes - 1")
    parser.set_defaults(run=run)
    return parser


def _check_processes(args) -> None:
    """``UsageError`` unless the three options of several processes come together and
    ``--process-id < --num-processes``."""
    given = {"--coordinator": args.coordinator, "--num-processes": args.num_processes,
             "--process-id": args.process_id}
    missing = [flag for flag, value in given.items() if value is None]
    if len(missing) not in (0, 3):
        raise UsageError(f"{', '.join(missing)} missing: expected --coordinator, "
                         "--num-processes and --process-id together")
    if not missing and args.process_id >= args.num_processes:
        raise UsageError(f"--process-id = {args.process_id}; expected an integer in "
                         f"[0, {args.num_processes - 1}] (--num-processes = "
                         f"{args.num_processes})")


def _check(args):
    # Every value is range-checked by its argparse type (jaxflex/cli/_main.py); what is left
    # here relates options to each other or to the machine.
    check_t_switch(args)
    _check_processes(args)
    # Only process 0 writes: the others neither create nor need the folder.
    return out_dir("--out", args.out) if not args.process_id else None


def _join(args) -> None:
    """Join the ``jax.distributed`` run of ``--coordinator``: before any JAX computation,
    so that this process's backend starts as one of ``--num-processes``."""
    import jax

    try:
        jax.distributed.initialize(coordinator_address=args.coordinator,
                                   num_processes=args.num_processes,
                                   process_id=args.process_id)
    except RuntimeError as err:  # unreachable coordinator, a started backend, ...
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise UsageError(f"--coordinator {args.coordinator}: jax.distributed.initialize "
                         f"failed: {first}") from None


def run(args) -> int:
    out = _check(args)
    if args.coordinator is not None:
        _join(args)
    import jaxflex as jf

    from .._montecarlo import monte_carlo, save_npz

    robot = jf.Robot.paper()
    if args.gains is not None:
        from tuning import load_tuned

        controller = load_tuned(args.gains, robot)  # a bad file: one-line ValueError
        args.stabilizer, args.t_switch = controller.stabilizer, float(controller.t_switch)
    else:
        controller = jf.paper_controller(robot, args.stabilizer, t_switch=args.t_switch)
    result = monte_carlo(
        robot, controller, args.n, seed=args.seed, t_final=args.t_final, chunk=args.chunk,
        progress=not args.no_progress and not args.process_id, n_save=args.n_save,
        rtol=args.rtol, atol=args.atol, max_steps=args.max_steps,
        batch_max_steps=args.batch_max_steps, solver=_SOLVERS[args.solver](),
    )
    if out is None:  # a process other than 0: every process holds the same results
        print(f"process {args.process_id} of {args.num_processes}: done; process 0 writes "
              "the results")
        return 0
    save_npz(result, out / "results.npz")
    summary = dict(result.summary)
    summary["options"] = {
        "n": args.n, "stabilizer": args.stabilizer, "t_switch": args.t_switch,
        "gains": args.gains,
        "seed": args.seed, "chunk": args.chunk, "t_final": args.t_final,
        "n_save": args.n_save, "rtol": args.rtol, "atol": args.atol,
        "max_steps": args.max_steps, "batch_max_steps": summary["timing"]["batch_max_steps"],
        "solver": args.solver,
        "num_processes": args.num_processes or 1, "coordinator": args.coordinator,
        "robot": robot.label, "command": "jaxflex " + " ".join(sys.argv[1:]),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False))
    written = ["results.npz", "summary.json"]
    if not args.no_plots:
        from ..plot._montecarlo import (
            plot_metric_histograms,
            plot_metric_scatter,
            plot_tip_envelope,
        )

        figures = {"histograms.png": lambda: plot_metric_histograms(result),
                   "tip_envelope.png": lambda: plot_tip_envelope(result)}
        if result.ok.any():
            figures["scatter.png"] = lambda: plot_metric_scatter(result)
        for name, make in figures.items():
            make().savefig(out / name, dpi=110)
            written.append(name)

    counts = {k: v for k, v in summary["counts"].items() if v}
    timing = summary["timing"]
    print(f"{args.n} samples ({args.stabilizer}, seed {args.seed}): "
          + ", ".join(f"{k} {v}" for k, v in counts.items()))
    rerun = (f" + {timing['rerun_s']:.1f} s re-running {timing['n_rerun']} samples alone"
             if timing["n_rerun"] else "")
    print(f"compile {timing['compile_s']:.1f} s, run {timing['run_s']:.1f} s{rerun} "
          f"({timing['maneuvers_per_s']:.3g} maneuvers/s)")
    for name in ("peak_tip_deflection[link1]", "settling_time", "residual_energy"):
        st = summary["metrics"].get(name)
        if st and st["p50"] is not None:
            print(f"{name}: median {st['p50']:.4g}, 5-95% [{st['p5']:.4g}, {st['p95']:.4g}]"
                  + (f", {st['n_inf']} inf" if st["n_inf"] else ""))
    for fail in summary["failures"][:10]:
        print(f"sample {fail['index']}: {fail['status']}: {fail['reason']}")
    if len(summary["failures"]) > 10:
        print(f"... and {len(summary['failures']) - 10} more failures (see summary.json)")
    print(f"wrote {', '.join(written)} to {out}")
    return 0
