"""Unconstrained parametrization of the paper controller's gains, and ``tuned.json``.

Positive gains are tuned through their logarithms: the diagonals of the LQR weights
(``Q, R`` for the composite stabilizer, ``Q_f, R_f`` for the decoupled one), the
inverse controller's pole ``lambda_e`` and the velocity-feedback gain ``lambda``.
The switching time goes through a sigmoid onto ``(t_lo, t_hi)``:

    t_s = t_lo + (t_hi - t_lo) sigmoid(s).

Every real vector of parameters is then a valid controller, and Adam's steps are
relative changes of the gains. The parameters map to and from
:class:`jaxflex.PaperController` with ``eqx.tree_at``; the other gains (the unused
stabilizers' weights) keep the paper's values.
"""

from __future__ import annotations

import json
import math
import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import jaxflex as jf

#: Stabilizers whose gains can be tuned (all switched ones).
TUNABLE_STABILIZERS = ("composite", "decoupled", "velocity")

#: Parameter groups tuned for each stabilizer.
GROUPS = {
    "composite": ("lambda_e", "t_switch", "Q", "R"),
    "decoupled": ("lambda_e", "t_switch", "Q_f", "R_f"),
    "velocity": ("lambda_e", "t_switch", "velocity_gain"),
}

# Names in tuned.json (the paper's terms) for each parameter group.
_JSON_NAMES = {
    "lambda_e": "lambda_e",
    "t_switch": "t_s",
    "Q": "Q_diag",
    "R": "R_diag",
    "Q_f": "Q_f_diag",
    "R_f": "R_f_diag",
    "velocity_gain": "lambda",
}


def check_stabilizer(stabilizer) -> None:
    """Raise ``ValueError`` unless ``stabilizer`` is one of :data:`TUNABLE_STABILIZERS`."""
    if stabilizer not in TUNABLE_STABILIZERS:
        raise ValueError(
            f"stabilizer = {stabilizer!r}; expected one of {TUNABLE_STABILIZERS} "
            "(the switched designs whose gains can be tuned)"
        )


def _logit(x):
    return math.log(x) - math.log1p(-x)


def _switch_logit(t_s: float, t_lo: float, t_hi: float):
    """The logit ``s`` of the switching time: ``t_s = t_lo + (t_hi - t_lo) sigmoid(s)``."""
    return _strong(_logit((t_s - t_lo) / (t_hi - t_lo)))


def _strong(x):
    """A float64 array that is not weakly typed: a weak leaf (``jnp.asarray(1.0)``) would
    become strong after one optimizer update and make ``jit`` compile everything again."""
    return jnp.asarray(np.asarray(x, dtype=np.float64))


