"""The stabilizer phase's solver: explicit steps while they are stable, implicit ones
once the fast modes would bound them.

After the switch the closed loop is stable, with fast, damped modes (the composite
LQR's flexible modes have eigenvalues near -200 ± 480j on the paper robot) and
slower, lightly damped ones. For a while after the switch the slower modes ring and
set the step for accuracy, and an explicit step (6 right-hand-side evaluations for
Tsit5) is the cheapest. Once they have decayed, the accuracy would allow long steps,
but an explicit method stays at its stability limit ``|h λ_max| ≈ 3``; an implicit
(L-stable) one does not.

:class:`StiffSwitch` takes each step with one of two Runge–Kutta methods of the same
order: the explicit one (default Tsit5's tableau) while the step is shorter than a
fraction (``safety``) of the explicit method's stability limit along the Jacobian's
dominant eigenvalue, the implicit ESDIRK (default Kvaerno5's tableau) beyond it. Its stage equations
``Y = r + h γ f(t, Y)`` are solved by chord iterations with one matrix,
``(I - h γ L) ΔY = -(Y - r - h γ f(t, Y))`` with a Jacobian ``L`` reused from step to
step: a fixed number of iterations per stage (each one right-hand-side evaluation
and one product with the inverse) and one inversion per step. The iteration converges to
the ESDIRK's own stage values whatever ``L`` is (``L`` only sets how fast); where it
contracts too slowly, the step is taken again with the Jacobian at its start, which
later steps reuse. The distance left to each stage's solution (the contraction
rate over one minus it, times the last correction) is added to the error estimate,
so a step whose iteration has not converged is rejected by the step controller.

``L`` (first at the start of the solve) and the dominant eigenvalue (by power
iteration on it) are held out of differentiation, as diffrax holds its implicit
solvers' Jacobians, and so are the convergence measures (they set only the error
estimate, which diffrax's step controller does not differentiate, and the choice of a
fresh Jacobian).

Under ``vmap`` each sample chooses its own kind of step and its own Jacobian refresh:
the explicit and the implicit branch each run (``lax.cond``) when at least one
sample of the batch needs it, and every result is selected per sample, so that a
sample's steps are the same whatever the other samples of its batch. The samples
that discard the implicit branch's values run it with a step whose stage matrix is
regular, so that those values and their (zero) cotangents stay finite: a sample that
has already reached the end (a zero step, while others go on) adds no NaN to the
reverse pass. The linear algebra is elementwise (``jaxflex._linalg``): no LAPACK
call, so the solver is safe under ``vmap`` on a CPU with several devices.

Dense output is the cubic Hermite interpolant of the step's end values and slopes;
the slope at the end of a step is the next step's first stage.

The coefficients are diffrax's (``diffrax.Tsit5.tableau``, ``diffrax.Kvaerno5.tableau``).
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._linalg import _eliminate, matvec

_EXPLICIT = {"tsit5": diffrax.Tsit5, "dopri5": diffrax.Dopri5}
_IMPLICIT = {"kvaerno3": diffrax.Kvaerno3, "kvaerno4": diffrax.Kvaerno4,
             "kvaerno5": diffrax.Kvaerno5}


def _stage_matrix(tableau):
    """``(c, a, b, e)``: stage times (s,), the full (s, s) stage matrix (the implicit
    diagonal included), the weights and the error weights, as NumPy arrays."""
    s = len(tableau.c) + 1
    a = np.zeros((s, s))
    for i, row in enumerate(tableau.a_lower, start=1):
        a[i, :i] = row
    if tableau.a_diagonal is not None:
        a[np.diag_indices(s)] = tableau.a_diagonal
    return np.concatenate([[0.0], tableau.c]), a, np.asarray(tableau.b_sol), \
        np.asarray(tableau.b_error)


def stability_boundary(tableau, angles) -> np.ndarray:
    """Per direction ``angle`` (rad), the radius where the boundary of an explicit
    tableau's stability region crosses the ray ``r e^(i angle)`` (its first exit)."""
    _, a, b, _ = _stage_matrix(tableau)
    # R(z) = 1 + sum_k z^k b A^(k-1) 1 for an explicit (nilpotent) stage matrix A.
    coef, v = [1.0], np.ones(a.shape[0])
    for _ in range(a.shape[0]):
        coef.append(float(b @ v))
        v = a @ v
    r = np.linspace(1e-3, 10.0, 10_000)
    z = r[None, :] * np.exp(1j * np.asarray(angles))[:, None]
    inside = np.cumprod(np.abs(np.polyval(coef[::-1], z)) <= 1.0 + 1e-12, axis=1)
    return r[np.maximum(inside.sum(axis=1) - 1, 0)]


