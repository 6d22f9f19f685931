"""monte_carlo over two processes (``jax.distributed``) against one process, bit for bit.

Two processes on this machine, one CPU device each, joined by a coordinator on
127.0.0.1 (CPU collectives: gloo), run the same small Monte Carlo as one process with
two CPU devices: the module docstring's "GPU and several hosts" path against the
one-host path with the same device count. The samples, statuses, step counts,
metrics and tip deflections must agree bitwise ("Determinism": the same device count
gives the same solve). The problem is cheap: a one-link, one-mode robot, 0.5 s, two
chunks (the last one padded) and a step budget that sends some samples to the
one-sample re-run, so that every multi-host step of monte_carlo runs. Every process
has a timeout, so a hung collective fails the test instead of hanging it.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

pytestmark = pytest.mark.slow

TIMEOUT_S = 600  # per process: compiles on a loaded 2-core machine, then a short run

_WORKER = textwrap.dedent(
    """
    import sys
    import jax

    mode, out = sys.argv[1], sys.argv[2]
    if mode == "host":  # one of two processes, one CPU device each
        address, process_id = sys.argv[3], int(sys.argv[4])
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.config.update("jax_num_cpu_devices", 1)
        jax.distributed.initialize(coordinator_address=address, num_processes=2,
                                   process_id=process_id, initialization_timeout=120)
    else:  # one process, two CPU devices
        jax.config.update("jax_num_cpu_devices", 2)

    import diffrax
    import numpy as np
    import jaxflex as jf
    from jaxflex._montecarlo import monte_carlo

    jf.configure()
    assert len(jax.devices()) == 2, jax.devices()
    robot = jf.Robot.paper(n_links=1, n_modes=1)
    deg = np.pi / 180
    maneuver = jf.Maneuver(np.array([0.5, -0.5, 60 * deg, 45 * deg]),
                           np.array([0.0, 0.0, 90 * deg, 90 * deg]), tau=0.25)
    controller = jf.paper_controller(robot, "composite", t_switch=0.25)
    # Tsit5 in both phases: the test is about the processes, and an explicit solver
    # compiles in a fraction of the per-phase default's time.
    r = monte_carlo(robot, controller, 7, maneuver=maneuver, seed=3, t_final=0.5, chunk=4,
                    progress=False, batch_max_steps={budget}, n_save=6, rtol=1e-6,
                    atol=1e-9, max_steps=2000, solver=diffrax.Tsit5())
    leaves = jax.tree.leaves((r.samples, r.metrics))
    arrays = {{f"leaf{{i}}": np.asarray(x) for i, x in enumerate(leaves)}}
    arrays.update(status=r.status, num_steps=r.num_steps, tips=r.tip_deflection, ts=r.ts,
                  n_rerun=r.summary["timing"]["n_rerun"],
                  sharding=np.asarray(r.summary["sharding"]))
    if jax.process_index() == 0:
        np.savez(out, **arrays)
    """
)

# Step budget inside a chunk: the samples of this problem take about 30-60 steps per
# phase, so a budget of 40 sends some of them to the one-sample re-run.
BUDGET = 40


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args, env):
    code = _WORKER.format(budget=BUDGET)
    return subprocess.Popen([sys.executable, "-c", code, *args], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait(procs):
    """Every process's output; all are killed if one fails or runs past TIMEOUT_S."""
    outputs = []
    try:
        for proc in procs:
            out, _ = proc.communicate(timeout=TIMEOUT_S)
            outputs.append(out)
            assert proc.returncode == 0, f"exit {proc.returncode}:\n{out[-6000:]}"
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return outputs


def test_two_processes_agree_bitwise_with_two_devices(tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "JAX_PLATFORMS")}
    env["JAX_PLATFORMS"] = "cpu"
    address = f"127.0.0.1:{_free_port()}"
    hosts, one = tmp_path / "hosts.npz", tmp_path / "one.npz"
    procs = [_start(["host", str(hosts), address, str(i)], env) for i in range(2)]
    procs.append(_start(["one", str(one)], env))
    _wait(procs)

    a, b = np.load(hosts), np.load(one)
    assert sorted(a.files) == sorted(b.files)
    assert int(a["n_rerun"]) > 0  # the re-run alone ran on both sides
    assert a["status"].shape == (7,)
    # A chunk of 4 over two devices: process 0 holds one shard of 2 samples, the one
    # process both shards.
    assert a["sharding"][:, 1].tolist() == [2] and b["sharding"].tolist() == [[0, 2], [1, 2]]
    for key in a.files:
        if key == "sharding":
            continue
        assert np.array_equal(a[key], b[key], equal_nan=True), key
    # every sample was simulated (no fallback hides a difference)
    assert np.all(a["num_steps"] > 0)