class TunableParams(eqx.Module):
    """The tuned gains of one stabilizer, unconstrained (see the module docstring).

    Attributes:
        log_lambda_e: ``log lambda_e`` (``lambda_e`` in 1/s).
        switch_logit: ``s`` with ``t_s = t_lo + (t_hi - t_lo) sigmoid(s)``.
        log_q, log_r: ``log diag Q`` (2n,) and ``log diag R`` (m,): composite only,
            else ``None``.
        log_qf, log_rf: ``log diag Q_f`` (2 nq,) and ``log diag R_f`` (s,): decoupled
            only, else ``None``.
        log_velocity_gain: ``log lambda``: velocity feedback only, else ``None``.
        stabilizer: the stabilizer (static).
        t_bounds: ``(t_lo, t_hi)``, s (static).
    """

    log_lambda_e: Float[Array, ""]
    switch_logit: Float[Array, ""]
    log_q: Float[Array, " 2n"] | None
    log_r: Float[Array, " m"] | None
    log_qf: Float[Array, " 2nq"] | None
    log_rf: Float[Array, " s"] | None
    log_velocity_gain: Float[Array, ""] | None
    stabilizer: str = eqx.field(static=True)
    t_bounds: tuple[float, float] = eqx.field(static=True)

    # ------------------------------------------------------------ construction
    @classmethod
    def from_controller(cls, controller: jf.PaperController,
                        t_bounds: tuple[float, float]) -> TunableParams:
        """The parameters of a (concrete) ``controller``; its weights must be diagonal.

        Raises:
            ValueError: unknown or untunable stabilizer, bad ``t_bounds``, ``t_s``
                outside them, a non-positive gain or a non-diagonal weight matrix.
        """
        if not isinstance(controller, jf.PaperController):
            raise ValueError(f"controller = {controller!r}; expected a jaxflex.PaperController")
        stab = controller.stabilizer
        check_stabilizer(stab)
        t_lo, t_hi = _check_bounds(t_bounds)
        t_s = float(controller.t_switch)
        if not t_lo < t_s < t_hi:
            raise ValueError(
                f"t_switch = {t_s} s; expected strictly inside t_bounds = ({t_lo}, {t_hi}) s"
            )

        def log_pos(name, x):
            x = np.asarray(x, dtype=np.float64)
            if not np.all(np.isfinite(x)) or np.any(x <= 0):
                raise ValueError(f"{name} = {x}; expected finite gains > 0 to tune")
            return _strong(np.log(x))

        def log_diag(name, X):
            X = np.asarray(X, dtype=np.float64)
            off = X - np.diag(np.diag(X))
            if np.any(off != 0):
                raise ValueError(
                    f"{name} has off-diagonal entries (max {np.abs(off).max():.3g}); the "
                    "tuner tunes diagonal weights only"
                )
            return log_pos(f"diag {name}", np.diag(X))

        groups = GROUPS[stab]
        return cls(
            log_lambda_e=log_pos("lambda_e", controller.lambda_e),
            switch_logit=_switch_logit(t_s, t_lo, t_hi),
            log_q=log_diag("Q", controller.Q) if "Q" in groups else None,
            log_r=log_diag("R", controller.R) if "R" in groups else None,
            log_qf=log_diag("Q_f", controller.Q_f) if "Q_f" in groups else None,
            log_rf=log_diag("R_f", controller.R_f) if "R_f" in groups else None,
            log_velocity_gain=(
                log_pos("velocity_gain", controller.velocity_gain)
                if "velocity_gain" in groups else None
            ),
            stabilizer=stab,
            t_bounds=(t_lo, t_hi),
        )

    @classmethod
    def paper(cls, robot: jf.Robot, stabilizer: str = "composite", t_switch: float = 5.0,
              t_bounds: tuple[float, float] = (1.0, 19.0)) -> TunableParams:
        """The paper's gains (docs/model.md §6) for ``robot`` and ``stabilizer``."""
        check_stabilizer(stabilizer)
        return cls.from_controller(jf.paper_controller(robot, stabilizer, t_switch), t_bounds)

    # ------------------------------------------------------------ gains
    @property
    def groups(self) -> tuple[str, ...]:
        """The parameter groups tuned (controller field names)."""
        return GROUPS[self.stabilizer]

    def t_switch(self) -> Float[Array, ""]:
        """The switching time, s."""
        t_lo, t_hi = self.t_bounds
        return t_lo + (t_hi - t_lo) * jax.nn.sigmoid(self.switch_logit)

    def with_t_switch(self, t_switch: float) -> TunableParams:
        """These gains with the switching time ``t_switch`` (s, strictly inside
        ``t_bounds``).

        Raises:
            ValueError: ``t_switch`` not finite or outside ``t_bounds``.
        """
        t_lo, t_hi = self.t_bounds
        t = float(t_switch)
        if not (math.isfinite(t) and t_lo < t < t_hi):
            raise ValueError(f"t_switch = {t_switch!r} s; expected strictly inside t_bounds = "
                             f"({t_lo}, {t_hi}) s")
        return eqx.tree_at(lambda p: p.switch_logit, self, _switch_logit(t, t_lo, t_hi))

    def gains(self) -> dict[str, Array]:
        """The constrained gains, by controller field (diagonals for the weights)."""
        out = {"lambda_e": jnp.exp(self.log_lambda_e), "t_switch": self.t_switch()}
        for field, leaf in (("Q", self.log_q), ("R", self.log_r), ("Q_f", self.log_qf),
                            ("R_f", self.log_rf), ("velocity_gain", self.log_velocity_gain)):
            if leaf is not None:
                out[field] = jnp.exp(leaf)
        return out

    def to_controller(self, robot: jf.Robot,
                      base: jf.PaperController | None = None) -> jf.PaperController:
        """The :class:`jaxflex.PaperController` with these gains (pure; differentiable).

        Args:
            robot: sizes the untuned gains (the paper's) when ``base`` is not given.
            base: the controller whose other gains are kept; default
                ``jaxflex.paper_controller(robot, stabilizer)``.
        """
        if base is None:
            base = jf.paper_controller(robot, self.stabilizer)
        elif base.stabilizer != self.stabilizer:
            raise ValueError(
                f"base controller has stabilizer {base.stabilizer!r}; params are for "
                f"{self.stabilizer!r}"
            )
        gains = self.gains()
        names = tuple(gains)
        values = tuple(jnp.diag(gains[k]) if k in ("Q", "R", "Q_f", "R_f") else gains[k]
                       for k in names)
        if np.shape(values[names.index("t_switch")]) != ():
            raise ValueError("switch_logit must be a scalar")
        for k, v in zip(names, values):
            want = np.shape(getattr(base, k))
            if np.shape(v) != want:
                raise ValueError(f"tuned {k} has shape {np.shape(v)}; the robot needs {want}")
        return eqx.tree_at(lambda c: tuple(getattr(c, k) for k in names), base, values)

    def check(self, robot: jf.Robot) -> None:
        """Raise ``ValueError`` if the sizes do not fit ``robot``."""
        self.to_controller(robot)