_ANGLES = np.linspace(0.5 * np.pi, np.pi, 181)
_BOUNDARIES: dict = {}


def _boundary_table(name: str) -> np.ndarray:
    if name not in _BOUNDARIES:
        _BOUNDARIES[name] = stability_boundary(_EXPLICIT[name].tableau, _ANGLES)
    return _BOUNDARIES[name]


def _dominant_eigenvalue(L, iterations=60):
    """The eigenvalue of ``L`` of largest modulus, by power iteration: after the
    iterations, ``L² x ≈ α L x + β x`` is fitted (least squares) and ``λ`` is the larger
    root of ``λ² = α λ + β``, so that a dominant complex pair is found as well as a
    real eigenvalue."""
    x = jnp.ones(L.shape[0]) / np.sqrt(L.shape[0])

    def body(x, _):
        v = L @ x
        norm = jnp.linalg.norm(v)
        return v / jnp.where(norm > 0, norm, 1.0), None

    x, _ = jax.lax.scan(body, x, None, length=iterations)
    u = L @ x
    w = L @ u
    g = jnp.array([[u @ u, u @ x], [u @ x, x @ x]])
    rhs = jnp.array([u @ w, x @ w])
    det = g[0, 0] * g[1, 1] - g[0, 1] ** 2
    alpha = (g[1, 1] * rhs[0] - g[0, 1] * rhs[1]) / det
    beta = (g[0, 0] * rhs[1] - g[0, 1] * rhs[0]) / det
    half = (0.5 * alpha).astype(jnp.complex128)
    root = jnp.sqrt((0.25 * alpha**2 + beta).astype(jnp.complex128))
    lam = jnp.where(jnp.abs(half + root) >= jnp.abs(half - root), half + root, half - root)
    return jnp.where(jnp.isfinite(lam), lam, jnp.linalg.norm(u).astype(jnp.complex128))


def _inverse(M):
    """``M⁻¹`` by Gauss–Jordan elimination of ``[M | I]`` with partial pivoting, then
    back substitution by rows (elementwise, no LAPACK call). A chord iteration's solve
    with it is one matrix-vector product, where a factorization's forward and back
    substitution take one small operation per entry."""
    n = M.shape[-1]
    Ab, _, _ = _eliminate(jnp.concatenate([M, jnp.eye(n, dtype=M.dtype)], axis=1), n)
    U, C = Ab[:, :n], Ab[:, n:]
    rows = [None] * n
    for i in reversed(range(n)):
        r = C[i]
        if i + 1 < n:
            r = r - matvec(jnp.stack(rows[i + 1:]).T, U[i, i + 1:])
        rows[i] = r / U[i, i]
    return jnp.stack(rows)


def _jacobian(f, t, y):
    """``df/dy`` at ``(t, y)`` (forward mode), held out of differentiation."""
    return jax.lax.stop_gradient(jax.jacfwd(lambda x: f(t, x))(jax.lax.stop_gradient(y)))


def _flat_field(terms, args, unravel):
    def f(t, y):
        return ravel_pytree(terms.vf(t, unravel(y), args))[0]

    return f


