"""Argument validation shared by every public entry point.

Every check raises ``ValueError`` *outside* jit, before anything compiles or
integrates, in one style that names the field, the offending value and what was
expected::

    <field> = <value>; expected <what>
    <field> has shape <shape>; expected <shape>       (shapes)
    <field> is a <type>; expected <what>              (types)

Values that are tracers (inside a user's ``jit``/``vmap``/``grad``) cannot be
inspected and are skipped by the array checks (:func:`check_finite`,
:func:`check_positive`, :func:`check_in_range`); shapes are still checked, because
shapes are static. The scalar checks (:func:`check_number`, :func:`check_int`) are for
Python-level options (times, counts, sizes) and return the value as ``float``/``int``.
The command line's argparse types (``jaxflex/cli/_main.py``) phrase their ranges with
:func:`expected_number` and :func:`expected_int`, so a flag and the argument it sets
are refused with the same words.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path
from typing import NoReturn

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when ``x`` holds values we can inspect now (not a tracer)."""
    return not isinstance(x, jax.core.Tracer)


def show(value) -> str:
    """``value`` as an error message shows it: scalars by ``repr``, arrays on one line."""
    if value is None or type(value) in (str, bytes, bool, int, float):
        return repr(value)
    try:
        arr = np.asarray(value)
    except Exception:  # a ragged list or an object NumPy cannot hold
        return repr(value)
    if arr.dtype == object:
        return repr(value)
    if arr.ndim == 0:
        return repr(arr.item())
    text = np.array2string(arr, precision=6, threshold=12)
    return text.replace("\n", " ")


def fail(name: str, value, expected: str) -> NoReturn:
    """Raise ``ValueError("<name> = <value>; expected <expected>")``."""
    raise ValueError(f"{name} = {show(value)}; expected {expected}")


def _bounds(low, high, low_open, high_open) -> str:
    parts = []
    if low > -math.inf:
        parts.append(f"{'>' if low_open else '>='} {low:g}")
    if high < math.inf:
        parts.append(f"{'<' if high_open else '<='} {high:g}")
    return " and ".join(parts)


def expected_number(low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
                    high_open: bool = False) -> str:
    """The words for a finite number in a range: ``"a finite number > 0 and <= 1"``."""
    bounds = _bounds(low, high, low_open, high_open)
    return "a finite number" + (" " + bounds if bounds else "")


def expected_int(minimum: int, maximum: int | None = None) -> str:
    """The words for an integer in a range: ``"an integer >= 1"``, ``"an integer in [0, 9]"``."""
    return (f"an integer >= {minimum}" if maximum is None
            else f"an integer in [{minimum}, {maximum}]")


def _with_note(expected: str, note: str | None) -> str:
    return expected if not note else f"{expected} ({note})"


def check_shape(name: str, x, shape: tuple[int, ...]) -> None:
    """Raise ``ValueError`` unless ``x`` has exactly ``shape``."""
    got = tuple(np.shape(x))
    if got != tuple(shape):
        raise ValueError(f"{name} has shape {got}; expected {tuple(shape)}")


def check_instance(name: str, value, types, expected: str) -> None:
    """Raise ``ValueError`` unless ``isinstance(value, types)``; ``expected`` names them."""
    if not isinstance(value, types):
        kind = type(value).__name__
        article = "an" if kind[:1].lower() in "aeiou" else "a"
        raise ValueError(f"{name} is {article} {kind}; expected {expected}")


def check_finite(name: str, x) -> None:
    """Raise ``ValueError`` if a concrete ``x`` contains NaN or inf."""
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    if not np.all(np.isfinite(arr)):
        if arr.ndim == 0:
            fail(name, arr, "a finite number")
        where = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        fail(name, arr, f"finite numbers (entry {where} is {show(arr[where])})")


def check_positive(name: str, x, *, allow_zero: bool = False, note: str | None = None) -> None:
    """Raise ``ValueError`` unless every entry of a concrete ``x`` is finite and > 0 (>= 0)."""
    check_in_range(name, x, 0.0, low_open=not allow_zero, note=note)


