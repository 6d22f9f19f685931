"""The command line refuses every bad value while parsing, naming the flag, at once.

Each refusal must come back in well under a second with exit status 2 and one line
on stderr, ``jaxflex CMD: error: --flag VALUE: expected ...``: nothing is imported
beyond argparse's work, nothing compiles or simulates.
"""

from __future__ import annotations

import argparse
import time

import pytest

from jaxflex.cli import finite_float, int_in_range, main, seed

REFUSED = [
    # (argv, the flag the message must name)
    (["montecarlo", "--n", "4", "--seed", "4294967296"], "--seed 4294967296"),
    (["montecarlo", "--n", "4", "--seed", "99999999999999999999"], "--seed 99999999999999999999"),
    (["montecarlo", "--n", "4", "--seed", "-1"], "--seed -1"),
    (["montecarlo", "--n", "4", "--n-save", "1000000000000"], "--n-save 1000000000000"),
    (["montecarlo", "--n", "1000000000000"], "--n 1000000000000"),
    (["montecarlo", "--n", "0"], "--n 0"),
    (["montecarlo", "--n", "4", "--chunk", "0"], "--chunk 0"),
    (["montecarlo", "--n", "4", "--chunk", "1e9"], "--chunk 1e9"),
    (["montecarlo", "--n", "4", "--t-final", "inf"], "--t-final inf"),
    (["montecarlo", "--n", "4", "--t-final", "nan"], "--t-final nan"),
    (["montecarlo", "--n", "4", "--rtol", "0"], "--rtol 0"),
    (["montecarlo", "--n", "4", "--max-steps", "99999999999999"], "--max-steps 99999999999999"),
    (["montecarlo", "--n", "4", "--batch-max-steps", "0"], "--batch-max-steps 0"),
    (["reproduce", "--n-save", "1000000000000"], "--n-save 1000000000000"),
    (["reproduce", "--t-final", "-3"], "--t-final -3"),
    (["animate", "--dpi", "1000000"], "--dpi 1000000"),
    (["animate", "--dpi", "nan"], "--dpi nan"),
    (["animate", "--fps", "0"], "--fps 0"),
    (["animate", "--max-frames", "100000000"], "--max-frames 100000000"),
    (["animate", "--magnification", "-1"], "--magnification -1"),
]


@pytest.mark.parametrize("argv, named", REFUSED, ids=[" ".join(a[0:1] + a[-2:]) for a, _ in
                                                      REFUSED])
def test_a_bad_value_is_refused_at_once_naming_the_flag(argv, named, capsys):
    # CPU time of this process, not wall time: a loaded machine stretches the latter,
    # while a refusal that compiled or simulated anything would spend seconds of CPU.
    t0 = time.process_time()
    assert main(argv) == 2
    elapsed = time.process_time() - t0
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"jaxflex {argv[0]}: error: {named}: expected "), err
    assert elapsed < 0.5, f"{elapsed:.2f} s of CPU: the refusal did more than parse"


def test_a_frame_too_large_for_memory_is_refused_before_simulating(capsys):
    t0 = time.perf_counter()
    assert main(["animate", "--dpi", "1200"]) == 2  # accepted dpi, but a 12480 x 6480 frame
    assert time.perf_counter() - t0 < 0.5
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--dpi 1200: a frame of 12480 x 6480 pixels" in err


def test_the_shared_types():
    small = int_in_range(2, 5)
    assert small("2") == 2 and small("5") == 5
    for bad in ("1", "6", "2.0", "x", ""):
        with pytest.raises(argparse.ArgumentTypeError, match=r"expected an integer in \[2, 5\]"):
            small(bad)
    assert seed("0") == 0 and seed("4294967295") == 2**32 - 1
    with pytest.raises(argparse.ArgumentTypeError, match="4294967296: expected"):
        seed("4294967296")
    positive = finite_float(0, low_open=True)
    assert positive("1e-300") == 1e-300
    for bad in ("0", "-1", "inf", "nan", "x"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a finite number > 0"):
            positive(bad)
    unit = finite_float(0, 1)
    assert unit("0") == 0.0 and unit("1") == 1.0
    with pytest.raises(argparse.ArgumentTypeError, match=">= 0 and <= 1"):
        unit("1.5")


def test_the_library_refuses_the_same_seeds_and_sizes_before_compiling():
    import jaxflex as jf

    robot = jf.Robot.paper()
    controller = jf.paper_controller(robot, "composite", t_switch=2.0)
    for kwargs, match in ((dict(seed=2**32), "seed = 4294967296"),
                          (dict(seed=99999999999999999999), "seed = 99999999999999999999"),
                          (dict(n_save=10**12), "n_save = 1000000000000"),
                          (dict(n=10**12), "n = 1000000000000")):
        t0 = time.perf_counter()
        with pytest.raises(ValueError, match=match):
            jf.monte_carlo(robot, controller, kwargs.pop("n", 4), t_final=4.0, progress=False,
                           **kwargs)
        assert time.perf_counter() - t0 < 0.5


TUNE_REFUSED = [
    (["tune", "--seed", "99999999999999999999"], "--seed 99999999999999999999"),
    (["tune", "--n-save", "1000000000000"], "--n-save 1000000000000"),
    (["tune", "--lr", "inf"], "--lr inf"),
]


@pytest.mark.parametrize("argv, named", TUNE_REFUSED, ids=[a[1] for a, _ in TUNE_REFUSED])
def test_tune_refuses_a_bad_value_at_once_naming_the_flag(argv, named, capsys):
    t0 = time.perf_counter()
    assert main(argv) == 2
    assert time.perf_counter() - t0 < 0.5
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"jaxflex tune: error: {named}: expected "), err