class StiffSwitch(diffrax.AbstractAdaptiveSolver):
    """Explicit Runge–Kutta steps while stable, ESDIRK steps beyond (module doc).

    Attributes:
        explicit: ``"tsit5"`` (default) or ``"dopri5"``: the explicit method's tableau.
        implicit: ``"kvaerno5"`` (default), ``"kvaerno4"`` or ``"kvaerno3"``.
        chord_iterations: chord iterations per implicit stage (default 2, at least 2),
            each one right-hand-side evaluation.
        safety: an implicit step is taken where ``h ρ`` exceeds ``safety`` times the
            explicit method's stability radius (default 0.8).
        contraction: the slowest contraction per chord iteration accepted with a
            reused Jacobian (default 0.2); slower, the step is taken again with a fresh
            one.
    """

    explicit: str = eqx.field(static=True, default="tsit5")
    implicit: str = eqx.field(static=True, default="kvaerno5")
    chord_iterations: int = eqx.field(static=True, default=2)
    safety: float = eqx.field(static=True, default=0.8)
    contraction: float = eqx.field(static=True, default=0.2)

    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar = diffrax.ThirdOrderHermitePolynomialInterpolation

    def __check_init__(self):
        if self.explicit not in _EXPLICIT:
            raise ValueError(f"StiffSwitch explicit = {self.explicit!r}; expected one of "
                             f"{sorted(_EXPLICIT)}")
        if self.implicit not in _IMPLICIT:
            raise ValueError(f"StiffSwitch implicit = {self.implicit!r}; expected one of "
                             f"{sorted(_IMPLICIT)}")
        if not (isinstance(self.chord_iterations, int) and self.chord_iterations >= 2):
            raise ValueError(f"StiffSwitch chord_iterations = {self.chord_iterations!r}; "
                             "expected an integer >= 2 (two give the contraction rate)")
        if not (isinstance(self.contraction, (int, float)) and 0 < self.contraction < 1):
            raise ValueError(f"StiffSwitch contraction = {self.contraction!r}; expected "
                             "0 < contraction < 1")
        if not (isinstance(self.safety, (int, float)) and 0 < self.safety <= 1):
            raise ValueError(f"StiffSwitch safety = {self.safety!r}; expected 0 < safety <= 1")

    def order(self, terms):
        return min(_EXPLICIT[self.explicit]().order(terms),
                   _IMPLICIT[self.implicit]().order(terms))

    def error_order(self, terms):
        return self.order(terms)

    def init(self, terms, t0, t1, y0, args):
        y, unravel = ravel_pytree(y0)
        f = _flat_field(terms, args, unravel)
        L = _jacobian(f, t0, y)
        # The longest explicit step: a fraction of the stability boundary along the
        # dominant eigenvalue's direction (a right-half-plane one counts as 90°).
        lam = _dominant_eigenvalue(L)
        angle = jnp.clip(jnp.abs(jnp.angle(lam)), 0.5 * np.pi, np.pi)
        table = jnp.asarray(_boundary_table(self.explicit))
        radius = jnp.interp(angle, jnp.asarray(_ANGLES), table)
        h_explicit = jax.lax.stop_gradient(self.safety * radius / jnp.abs(lam))
        return L, h_explicit, f(t0, y)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        y, unravel = ravel_pytree(y0)
        f = _flat_field(terms, args, unravel)
        L, h_explicit, f0 = solver_state
        # After a jump of the right-hand side (diffrax's jump_ts) the stored slope is
        # the left limit: evaluate it again where the sample jumped.
        jump = jnp.asarray(made_jump)
        f0 = jax.lax.cond(eqxi.unvmap_any(jump), lambda: jnp.where(jump, f(t0, y), f0),
                          lambda: f0)
        h = t1 - t0
        # Each sample takes its own kind of step. Under vmap a branch runs when at least
        # one sample needs it and its results are selected per sample, so a sample's
        # step does not depend on the other samples of its batch.
        implicit = jnp.abs(h) > h_explicit

        def skipped():  # finite stand-ins that no sample selects
            return y, jnp.zeros_like(y), f0

        y_e, err_e, f1_e = jax.lax.cond(
            eqxi.unvmap_all(implicit), skipped,
            lambda: self._explicit_step(f, t0, h, y, f0),
        )
        # The samples that take an explicit step run the implicit branch with a step
        # whose stage matrix is regular (``|h λ| <= safety * radius`` or a short step
        # in place of a zero one): their discarded values, and their zero cotangents,
        # stay finite.
        h_implicit = jnp.where(implicit | (h != 0), h, jnp.minimum(h_explicit, 1.0))
        y_i, err_i, f1_i, L = jax.lax.cond(
            eqxi.unvmap_any(implicit),
            lambda: self._implicit_step(f, t0, h_implicit, y, f0, L, implicit),
            lambda: skipped() + (L,),
        )
        y1, err, f1 = (jnp.where(implicit, a, b) for a, b in
                       ((y_i, y_e), (err_i, err_e), (f1_i, f1_e)))
        dense = dict(y0=y0, y1=unravel(y1), k0=unravel(h * f0), k1=unravel(h * f1))
        return unravel(y1), unravel(err), dense, (L, h_explicit, f1), diffrax.RESULTS.successful

    def _explicit_step(self, f, t0, h, y, f0):
        c, a, b, e = _stage_matrix(_EXPLICIT[self.explicit].tableau)
        s = c.shape[0]
        # A first-same-as-last tableau's last stage is the slope at the step's end;
        # otherwise one more pass evaluates it there.
        fsal = c[-1] == 1.0 and np.allclose(a[-1, :-1], b[:-1]) and b[-1] == 0.0
        rows = a if fsal else np.vstack([a, b[None]])
        times = c if fsal else np.concatenate([c, [1.0]])
        rows, times = jnp.asarray(rows), jnp.asarray(times)
        K0 = jnp.zeros((rows.shape[0], y.shape[0])).at[0].set(f0)

        def stage(K, i):
            F = f(t0 + times[i] * h, y + h * (rows[i] @ K))
            return K.at[i].set(F), None

        K, _ = jax.lax.scan(stage, K0, jnp.arange(1, rows.shape[0]))
        y1 = y + h * (jnp.asarray(b) @ K[:s])
        return y1, h * (jnp.asarray(e) @ K[:s]), K[-1]

    def _implicit_step(self, f, t0, h, y, f0, L, active):
        """An ESDIRK step with the Jacobian ``L`` of an earlier step; where its chord
        iteration contracts too slowly (``> contraction`` per iteration) in a sample
        that takes it (``active``), that sample's step is taken again with the Jacobian
        at its start, which its next steps reuse."""
        out = self._stages(f, t0, h, y, f0, L)
        slow = active & (out[3] > self.contraction)

        def again():
            fresh = jnp.where(slow, _jacobian(f, t0, y), L)
            redo = self._stages(f, t0, h, y, f0, fresh)
            return tuple(jnp.where(slow, a, b) for a, b in zip(redo[:3], out[:3])) + (fresh,)

        return jax.lax.cond(eqxi.unvmap_any(slow), again, lambda: out[:3] + (L,))

    def _stages(self, f, t0, h, y, f0, L):
        c, a, b, e = _stage_matrix(_IMPLICIT[self.implicit].tableau)
        s = c.shape[0]
        gamma = float(a[1, 1])
        n = y.shape[0]
        W = _inverse(jnp.eye(n) - (h * gamma) * L)
        iters = self.chord_iterations
        # Passes: each implicit stage's chord iterations, then the slope at the end.
        stage_of = jnp.asarray([i for i in range(1, s) for _ in range(iters)] + [s - 1])
        first = jnp.asarray([k == 0 for i in range(1, s) for k in range(iters)] + [False])
        last = jnp.asarray([k == iters - 1 for i in range(1, s) for k in range(iters)] + [False])
        end = jnp.arange(stage_of.shape[0]) == stage_of.shape[0] - 1
        a_low = jnp.asarray(np.tril(a, -1))
        times = jnp.asarray(c)
        K0 = jnp.zeros((s, n)).at[0].set(f0)

        def chord(carry, p):
            K, Y, correction, first_size, rate = carry
            i = stage_of[p]
            r = y + h * (a_low[i] @ K)
            # Predictor: the stage's explicit part plus the previous stage's slope.
            Y = jnp.where(first[p], r + (h * gamma) * K[i - 1], Y)
            F = f(t0 + times[i] * h, Y)
            delta = -matvec(W, Y - r - (h * gamma) * F)
            Y_new = jnp.where(end[p], Y, Y + delta)
            K = jnp.where(last[p], K.at[i].set((Y_new - r) / (h * gamma)), K)
            # The convergence measures only feed the error estimate and the choice of
            # a fresh Jacobian, which are not differentiated: they are computed from
            # the correction's value alone, and theta stays below 1 (also in the
            # first pass, where it is unused), so that no derivative of theirs is
            # infinite.
            step = jax.lax.stop_gradient(jnp.abs(delta))
            size = jnp.max(step)
            theta = jnp.where(first[p], 0.0, jnp.minimum(size / first_size, 0.99))
            # The distance left to the stage's solution, ~ theta / (1 - theta) times the
            # last correction (a contraction by theta per iteration).
            correction = jnp.where(last[p], correction + theta / (1.0 - theta) * step,
                                   correction)
            rate = jnp.where(last[p] & ~first[p], jnp.maximum(rate, theta), rate)
            first_size = jnp.where(first[p], jnp.maximum(size, 1e-300), first_size)
            return (K, Y_new, correction, first_size, rate), F

        (K, Y, correction, _, rate), Fs = jax.lax.scan(
            chord, (K0, y, jnp.zeros(n), jnp.ones(()), jnp.zeros(())),
            jnp.arange(stage_of.shape[0])
        )
        y1 = y + h * (jnp.asarray(b) @ K)
        return y1, h * (jnp.asarray(e) @ K) + correction, Fs[-1], rate

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

