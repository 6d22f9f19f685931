"""What ``import jaxflex`` sets (x64 only) and what :func:`jaxflex.configure` sets."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import jaxflex as jf

_SETTINGS = ("XLA_FLAGS", "EQX_ON_ERROR", "OPENBLAS_NUM_THREADS")
_PROBE = """
import json, os, sys
import jaxflex, jax
{call}
from equinox import _errors
print(json.dumps(dict(env={{k: os.environ.get(k) for k in {names!r}}},
                      x64=jax.config.jax_enable_x64,
                      cache=jax.config.jax_compilation_cache_dir,
                      on_error=_errors.EQX_ON_ERROR,
                      matplotlib="matplotlib" in sys.modules)))
"""


def _run(call="", **env):
    base = {k: v for k, v in os.environ.items()
            if k not in _SETTINGS and not k.startswith(("JAXFLEX_", "JAX_COMPILATION"))}
    code = _PROBE.format(call=call, names=_SETTINGS)
    out = subprocess.run([sys.executable, "-c", code], env={**base, **env},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_sets_x64_and_nothing_else():
    got = _run()
    assert got["x64"] is True
    assert got["env"] == dict.fromkeys(_SETTINGS)
    assert got["cache"] is None and got["on_error"] == "raise"
    assert got["matplotlib"] is False  # plotting loads on first use


def test_configure_sets_the_cli_settings(tmp_path):
    got = _run(f"jaxflex.configure(compilation_cache={str(tmp_path)!r})")
    assert got["env"]["OPENBLAS_NUM_THREADS"] == "1"
    assert got["on_error"] == "nan"  # equinox imported already: its module value
    assert got["cache"] == str(tmp_path)
    assert "--xla_cpu_enable_concurrency_optimized_scheduler=false" in (
        got["env"]["XLA_FLAGS"] or "--xla_cpu_enable_concurrency_optimized_scheduler=false")


def test_configure_keeps_the_user_s_settings(tmp_path):
    got = _run("jaxflex.configure()", EQX_ON_ERROR="raise", OPENBLAS_NUM_THREADS="3",
               JAXFLEX_COMPILATION_CACHE="0")
    assert got["on_error"] == "raise" and got["env"]["OPENBLAS_NUM_THREADS"] == "3"
    assert got["cache"] is None


_DEVICES_PROBE = """
import json, os, warnings
import jaxflex, jax
{before}
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    {call}
print(json.dumps(dict(devices=len(jax.devices()), cores=len(os.sched_getaffinity(0)),
                      warnings=[str(w.message) for w in caught])))
"""


def _devices(call="jaxflex.configure(compilation_cache=False)", before="", **env):
    base = {k: v for k, v in os.environ.items()
            if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES", "JAX_PLATFORMS")}
    code = _DEVICES_PROBE.format(call=call, before=before)
    out = subprocess.run([sys.executable, "-c", code], env={**base, "JAX_PLATFORMS": "cpu",
                                                              **env},
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_leaves_the_device_count_and_configure_gives_one_device_per_core():
    assert _devices(call="pass")["devices"] == 1  # import jaxflex alone: JAX's default
    got = _devices()
    assert got["devices"] == got["cores"] and got["warnings"] == []
    got = _devices("jaxflex.configure(compilation_cache=False, cpu_devices=3)")
    assert got["devices"] == 3 and got["warnings"] == []
    assert _devices("jaxflex.configure(compilation_cache=False, cpu_devices=None)")[
        "devices"] == 1


def test_configure_keeps_the_user_s_device_count():
    flags = "--xla_force_host_platform_device_count=3"
    got = _devices(XLA_FLAGS=flags)
    assert got["devices"] == 3 and got["warnings"] == []  # the default yields silently
    got = _devices("jaxflex.configure(compilation_cache=False, cpu_devices=2)", XLA_FLAGS=flags)
    assert got["devices"] == 3
    assert got["warnings"] == [
        f"jaxflex.configure(cpu_devices = 2): XLA_FLAGS' {flags} is kept; remove it to let "
        "configure set the count"]
    got = _devices(JAX_NUM_CPU_DEVICES="3")
    assert got["devices"] == 3 and got["warnings"] == []


def test_configure_says_when_the_backend_has_started_already():
    got = _devices("jaxflex.configure(compilation_cache=False, cpu_devices=2)",
                   before="jax.numpy.zeros(1).block_until_ready()")
    assert got["devices"] == 1
    assert len(got["warnings"]) == 1 and got["warnings"][0].startswith(
        "jaxflex.configure(cpu_devices = 2): JAX's backend has started already, with 1 CPU "
        "device(s), so the 2 requested cannot take effect")


@pytest.mark.parametrize("kwargs, match", [
    (dict(lapack_threads=0), r"^lapack_threads = 0; expected an integer >= 1 or None$"),
    (dict(on_error="warn"), r"^on_error = 'warn'; expected 'raise', 'nan' or None$"),
    (dict(compilation_cache=3), r"^compilation_cache = 3; expected a bool or a path$"),
    (dict(cpu_devices=0), r"^cpu_devices = 0; expected an integer >= 1, 'all' or None$"),
    (dict(cpu_devices=True), r"^cpu_devices = True; expected an integer >= 1, 'all' or None$"),
    (dict(cpu_devices="max"), r"^cpu_devices = 'max'; expected an integer >= 1, 'all' or "
                              r"None$"),
    (dict(cpu_devices=2.0), r"^cpu_devices = 2.0; expected an integer >= 1, 'all' or None$"),
])
def test_configure_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.configure(**kwargs)