def test_cli_stabilizers_are_the_library_s():
    """The subcommands' ``--stabilizer`` choices, spelled out so that parsing needs no
    JAX, are :data:`jaxflex.STABILIZERS`."""
    import jaxflex as jf
    from jaxflex.cli import STABILIZERS

    assert STABILIZERS == jf.STABILIZERS


SEVERAL_PROCESSES_REFUSED = [
    (["montecarlo", "--n", "4", "--coordinator", "localhost"], "--coordinator localhost"),
    (["montecarlo", "--n", "4", "--coordinator", "host:0"], "--coordinator host:0"),
    (["montecarlo", "--n", "4", "--coordinator", ":1234"], "--coordinator :1234"),
    (["montecarlo", "--n", "4", "--num-processes", "0"], "--num-processes 0"),
    (["montecarlo", "--n", "4", "--process-id", "-1"], "--process-id -1"),
    (["montecarlo", "--n", "4", "--cpu-devices", "0"], "--cpu-devices 0"),
    (["montecarlo", "--n", "4", "--cpu-devices", "most"], "--cpu-devices most"),
]


@pytest.mark.parametrize("argv, named", SEVERAL_PROCESSES_REFUSED,
                         ids=[" ".join(a[-2:]) for a, _ in SEVERAL_PROCESSES_REFUSED])
def test_montecarlo_refuses_bad_process_and_device_options(argv, named, capsys):
    test_a_bad_value_is_refused_at_once_naming_the_flag(argv, named, capsys)


def test_the_process_and_device_types():
    from jaxflex.cli import cpu_devices, host_port

    assert host_port("127.0.0.1:8476") == "127.0.0.1:8476"
    assert host_port("[::1]:65535") == "[::1]:65535"
    for bad in ("host", "host:", "host:65536", "host:x", "a b:1"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected HOST:PORT"):
            host_port(bad)
    assert cpu_devices("all") == "all" and cpu_devices("3") == 3
    for bad in ("0", "-2", "2.0", "ALL", ""):
        with pytest.raises(argparse.ArgumentTypeError,
                           match=r"expected 'all' or an integer in \[1, 4096\]"):
            cpu_devices(bad)


@pytest.mark.parametrize("extra, message", [
    (["--coordinator", "127.0.0.1:1234"],
     "--num-processes, --process-id missing: expected --coordinator, --num-processes and "
     "--process-id together"),
    (["--num-processes", "2", "--process-id", "0"],
     "--coordinator missing: expected --coordinator, --num-processes and --process-id "
     "together"),
    (["--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
     "--process-id = 2; expected an integer in [0, 1] (--num-processes = 2)"),
])
def test_montecarlo_refuses_an_incomplete_process_group(extra, message, tmp_path, capsys):
    t0 = time.process_time()
    assert main(["montecarlo", "--n", "4", "--out", str(tmp_path / "mc"), *extra]) == 2
    assert time.process_time() - t0 < 0.5
    assert capsys.readouterr().err == f"jaxflex montecarlo: error: {message}\n"
    assert not (tmp_path / "mc").exists()


def test_montecarlo_joins_the_coordinator_and_only_process_0_writes(tmp_path, monkeypatch,
                                                                     capsys):
    """A process other than 0 joins ``jax.distributed`` before any computation, runs
    the same Monte Carlo, and neither creates nor writes ``--out``."""
    import jax

    from jaxflex import _montecarlo

    calls = []
    monkeypatch.setattr(jax.distributed, "initialize",
                        lambda **kwargs: calls.append(("initialize", kwargs)))
    monkeypatch.setattr(_montecarlo, "monte_carlo",
                        lambda robot, controller, n, **kwargs: calls.append(("run", n,
                                                                            kwargs)))
    out = tmp_path / "mc"
    argv = ["montecarlo", "--n", "6", "--out", str(out), "--coordinator", "10.0.0.1:8476",
            "--num-processes", "3", "--process-id", "2"]
    assert main(argv) == 0
    assert calls[0] == ("initialize", dict(coordinator_address="10.0.0.1:8476",
                                           num_processes=3, process_id=2))
    assert calls[1][:2] == ("run", 6) and calls[1][2]["progress"] is False
    assert not out.exists()
    assert capsys.readouterr().out == "process 2 of 3: done; process 0 writes the results\n"