def _check_bounds(t_bounds) -> tuple[float, float]:
    try:
        t_lo, t_hi = (float(t) for t in t_bounds)
    except (TypeError, ValueError):
        raise ValueError(f"t_bounds = {t_bounds!r}; expected a pair (t_lo, t_hi) in s") from None
    if not (np.isfinite(t_lo) and np.isfinite(t_hi) and 0 <= t_lo < t_hi):
        raise ValueError(f"t_bounds = ({t_lo}, {t_hi}) s; expected 0 <= t_lo < t_hi")
    return t_lo, t_hi


# ---------------------------------------------------------------- tuned.json
def tuned_dict(params: TunableParams) -> dict:
    """The gains in the paper's terms: ``lambda_e`` (1/s), ``t_s`` (s), the diagonals
    ``Q_diag, R_diag`` or ``Q_f_diag, R_f_diag``, or ``lambda`` (N m s)."""
    gains = params.gains()
    out = {"stabilizer": params.stabilizer}
    for k in GROUPS[params.stabilizer]:
        v = np.asarray(gains[k], dtype=np.float64)
        out[_JSON_NAMES[k]] = v.tolist() if v.ndim else float(v)
    out["t_bounds"] = list(params.t_bounds)
    return out


def save_tuned(path: str | os.PathLike, params: TunableParams, **extra) -> None:
    """Write ``tuned.json``: :func:`tuned_dict` plus any JSON-able ``extra`` entries."""
    data = tuned_dict(params)
    data.update(extra)
    with open(path, "w") as f:
        json.dump(data, f, indent=2)
        f.write("\n")


def load_tuned(path: str | os.PathLike, robot: jf.Robot,
               stabilizer: str | None = None) -> jf.PaperController:
    """The controller described by a gains file (``tuned.json``; other gains: the paper's).

    Args:
        path: the file (written by :func:`save_tuned`, ``jaxflex tune`` or the explorer).
        robot: the robot the gains are for (their sizes must fit it).
        stabilizer: if given, the stabilizer the file must be for.

    Raises:
        ValueError: (one line, naming the file) unreadable or malformed JSON, an unknown
            or unexpected stabilizer, a missing entry, a size that does not fit
            ``robot``, or a gain that is not finite and > 0.
    """
    where = str(path)
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as err:
        raise ValueError(f"gains file {where}: cannot read it ({err.strerror})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"gains file {where}: not valid JSON ({err.msg}, line {err.lineno})"
                         ) from None
    if not isinstance(data, dict):
        raise ValueError(f"gains file {where}: expected a JSON object with the gains")
    stab = data.get("stabilizer")
    if stab not in TUNABLE_STABILIZERS:
        raise ValueError(f"gains file {where}: stabilizer = {stab!r}; expected one of "
                         f"{TUNABLE_STABILIZERS}")
    if stabilizer is not None and stab != stabilizer:
        raise ValueError(f"gains file {where} is for the {stab!r} stabilizer; expected "
                         f"{stabilizer!r}")
    base = jf.paper_controller(robot, stab)
    kwargs = {}
    for k in GROUPS[stab]:
        name = _JSON_NAMES[k]
        if name not in data:
            raise ValueError(f"gains file {where}: missing {name!r} for stabilizer {stab!r}")
        try:
            value = np.asarray(data[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"gains file {where}: {name} = {data[name]!r}; expected numbers"
                             ) from None
        want = np.shape(np.diag(np.asarray(getattr(base, k)))) if k in ("Q", "R", "Q_f",
                                                                       "R_f") else ()
        if value.shape != want:
            raise ValueError(f"gains file {where}: {name} has shape {value.shape}; the robot "
                             f"({robot.label}) needs {want}")
        if not np.all(np.isfinite(value)) or np.any(value <= 0):
            raise ValueError(f"gains file {where}: {name} = {value.tolist()}; expected finite "
                             "values > 0")
        kwargs[k] = value.tolist() if value.ndim else float(value)
    t_switch = kwargs.pop("t_switch")
    return jf.paper_controller(robot, stab, t_switch, **kwargs)