def check_in_range(name: str, x, low: float = -math.inf, high: float = math.inf, *,
                   low_open: bool = False, high_open: bool = False,
                   note: str | None = None) -> None:
    """Raise ``ValueError`` unless every entry of a concrete ``x`` is finite and in range.

    ``low_open``/``high_open`` exclude the bound itself; ``note`` (a unit, or why the
    range) follows the expectation in parentheses.
    """
    check_finite(name, x)
    if not is_concrete(x):
        return
    arr = np.asarray(x)
    ok = (arr > low if low_open else arr >= low) & (arr < high if high_open else arr <= high)
    if not np.all(ok):
        expected = expected_number(low, high, low_open=low_open, high_open=high_open)
        if arr.ndim:
            expected = "every entry " + expected.removeprefix("a ")
        fail(name, arr, _with_note(expected, note))


#: A weight matrix is symmetric when ``max |X - X^T| <= SYM_RTOL * max(1, max |X|)``, and
#: positive semidefinite when its smallest eigenvalue is ``>= -PSD_RTOL * max(1, max |eig|)``:
#: the LQR's Riccati solve takes ``(X + X^T) / 2`` and is accurate to these sizes.
SYM_RTOL = 1e-8
PSD_RTOL = 1e-8


def check_symmetric(name: str, X) -> None:
    """Raise ``ValueError`` unless a concrete square ``X`` is symmetric (``SYM_RTOL``)."""
    if not is_concrete(X):
        return
    Xn = np.asarray(X, dtype=float)
    asym = float(np.max(np.abs(Xn - Xn.T), initial=0.0))
    tol = SYM_RTOL * max(1.0, float(np.max(np.abs(Xn), initial=0.0)))
    if asym > tol:
        raise ValueError(f"{name} has max |{name} - {name}^T| = {asym:.3g} (tolerance "
                         f"{tol:.3g}); expected a symmetric matrix")


def check_semidefinite(name: str, X) -> None:
    """Raise ``ValueError`` unless a concrete symmetric ``X`` is positive semidefinite."""
    if not is_concrete(X) or np.size(X) == 0:
        return
    Xn = np.asarray(X, dtype=float)
    lam = np.linalg.eigvalsh(0.5 * (Xn + Xn.T))
    tol = PSD_RTOL * max(1.0, float(np.max(np.abs(lam))))
    if lam[0] < -tol:
        raise ValueError(f"{name} has smallest eigenvalue {lam[0]:.6g} (tolerance {-tol:.3g}); "
                         "expected a positive semidefinite matrix")


def check_definite(name: str, X) -> None:
    """Raise ``ValueError`` unless a concrete symmetric ``X`` (m x m) is positive definite:
    its smallest eigenvalue above ``m eps`` times its largest (invertible in float64)."""
    if not is_concrete(X) or np.size(X) == 0:
        return
    Xn = np.asarray(X, dtype=float)
    lam = np.linalg.eigvalsh(0.5 * (Xn + Xn.T))
    if not lam[0] > lam.size * np.finfo(float).eps * max(float(lam[-1]), 0.0):
        raise ValueError(f"{name} has eigenvalues in [{lam[0]:.6g}, {lam[-1]:.6g}]; expected a "
                         "positive definite matrix")


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_))


def check_number(name: str, value, low: float = -math.inf, high: float = math.inf, *,
                 low_open: bool = False, high_open: bool = False,
                 note: str | None = None) -> float:
    """A Python or NumPy real scalar (not a bool), finite and in range, as ``float``."""
    if not (_is_real(value) and math.isfinite(value)
            and (value > low if low_open else value >= low)
            and (value < high if high_open else value <= high)):
        expected = expected_number(low, high, low_open=low_open, high_open=high_open)
        fail(name, value, _with_note(expected, note))
    return float(value)


def check_int(name: str, value, minimum: int, maximum: int | None = None, *,
              note: str | None = None) -> int:
    """A Python or NumPy integer (not a bool) ``>= minimum`` (and ``<= maximum``), as ``int``."""
    if not (isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
            and value >= minimum and (maximum is None or value <= maximum)):
        fail(name, value, _with_note(expected_int(minimum, maximum), note))
    return int(value)


def check_out_dir(name: str, out_dir) -> Path:
    """Create the folder ``out_dir`` and prove it writable; ``ValueError`` otherwise."""
    path = Path(out_dir).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".jaxflex-write-test-"):
            pass
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise ValueError(f"{name} = '{path}'; expected a writable folder ({reason})") from None
    return path


def check_state(robot, *, z=None, zd=None, u=None) -> None:
    """Shape and finiteness checks of a state ``(z, zd)`` and input ``u`` for ``robot``."""
    for name, x, size in (("z", z, robot.n), ("zd", zd, robot.n), ("u", u, robot.m)):
        if x is None:
            continue
        check_shape(name, x, (size,))
        check_finite(name, x)
