"""Input validation shared by every public entry point.

Structure and range errors are raised as ``ValueError`` *outside* jit, naming the
field, the offending value and what was expected. Values that are tracers (inside
a user's ``jit``/``vmap``/``grad``) cannot be inspected and are skipped: shapes are
still checked, because shapes are static.
"""

from __future__ import annotations

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds values we can inspect now (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def _show(value) -> str:
    arr = np.asarray(value)
    if arr.ndim == 0:
        return repr(arr.item())
    text = np.array2string(arr, precision=6, threshold=12)
    return text.replace("\n", " ")


def check_shape(name: str, x, shape: tuple[int, ...]) -> None:
    """Raise ``ValueError`` unless ``x`` has exactly ``shape``."""
    got = tuple(np.shape(x))
    if got != tuple(shape):
        raise ValueError(f"{name} has shape {got}, expected {tuple(shape)}")


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` if a concrete ``x`` contains NaN or inf."""
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))
        where = tuple(int(i) for i in bad[0]) if arr.ndim else ()
        raise ValueError(
            f"{name} = {_show(arr)} contains a non-finite value (at index {where}); "
            "expected finite numbers"
        )


def check_positive(name: str, x, *, allow_zero: bool = False) -> None:
    """Raise ``ValueError`` unless every entry of a concrete ``x`` is finite and > 0 (>= 0)."""
    check_finite(name, x)
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    ok = arr >= 0 if allow_zero else arr > 0
    if not np.all(ok):
        expected = "non-negative" if allow_zero else "strictly positive"
        raise ValueError(f"{name} = {_show(arr)} must be {expected}")


def check_state(robot, *, z=None, zd=None, u=None) -> None:
    """Shape and finiteness checks of a state ``(z, zd)`` and input ``u`` for ``robot``."""
    for name, x, size in (("z", z, robot.n), ("zd", zd, robot.n), ("u", u, robot.m)):
        if x is None:
            continue
        check_shape(name, x, (size,))
        check_finite(name, x)
