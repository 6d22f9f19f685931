"""Clamped–free (cantilever) assumed modes, docs/model.md §2.

The j-th mode of a link of length ``l`` is ``Phi_j(xi) = phi_j(xi / l)`` with the
dimensionless shape

    phi_j(s) = cosh(lam_j s) - cos(lam_j s) - sig_j (sinh(lam_j s) - sin(lam_j s)),

normalized so that ``int_0^1 phi_j^2 ds = 1`` (hence ``int_0^l Phi_j^2 dxi = l`` and
``|Phi_j(l)| = 2``). The hyperbolic part is evaluated in the cancellation-free form

    cosh x - sig sinh x = 1/2 [(1 - sig) e^x + (1 + sig) e^-x],
    (1 - sig) = (sin lam - cos lam - e^-lam) / (sinh lam + sin lam),

in which ``(1 - sig) e^x`` is written with ``e^(x - lam)`` so that nothing overflows
and nothing cancels; this keeps every mode accurate to ~1e-14 up to ``n_e = 10``.

Everything that depends only on the roots ``lam_j`` (not on a link's length, mass or
stiffness) is computed once in NumPy and cached: the roots, ``sig_j`` and the
dimensionless modal inertia integrals. Functions of a length are JAX functions so
that lengths and actuator stations stay differentiable.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from ._checks import check_finite, check_int, check_positive, check_shape, is_concrete, show


def _check_n_modes(n_modes) -> None:
    check_int("n_modes", n_modes, 0)


def _check_station(xi, length) -> None:
    """``length`` a positive scalar, ``xi`` finite and on the link (concrete values only)."""
    check_shape("length", length, ())
    check_positive("length", length, note="m")
    check_finite("xi", xi)
    if not (is_concrete(xi) and is_concrete(length)):
        return
    x, ell = np.asarray(xi, dtype=np.float64), float(length)
    slack = 1e-12 * ell  # rounding of a station computed as a fraction of the length
    if x.size and not (x.min() >= -slack and x.max() <= ell + slack):
        raise ValueError(
            f"xi = {show(x)} m is outside the link; expected 0 <= xi <= length = "
            f"{show(ell)} m"
        )


def cantilever_roots(n_modes: int) -> np.ndarray:
    """The first ``n_modes`` roots of ``cos(x) cosh(x) = -1`` (1.875104, 4.694091, ...).

    Solved by Newton's method on ``f(x) = cos x + 1 / cosh x`` (the same roots,
    without the exponential growth) from the asymptotic guess ``(j - 1/2) pi``.

    Raises:
        ValueError: ``n_modes`` is not an integer >= 0.
    """
    _check_n_modes(n_modes)
    return _cantilever_roots(int(n_modes))


@functools.cache
def _cantilever_roots(n_modes: int) -> np.ndarray:
    roots = []
    for j in range(1, n_modes + 1):
        x = (j - 0.5) * np.pi
        for _ in range(100):
            f = np.cos(x) + 1.0 / np.cosh(x)
            df = -np.sin(x) - np.tanh(x) / np.cosh(x)
            step = f / df
            x -= step
            if abs(step) < 1e-15 * x:
                break
        roots.append(x)
    return np.asarray(roots, dtype=np.float64)


def _coefficients(lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sig_j`` and ``(1 - sig_j) e^lam_j``, both free of overflow and cancellation (NumPy)."""
    em = np.exp(-lam)
    den = 0.5 * (1.0 - em * em) + np.sin(lam) * em  # (sinh lam + sin lam) e^-lam
    sig = (0.5 * (1.0 + em * em) + np.cos(lam) * em) / den  # (cosh lam + cos lam) / (sinh + sin)
    one_minus_sig_scaled = (np.sin(lam) - np.cos(lam) - em) / den  # (1 - sig) e^lam
    return sig, one_minus_sig_scaled


def _shape_derivatives(s, lam, order):
    """d^order/dx^order of the dimensionless mode at ``x = lam * s`` (without lam^order).

    ``s``: (..., 1) or broadcastable positions in [0, 1]; ``lam``: (n_e,) roots.
    Returns an array of shape broadcast(s, lam).
    """
    sig, a = _coefficients(lam)
    x = lam * s
    ep = 0.5 * a * jnp.exp(x - lam)  # 1/2 (1 - sig) e^x, bounded for x <= lam
    en = 0.5 * (1.0 + sig) * jnp.exp(-x)  # 1/2 (1 + sig) e^-x
    c, sn = jnp.cos(x), jnp.sin(x)
    order = order % 4
    if order == 0:
        return ep + en - c + sig * sn
    if order == 1:
        return ep - en + sn + sig * c
    if order == 2:
        return ep + en + c - sig * sn
    return ep - en - sn - sig * c


def mode_shape(xi, length, n_modes: int):
    """Mode shapes ``Phi_j(xi)`` of a cantilever of length ``length`` (dimensionless, m/m).

    Args:
        xi: arc length(s) along the link, m; any shape ``(...)``.
        length: link length, m (scalar).
        n_modes: number of modes (static).

    Returns:
        Array ``(..., n_modes)`` of ``Phi_j(xi)``.

    Raises:
        ValueError: ``n_modes`` is not an integer >= 0, ``length`` is not a positive
            scalar, or a concrete ``xi`` is not finite or lies outside ``[0, length]``.
    """
    _check_station(xi, length)
    lam = cantilever_roots(n_modes)
    s = jnp.asarray(xi)[..., None] / length
    return _shape_derivatives(s, lam, 0)


def mode_slope(xi, length, n_modes: int):
    """Slopes ``Phi_j'(xi) = dPhi_j/dxi``, 1/m; shape ``(..., n_modes)``.

    Raises:
        ValueError: as :func:`mode_shape`.
    """
    _check_station(xi, length)
    lam = cantilever_roots(n_modes)
    s = jnp.asarray(xi)[..., None] / length
    return _shape_derivatives(s, lam, 1) * (lam / length)


def mode_curvature(xi, length, n_modes: int):
    """Curvatures ``Phi_j''(xi)``, 1/m²; shape ``(..., n_modes)``.

    Raises:
        ValueError: as :func:`mode_shape`.
    """
    _check_station(xi, length)
    lam = cantilever_roots(n_modes)
    s = jnp.asarray(xi)[..., None] / length
    return _shape_derivatives(s, lam, 2) * (lam / length) ** 2


def _np_shape(s, lam):
    sig, a = _coefficients(lam)
    x = lam * s
    return 0.5 * a * np.exp(x - lam) + 0.5 * (1 + sig) * np.exp(-x) - np.cos(x) + sig * np.sin(x)


@functools.cache
def modal_integrals(n_modes: int, n_quad: int = 128) -> np.ndarray:
    """Dimensionless Gram matrix of the basis ``(1, s, phi_1(s), .., phi_ne(s))`` on [0, 1].

    ``G[a, b] = int_0^1 f_a(s) f_b(s) ds``. A link's inertia integrals follow as
    ``int_0^l rho f_a f_b dxi = m * D G D`` with ``D = diag(1, l, 1, .., 1)``.
    Computed once (Gauss–Legendre, exact to rounding for these smooth integrands)
    and cached; the result is a NumPy constant folded into compiled code.
    """
    lam = cantilever_roots(n_modes)
    nodes, weights = np.polynomial.legendre.leggauss(n_quad)
    s = 0.5 * (nodes + 1.0)
    w = 0.5 * weights
    basis = [np.ones_like(s), s] + [_np_shape(s, lam_j) for lam_j in lam]
    f = np.stack(basis)  # (2 + n_e, n_quad)
    return (f * w) @ f.T
