"""Process-wide settings: the one jaxflex makes at import, and :func:`configure`.

``import jaxflex`` sets one JAX option, the one the physics needs: ``jax_enable_x64``
(float64 throughout; docs/model.md). It sets nothing else: no environment variable,
no compilation cache, no XLA flag.

:func:`configure` is the explicit call for the rest, the settings a program that runs
many closed-loop simulations on a CPU wants, and what the ``jaxflex`` command line
calls first: the persistent compilation cache, equinox's NaN error mode,
single-threaded LAPACK, jaxflex's XLA:CPU flags and one XLA:CPU device per usable
core. Each one leaves a setting the user made alone.
"""

from __future__ import annotations

import os
import sys
import warnings
from typing import Literal

import jax

# The physics is computed in double precision throughout. This module is the first
# that ``jaxflex/__init__.py`` imports, so x64 is on before any other module builds
# an array.
jax.config.update("jax_enable_x64", True)

#: Where :func:`configure` puts the persistent compilation cache by default.
DEFAULT_CACHE_DIR = os.path.join(os.path.expanduser("~"), ".cache", "jaxflex", "xla")


def _set_on_error(on_error: str) -> None:
    if "equinox" not in sys.modules:
        os.environ["EQX_ON_ERROR"] = on_error
        return
    # Equinox reads EQX_ON_ERROR once, at import; each error check reads the module
    # value below when a program is traced, so setting it here reaches every program
    # traced from now on. It has no public setter.
    from equinox import _errors

    if not hasattr(_errors, "EQX_ON_ERROR"):  # pragma: no cover (another equinox)
        raise RuntimeError(
            "jaxflex.configure(on_error=...): this equinox version has no "
            "equinox._errors.EQX_ON_ERROR; set EQX_ON_ERROR before importing jaxflex"
        )
    _errors.EQX_ON_ERROR = on_error


#: The device count :func:`configure` gave JAX (``jax_num_cpu_devices``), if it gave one.
_configured_devices: int | None = None


def _cpu_device_count() -> int | None:
    """How many CPU devices JAX's started backend has (None: no CPU backend)."""
    try:
        return len(jax.devices("cpu"))
    except RuntimeError:  # pragma: no cover (a JAX built without its CPU backend)
        return None


def _set_cpu_devices(cpu_devices: int | Literal["all"]) -> None:
    """Give XLA:CPU ``cpu_devices`` devices (``"all"``: one per usable core), unless the
    user chose a count already; warn where the count cannot take effect."""
    global _configured_devices
    from jax._src import xla_bridge

    from . import _xla

    count = _xla.usable_cores() if cpu_devices == "all" else cpu_devices
    asked = "" if cpu_devices == "all" else f" = {count}"
    user = _xla.user_device_count()
    jax_value = jax.config.jax_num_cpu_devices
    if jax_value != -1 and jax_value != _configured_devices:
        user = jax_value  # the user's JAX_NUM_CPU_DEVICES or jax.config.update
        source = f"jax_num_cpu_devices = {jax_value}"
    else:
        source = f"XLA_FLAGS' --{_xla.DEVICE_COUNT_FLAG}={user}"
    if user is not None:  # the user's own count is kept
        if cpu_devices != "all" and user != count:
            warnings.warn(f"jaxflex.configure(cpu_devices{asked}): {source} is kept; "
                          "remove it to let configure set the count", stacklevel=3)
        return
    if xla_bridge.backends_are_initialized():
        have = _cpu_device_count()
        if have is not None and have != count:
            warnings.warn(
                f"jaxflex.configure(cpu_devices{asked}): JAX's backend has started already, "
                f"with {have} CPU device(s), so the {count} requested cannot take effect; "
                "call jaxflex.configure() before the first JAX computation",
                stacklevel=3)
        return
    jax.config.update("jax_num_cpu_devices", count)
    _configured_devices = count


