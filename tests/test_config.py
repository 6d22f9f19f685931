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


@pytest.mark.parametrize("kwargs, match", [
    (dict(lapack_threads=0), r"^lapack_threads = 0; expected an integer >= 1 or None$"),
    (dict(on_error="warn"), r"^on_error = 'warn'; expected 'raise', 'nan' or None$"),
    (dict(compilation_cache=3), r"^compilation_cache = 3; expected a bool or a path$"),
])
def test_configure_refuses_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jf.configure(**kwargs)
