"""XLA:CPU settings of jaxflex's programs. No JAX import, so it can run before JAX starts.

Two settings, both measured on the paper robot (their A/B runs are in
benchmarks/archive/RESULTS-2026-12-14.md), both switched off with
``JAXFLEX_XLA_FLAGS=0``, and neither applied where the user's own ``XLA_FLAGS`` names
the flag:

* **the plain scheduler**, for every program (``XLA_FLAGS``, added by
  :func:`jaxflex.configure`): ``--xla_cpu_enable_concurrency_optimized_scheduler=false``.
  The right-hand side is about a hundred tiny kernels, and running them side by side
  costs more in synchronization than it gains.
* **the classic elemental code generator**, for the forward simulation programs only
  (``simulate``, ``simulate_batch``, ``monte_carlo``), as a per-program compiler
  option: ``xla_cpu_use_fusion_emitters = False`` instead of XLA:CPU's MLIR fusion
  emitters. It compiles them faster, with the same run time and the same results to
  the last digit. It is not set for gradient programs (the tuner's): there the
  classic generator compiles no faster and makes a gradient step slower. Verified on
  jaxlib 0.10 only, so set only there: XLA rejects an option it does not know.

It also holds what :func:`jaxflex.configure`'s ``cpu_devices`` reads: the cores this
process may use (:func:`usable_cores`) and the device count the user's own
``XLA_FLAGS`` sets (:func:`user_device_count`).
"""

from __future__ import annotations

import importlib.metadata
import os

#: ``(flag, value, lo, hi)``: added to ``XLA_FLAGS`` for jaxlib versions in [lo, hi).
CPU_FLAGS = (("xla_cpu_enable_concurrency_optimized_scheduler", "false", (0, 5), (99, 0)),)

#: ``(option, value, lo, hi)``: compiler options of the forward simulation programs.
_FORWARD_OPTIONS = (("xla_cpu_use_fusion_emitters", False, (0, 10), (0, 11)),)


def jaxlib_version() -> tuple[int, int] | None:
    try:
        return tuple(int(x) for x in importlib.metadata.version("jaxlib").split(".")[:2])
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return None


def _applicable(table):
    if os.environ.get("JAXFLEX_XLA_FLAGS", "1") == "0":
        return []
    version = jaxlib_version()
    if version is None:
        return []
    user = os.environ.get("XLA_FLAGS", "")
    return [(name, value) for name, value, lo, hi in table
            if name not in user and lo <= version < hi]


def set_cpu_flags() -> None:
    """Add :data:`CPU_FLAGS` to ``XLA_FLAGS``. XLA reads it when its CPU backend starts,
    so this only takes effect if jaxflex is imported before JAX computes anything."""
    added = [f"--{name}={value}" for name, value in _applicable(CPU_FLAGS)]
    if added:
        os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), *added]).strip()


#: The XLA flag that sets how many devices XLA:CPU exposes.
DEVICE_COUNT_FLAG = "xla_force_host_platform_device_count"


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity where the OS reports one
    (a container or ``taskset`` can allow fewer than the machine has), else
    ``os.cpu_count()``."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no sched_getaffinity (macOS, Windows)
        return os.cpu_count() or 1


def user_device_count() -> int | None:
    """The device count the user's ``XLA_FLAGS`` sets with :data:`DEVICE_COUNT_FLAG`
    (the last one named wins, as in XLA), or None where it names none (0 where the
    value is not an integer: XLA then refuses it itself)."""
    count = None
    for flag in os.environ.get("XLA_FLAGS", "").split():
        name, _, value = flag.lstrip("-").partition("=")
        if name == DEVICE_COUNT_FLAG:
            try:
                count = int(value)
            except ValueError:
                count = 0
    return count


#: The compiler options of the forward simulation programs (``None``: XLA's defaults);
#: pass as ``jax.jit(..., compiler_options=FORWARD_COMPILER_OPTIONS)``.
FORWARD_COMPILER_OPTIONS = dict(_applicable(_FORWARD_OPTIONS)) or None


def at_top_level() -> bool:
    """Whether JAX is tracing nothing now: JAX accepts ``compiler_options`` only on a
    top-level ``jit``, so a forward program called inside a user's ``jit``, ``vmap`` or
    ``grad`` (or inside monte_carlo's own program) takes its caller's options.

    JAX has no public test for this; its internal one exists in the jaxlib versions
    :data:`FORWARD_COMPILER_OPTIONS` is set for, and without it no option is used.
    """
    if FORWARD_COMPILER_OPTIONS is None:
        return False
    try:
        from jax._src.core import trace_state_clean
    except ImportError:
        return False
    return bool(trace_state_clean())