def configure(
    *,
    compilation_cache: bool | str | os.PathLike = True,
    xla_flags: bool = True,
    lapack_threads: int | None = 1,
    on_error: Literal["raise", "nan"] | None = "nan",
    cpu_devices: int | Literal["all"] | None = "all",
) -> None:
    """Settings for running many simulations on a CPU; the ``jaxflex`` command calls it.

    Call it once, early: after ``import jaxflex`` and before the first simulation
    (JAX reads the XLA flags and the CPU device count when its CPU backend starts, at
    the first computation, and equinox's error mode is read when a program is
    traced). A setting the user made already (an environment variable, a JAX option)
    is kept. With ``jax.distributed``, call it before or after
    ``jax.distributed.initialize()``, but before the first computation: the device
    count is then per process.

    Args:
        compilation_cache: JAX's persistent compilation cache, so that the second run
            of a program does not compile it again: ``True`` puts it in
            ``$JAXFLEX_CACHE_DIR`` or :data:`DEFAULT_CACHE_DIR`, a path puts it
            there, ``False`` leaves JAX's setting. Skipped where
            ``jax_compilation_cache_dir`` is set already or
            ``JAXFLEX_COMPILATION_CACHE=0``.
        xla_flags: add jaxflex's XLA:CPU flags to ``XLA_FLAGS`` (``jaxflex/_xla.py``:
            the plain scheduler; a flag the user's ``XLA_FLAGS`` names is left alone,
            and ``JAXFLEX_XLA_FLAGS=0`` adds none).
        lapack_threads: ``OPENBLAS_NUM_THREADS`` for the LAPACK behind JAX's CPU linear
            algebra, unless set already (``None``: leave it). The matrices here are
            small (n <= 40), and threads only add synchronization. OpenBLAS reads it
            when it loads, so it reaches a LAPACK not loaded yet.
        on_error: equinox's error mode (``EQX_ON_ERROR``), unless set already.
            ``"nan"`` makes diffrax's in-graph checks return NaN instead of calling
            back to Python: a program with a host callback cannot be stored in the
            persistent cache. jaxflex checks those inputs in Python before
            integrating and reports a NaN that reaches a simulation as
            ``Status.NONFINITE``. ``None`` leaves equinox's mode.
        cpu_devices: how many devices XLA:CPU exposes (JAX's ``jax_num_cpu_devices``):
            ``"all"`` gives one per usable core (the process's CPU affinity,
            ``os.sched_getaffinity``, where the OS has one, else ``os.cpu_count()``),
            an integer that many, ``None`` leaves JAX's setting (one CPU device).
            ``simulate_batch`` and ``monte_carlo`` spread a batch over every device, so
            by default a batch uses every core, each device running its own slice.
            Kept where the user chose a count: ``XLA_FLAGS`` naming
            ``--xla_force_host_platform_device_count``, or ``jax_num_cpu_devices`` /
            ``JAX_NUM_CPU_DEVICES`` set already (a warning says so when an integer
            asked for another count). JAX fixes the count when its backend starts, at
            the first computation: called later, ``configure`` changes nothing and
            warns if the count differs. The device count fixes how a batch is split,
            and monte_carlo's results agree bitwise only for the same device count
            (``jaxflex/_montecarlo.py``, "Determinism").

    Raises:
        ValueError: a bad argument (named, with the value and what is expected).
    """
    if not isinstance(compilation_cache, (bool, str, os.PathLike)):
        raise ValueError(f"compilation_cache = {compilation_cache!r}; expected a bool or a path")
    if lapack_threads is not None and (
        isinstance(lapack_threads, bool) or not isinstance(lapack_threads, int)
        or lapack_threads < 1
    ):
        raise ValueError(f"lapack_threads = {lapack_threads!r}; expected an integer >= 1 or None")
    if on_error not in ("raise", "nan", None):
        raise ValueError(f"on_error = {on_error!r}; expected 'raise', 'nan' or None")
    if cpu_devices not in ("all", None) and (
        isinstance(cpu_devices, bool) or not isinstance(cpu_devices, int) or cpu_devices < 1
    ):
        raise ValueError(f"cpu_devices = {cpu_devices!r}; expected an integer >= 1, 'all' "
                         "or None")

    if on_error is not None and "EQX_ON_ERROR" not in os.environ:
        _set_on_error(on_error)
    if lapack_threads is not None:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", str(lapack_threads))
    if xla_flags:
        from . import _xla

        _xla.set_cpu_flags()
    if cpu_devices is not None:
        _set_cpu_devices(cpu_devices)
    if compilation_cache is not False:
        if (os.environ.get("JAXFLEX_COMPILATION_CACHE", "1") != "0"
                and jax.config.jax_compilation_cache_dir is None):
            path = (os.environ.get("JAXFLEX_CACHE_DIR", DEFAULT_CACHE_DIR)
                    if compilation_cache is True else os.fspath(compilation_cache))
            jax.config.update("jax_compilation_cache_dir", path)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
