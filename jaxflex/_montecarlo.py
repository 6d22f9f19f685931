"""Batch Monte Carlo of maneuvers under scattered initial states, targets and parameters.

What one sample is
------------------
Sample ``i`` draws its perturbations with the key ``jax.random.fold_in(key(seed), i)``:
the samples depend on the seed and their index only, never on the chunk size, the
number of devices or the number of hosts. A :class:`Scatter` (or any
:class:`AbstractScatter`) turns the key into a perturbed ``(robot, maneuver)``: the
robot is changed with ``eqx.tree_at``; the controller keeps its weights and
solves its gains (the LQR of ``jaxflex.paper_controller``) for the perturbed robot
and target, so every sample is a robot designed with the
same recipe. (The plant and the controller's model are the same perturbed robot:
this is a scatter of designs, not a model-mismatch study.)

How a batch runs
----------------
The ``n`` samples are cut into chunks of ``chunk`` samples (rounded up to a multiple
of the device count; the last chunk is padded by repeating its last index, and the
padding is dropped afterwards), so two compiled programs serve every chunk:

1. the draw of the samples and their controller gains (the LQR's Riccati solves),
   one sample at a time on the default device, a small part of the work;
2. the simulation, ``jax.vmap`` of (simulate, metrics), spread over a 1-D
   :class:`jax.sharding.Mesh` of the devices with ``jax.shard_map``: every device
   runs its own slice of the batch, with its own adaptive ``while_loop`` (no
   cross-device reduction at each solver step).

They are apart, and the draw is sequential, for the reason ``jaxflex/_batch.py``
gives. Only the metrics, statuses, the sampled inputs and the tip deflections come
back to the host.

Stragglers
----------
Under ``vmap`` the adaptive solves of a chunk run in lockstep: the chunk takes as
many steps as its slowest sample. One sample that grinds towards ``max_steps``
(100,000 by default, where a scattered paper maneuver needs ~7,000) would hold its
whole chunk for ~15 times its normal time. So inside a chunk every sample gets a
step budget, ``batch_max_steps`` (default ``1000 * t_final`` steps, at least 2,000,
at most ``max_steps``); a sample that runs out of it is set aside and simulated
again ALONE, after the chunks, with the full ``max_steps``. Its result is the one
that a batch without the budget would have given (the same solve; only the limit
differs: on one device the same steps, see "Determinism"); ``summary["timing"]`` counts
the re-runs and their time.

Determinism
-----------
What is guaranteed (tested on jaxlib 0.10, CPU), for the same ``seed``, ``n`` and
options:

* the samples (every drawn input, :attr:`MonteCarloResult.samples`) are bitwise
  identical whatever the chunk size, the device count and the step budget;
* on the same number of devices, the statuses and step counts are bitwise identical
  whatever the chunk size (and so the padding of the last chunk): every sample takes
  the same solver steps. On ONE device that holds whatever the step budget too (a
  straggler finished alone takes exactly the steps the chunk would have). The
  metrics and tip deflections, computed from the save times, agree to 1e-10
  relative (3e-12 measured: the contractions after the solve still round by batch
  shape);
* across device counts (and for a straggler of a run on several devices, which is
  finished on one), the statuses are identical and the metrics agree to the solver's
  tolerance, not bitwise: step counts can differ by a few steps and the metrics in
  about the 8th digit.

Two things made the compiled arithmetic of a sample depend on its batch. XLA:CPU
hands the vmapped right-hand side's small reductions to YNNPACK from a batch of about
32 on, which sums in another order; the chunk program is compiled with that fusion
off (``_CHUNK_COMPILER_OPTIONS``), so the chunk size does not matter. And a
program spread over several devices is partitioned (SPMD) before it is optimized:
XLA fuses its operations differently from the one-device program, and LLVM's fused
multiply-add contraction, always on in XLA:CPU, then rounds some products (those of
the Cholesky substitutions, ``jaxflex._linalg``) once instead of twice. That is
left as it is: the device count changes the last bits, which the adaptive step
controller grows to the solver's tolerance.

A sample whose simulation fails never aborts the batch: its metrics are NaN, its
status (:class:`jaxflex.Status`) and the readable reason (:func:`jaxflex.status_message`)
are reported, and it is counted in the summary. Three statuses mark a sample that was
NOT simulated, checked in this order before its LQR and its simulation; its
``num_steps`` is ``NOT_SIMULATED`` (-1) and its metrics and tip deflections are NaN:

* ``INVALID_INPUT``: a drawn input (state, target or robot parameter) is NaN or inf;
* ``NONPHYSICAL``: a drawn robot parameter is out of its physical range (masses,
  platform inertia and size, link lengths and stiffnesses EI must be > 0; hub and
  payload masses and damping ratios >= 0);
* ``GAINS_FAILED``: the controller's gains came out non-finite (the LQR's Riccati
  solve failed for the drawn robot and target).

The nominal problem runs in the slot of the first two (so that no NaN or negative mass
reaches the LQR or the solver, where a NaN state makes the adaptive controller reject
steps until ``max_steps`` while the whole vmapped batch waits); a sample with
non-finite gains is not integrated at all. Known limit: the LQR checks its result with
``eqx.error_if``; jaxflex asks equinox for ``EQX_ON_ERROR=nan`` (a failed Riccati
solve then gives NaN gains and the sample fails alone), but if equinox was imported
before jaxflex, or ``EQX_ON_ERROR=raise`` is set, a sample with finite, physical inputs
whose Riccati solve fails raises for the whole batch.

GPU and several hosts
---------------------
The same code runs unchanged on a GPU (``pip install jax[cuda12]``): ``jax.devices()``
lists the GPUs and the mesh spans them. For several hosts, call
``jax.distributed.initialize()`` (coordinator address, number of processes and
process id, or the cluster's environment) at the top of the SAME script on every
host, before any other JAX call; ``jax.devices()`` then lists the devices of all
hosts, every host draws the same chunk (samples and gains, on its default device;
they depend on ``(seed, index)`` only), ``jax.make_array_from_callback`` hands each
device its slice, each device simulates it, and the results are
gathered to every host with ``multihost_utils.process_allgather``. Because the
samples depend on ``(seed, index)`` only, the samples are the same on 1 CPU, 8 GPUs
or 4 hosts, and the results agree as "Determinism" says (bitwise only for the same
device count; GPUs were not measured). On CPUs the processes exchange results over
JAX's CPU collectives (gloo, its default). ``tests/test_distributed.py`` runs two
processes of one CPU device each against one process with two devices and finds
every result bitwise equal; ``jaxflex montecarlo --coordinator HOST:PORT
--num-processes N --process-id I`` is the same path from the command line.
"""

from __future__ import annotations

import abc
import dataclasses
import os
import time
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._batch import one_at_a_time
from ._checks import (
    check_in_range,
    check_instance,
    check_int,
    check_number,
    check_positive,
    check_shape,
    fail,
)
from ._controllers import AbstractController, Prepared
from ._custom_types import Array, Float, Int, f64
from ._maneuver import Maneuver
from ._metrics import Metrics, metric_names, trajectory_metrics
from ._robot import Robot, validate_robot
from ._simulate import DEFAULT_MAX_STEPS, Status, simulate, status_message
from ._xla import FORWARD_COMPILER_OPTIONS, jaxlib_version

_BATCH = "batch"  # the mesh axis name

#: ``MonteCarloResult.num_steps`` of a sample that was not simulated (its status is
#: ``INVALID_INPUT``, ``NONPHYSICAL`` or ``GAINS_FAILED``).
NOT_SIMULATED = -1

#: Robot parameters that must be > 0 and those that must be >= 0 (jaxflex.validate_robot's
#: ranges), checked for every drawn sample before its LQR and its simulation.
_POSITIVE = ("platform_mass", "platform_inertia", "platform_size", "link_mass", "link_length",
             "EI")
_NON_NEGATIVE = ("hub_mass", "damping_ratio", "payload_mass")


def _all_finite(tree):
    """Whether every floating-point leaf of ``tree`` is finite (a traced bool)."""
    leaves = [x for x in jax.tree.leaves(tree) if eqx.is_inexact_array(x)]
    if not leaves:
        return jnp.array(True)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def _physical(robot: Robot):
    """Whether every parameter of ``robot`` is in its physical range (a traced bool)."""
    checks = [jnp.all(getattr(robot, name) > 0) for name in _POSITIVE]
    checks += [jnp.all(getattr(robot, name) >= 0) for name in _NON_NEGATIVE]
    return jnp.all(jnp.stack(checks))


def _chunk_compiler_options() -> dict | None:
    """The forward options plus the one that makes a sample's arithmetic batch-blind.

    From a batch of about 32 samples on, XLA:CPU (jaxlib 0.10) hands the vmapped
    right-hand side's small reductions (the ``sum(A * x, -1)`` products of
    ``jaxflex._linalg.matvec``) to YNNPACK, whose vectorized reduction adds in another
    order than the loop it replaces: the same sample gives another last bit in a chunk
    of 32 than in a chunk of 8, or on two devices (16 each), and the adaptive step
    controller grows that into other step counts. With YNNPACK fusion off
    (``xla_cpu_experimental_ynn_fusion_type=""``) every operation of the simulation
    program computes each sample alone, in an order that does not depend on the batch,
    so chunk size and device count change nothing. Set for jaxlib 0.10, where it was
    verified (XLA rejects an option it does not know), and not where the user's own
    ``XLA_FLAGS`` names the flag.
    """
    options = dict(FORWARD_COMPILER_OPTIONS or {})
    version = jaxlib_version()
    flag = "xla_cpu_experimental_ynn_fusion_type"
    if version is not None and (0, 10) <= version < (0, 11) and flag not in os.environ.get(
            "XLA_FLAGS", ""):
        options[flag] = ""
    return options or None


#: Compiler options of the per-chunk simulation program (see _chunk_compiler_options).
_CHUNK_COMPILER_OPTIONS = _chunk_compiler_options()



class Sample(eqx.Module):
    """The inputs of one sample (leaves carry a leading (n,) axis in a result).

    Attributes:
        robot: the perturbed robot that was simulated.
        maneuver: the perturbed maneuver (``y0``, ``y_target``, ``q0``, ``zd0`` set).
    """

    robot: Robot
    maneuver: Maneuver


class AbstractScatter(eqx.Module):
    """A distribution of ``(robot, maneuver)`` around nominal ones.

    Subclasses implement :meth:`sample`, a pure JAX function of a key (it runs
    inside ``jit`` and ``vmap``).
    """

    @abc.abstractmethod
    def sample(self, key, robot: Robot, maneuver: Maneuver) -> Sample:
        """One perturbed ``Sample`` drawn with ``key`` around ``(robot, maneuver)``."""

    def check(self, robot: Robot, maneuver: Maneuver) -> None:
        """Raise ``ValueError`` if the distribution does not fit ``robot``/``maneuver``."""


class Scatter(AbstractScatter):
    """Independent uniform perturbations, each ``U(-w, w)`` for a half-width ``w``.

    Defaults scatter the paper maneuver moderately; set a half-width to 0 to switch
    that perturbation off (``Scatter.none()`` switches all of them off).

    Attributes:
        y0_position: initial ``x0, y0`` around the nominal start, m (0.5).
        y0_angle: initial angles ``th_0 .. th_N`` around the nominal start, rad (5°).
        rate_position: initial rates of ``x0, y0``, m/s (0.05).
        rate_angle: initial angular rates, rad/s (2°/s).
        modal: initial modal coordinates ``q`` (tip deflection ``w(l) = sum 2 (-1)^j q_j``),
            m (0.005).
        modal_rate: initial modal rates, m/s (0.05).
        target_position: target ``x0*, y0*`` around the nominal target, m (0.5).
        target_angle: target angles around the nominal target, rad (5°).
        mass: relative scatter of the platform mass (its inertia scaled by the same
            factor) and, independently, of each link mass (0.2 = ±20%).
        EI: relative scatter of each link's bending stiffness (0.2).
        payload: relative scatter of the payload mass (0.2).
    """

    y0_position: Float[Array, ""] = eqx.field(converter=f64, default=0.5)
    y0_angle: Float[Array, ""] = eqx.field(converter=f64, default=float(np.deg2rad(5.0)))
    rate_position: Float[Array, ""] = eqx.field(converter=f64, default=0.05)
    rate_angle: Float[Array, ""] = eqx.field(converter=f64, default=float(np.deg2rad(2.0)))
    modal: Float[Array, ""] = eqx.field(converter=f64, default=0.005)
    modal_rate: Float[Array, ""] = eqx.field(converter=f64, default=0.05)
    target_position: Float[Array, ""] = eqx.field(converter=f64, default=0.5)
    target_angle: Float[Array, ""] = eqx.field(converter=f64, default=float(np.deg2rad(5.0)))
    mass: Float[Array, ""] = eqx.field(converter=f64, default=0.2)
    EI: Float[Array, ""] = eqx.field(converter=f64, default=0.2)
    payload: Float[Array, ""] = eqx.field(converter=f64, default=0.2)

    def __check_init__(self):
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            check_shape(f"Scatter.{name}", value, ())
            check_positive(f"Scatter.{name}", value, allow_zero=True, note="a half-width")
        for name in ("mass", "EI", "payload"):
            check_in_range(f"Scatter.{name}", getattr(self, name), 0.0, 1.0, high_open=True,
                           note="a relative half-width: the parameter must stay positive")

    @classmethod
    def none(cls) -> Scatter:
        """No perturbation at all: every sample is the nominal maneuver."""
        return cls(**{name: 0.0 for name in cls.__dataclass_fields__})

    def sample(self, key, robot: Robot, maneuver: Maneuver) -> Sample:
        p, n, N = robot.p, robot.n, robot.n_links
        k = jax.random.split(key, 8)

        def u(kk, shape):
            return jax.random.uniform(kk, shape, jnp.float64, -1.0, 1.0)

        rigid = jnp.concatenate([jnp.full(2, 1.0), jnp.zeros(p - 2)])  # 1 on x0, y0
        angle = 1.0 - rigid
        y0 = maneuver.y0 + u(k[0], (p,)) * (rigid * self.y0_position + angle * self.y0_angle)
        y_target = maneuver.y_target + u(k[1], (p,)) * (
            rigid * self.target_position + angle * self.target_angle
        )
        q0_nom = jnp.zeros(robot.nq) if maneuver.q0 is None else maneuver.q0
        zd0_nom = jnp.zeros(n) if maneuver.zd0 is None else maneuver.zd0
        q0 = q0_nom + u(k[2], (robot.nq,)) * self.modal
        rate_scale = jnp.concatenate(
            [rigid * self.rate_position + angle * self.rate_angle, jnp.full(robot.nq, 1.0)
             * self.modal_rate]
        )
        zd0 = zd0_nom + u(k[3], (n,)) * rate_scale
        f_platform = 1.0 + self.mass * u(k[4], ())
        f_links = 1.0 + self.mass * u(k[5], (N,))
        f_EI = 1.0 + self.EI * u(k[6], (N,))
        f_payload = 1.0 + self.payload * u(k[7], ())
        new_robot = eqx.tree_at(
            lambda r: (r.platform_mass, r.platform_inertia, r.link_mass, r.EI, r.payload_mass),
            robot,
            (
                robot.platform_mass * f_platform,
                robot.platform_inertia * f_platform,
                robot.link_mass * f_links,
                robot.EI * f_EI,
                robot.payload_mass * f_payload,
            ),
        )
        new_maneuver = Maneuver(y0=y0, y_target=y_target, tau=maneuver.tau, q0=q0, zd0=zd0)
        return Sample(robot=new_robot, maneuver=new_maneuver)


class MonteCarloResult(eqx.Module):
    """The outcome of :func:`monte_carlo` (NumPy arrays, leading axis = sample index).

    Attributes:
        samples: the per-sample inputs (:class:`Sample`: perturbed robots and maneuvers).
        metrics: the per-sample :class:`jaxflex.Metrics` (NaN where the sample failed).
        status: :class:`jaxflex.Status` code per sample, (n,).
        reasons: readable reason per sample (``"ok"`` when it succeeded).
        num_steps: solver steps (accepted + rejected, all phases) per sample, (n,).
        ts: save times, s, (T,).
        tip_deflection: tip deflection per sample, save time and link, (n, T, N), m
            (``None`` when ``save_tips=False``).
        robot, maneuver: the nominal robot and maneuver the samples scatter around.
        seed: the seed.
        summary: counts per status, failures with their reasons, percentile statistics
            of every metric over the successful samples, and timings (a JSON-ready dict;
            see :func:`summarize`).
    """

    samples: Sample
    metrics: Metrics
    status: Int[np.ndarray, " n"]
    reasons: tuple[str, ...]
    num_steps: Int[np.ndarray, " n"]
    ts: Float[np.ndarray, " T"]
    tip_deflection: Float[np.ndarray, "n T N"] | None
    robot: Robot
    maneuver: Maneuver
    seed: int
    summary: dict

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.status.shape[0])

    @property
    def ok(self) -> np.ndarray:
        """Boolean mask of the successful samples, (n,)."""
        return self.status == Status.OK

    @property
    def failures(self) -> list[tuple[int, str]]:
        """``(index, reason)`` of every failed sample."""
        return [(int(i), self.reasons[i]) for i in np.flatnonzero(~self.ok)]


# --------------------------------------------------------------------------- statistics

_PERCENTILES = (5, 25, 50, 75, 95)


def _stats(values: np.ndarray) -> dict:
    finite = values[np.isfinite(values)]
    out = {"n_finite": int(finite.size), "n_inf": int(np.sum(np.isinf(values)))}
    if finite.size == 0:
        out.update({k: None for k in ("mean", "std", "min", "max")})
        out.update({f"p{q}": None for q in _PERCENTILES})
        return out
    out.update(mean=float(finite.mean()), std=float(finite.std()), min=float(finite.min()),
               max=float(finite.max()))
    for q, v in zip(_PERCENTILES, np.percentile(finite, _PERCENTILES)):
        out[f"p{q}"] = float(v)
    return out


def summarize(metrics: Metrics, status, reasons: Sequence[str], robot: Robot | None = None
              ) -> dict:
    """Counts per status, the failures, and statistics of every metric component.

    Statistics (mean, std, min, max and the 5/25/50/75/95th percentiles) are over
    the successful samples and the FINITE values only; ``n_inf`` counts the
    infinite ones (a settling time is ``inf`` when the run never settles).

    Returns:
        A JSON-ready dict ``{"n", "counts", "failures", "metrics"}``.
    """
    status = np.asarray(status)
    ok = status == Status.OK
    counts = {s.name: int(np.sum(status == s)) for s in Status}
    failures = [
        {"index": int(i), "status": Status(int(status[i])).name, "reason": reasons[i]}
        for i in np.flatnonzero(~ok)
    ]
    stats = {name: _stats(v[ok]) for name, v in metric_names(metrics, robot).items()}
    return {"n": int(status.size), "counts": counts, "failures": failures, "metrics": stats}


def perturbations(result: MonteCarloResult) -> dict[str, np.ndarray]:
    """The quantities that vary across the samples, ``{name: (n,) array}``.

    Robot parameters are relative to the nominal robot (``EI[link1]`` = 0.1 means
    +10%); maneuver entries are offsets from the nominal maneuver (m, rad, m/s,
    rad/s). Entries that do not vary are left out.
    """
    out: dict[str, np.ndarray] = {}
    nominal_r, nominal_m = result.robot, result.maneuver
    for field in ("platform_mass", "link_mass", "EI", "payload_mass"):
        got = np.asarray(getattr(result.samples.robot, field)).reshape(result.n, -1)
        nom = np.asarray(getattr(nominal_r, field)).reshape(1, -1)
        rel = got / nom - 1.0
        for k in range(rel.shape[1]):
            name = field if rel.shape[1] == 1 else f"{field}[link{k + 1}]"
            out[name] = rel[:, k]
    p = nominal_r.p
    from ._metrics import output_names

    labels = output_names(p - 3)
    zero_n = np.zeros(nominal_r.n)
    for field, nom, lab in (
        ("y0", np.asarray(nominal_m.y0), labels),
        ("y_target", np.asarray(nominal_m.y_target), labels),
        ("q0", np.zeros(nominal_r.nq) if nominal_m.q0 is None else np.asarray(nominal_m.q0),
         [f"q{k + 1}" for k in range(nominal_r.nq)]),
        ("zd0", zero_n if nominal_m.zd0 is None else np.asarray(nominal_m.zd0),
         labels + [f"q{k + 1}" for k in range(nominal_r.nq)]),
    ):
        got = getattr(result.samples.maneuver, field)
        if got is None:
            continue
        delta = np.asarray(got).reshape(result.n, -1) - nom.reshape(1, -1)
        for k in range(delta.shape[1]):
            out[f"{field}[{lab[k]}]"] = delta[:, k]
    def varies(v):
        finite = v[np.isfinite(v)]
        return finite.size > 1 and np.ptp(finite) > 0

    return {k: v for k, v in out.items() if varies(v)}


def save_npz(result: MonteCarloResult, path) -> None:
    """Write the per-sample inputs, metrics, statuses and reasons to a ``.npz`` file.

    Keys: ``status``, ``reasons``, ``num_steps``, ``ts``, ``tip_deflection`` (if kept),
    ``metric/<name>`` (one per metric component), ``robot/<leaf>`` and
    ``maneuver/<leaf>`` (the per-sample inputs), ``perturbation/<name>``.
    """
    arrays = {
        "status": np.asarray(result.status),
        "reasons": np.asarray(result.reasons, dtype=str),
        "num_steps": np.asarray(result.num_steps),
        "ts": np.asarray(result.ts),
        "seed": np.asarray(result.seed),
    }
    if result.tip_deflection is not None:
        arrays["tip_deflection"] = np.asarray(result.tip_deflection)
    for name, value in metric_names(result.metrics, result.robot).items():
        arrays[f"metric/{name}"] = value
    for prefix, tree in (("robot", result.samples.robot), ("maneuver", result.samples.maneuver)):
        for field in tree.__dataclass_fields__:
            value = getattr(tree, field)
            if eqx.is_array_like(value) and not isinstance(value, (str, tuple, int)):
                arrays[f"{prefix}/{field}"] = np.asarray(value)
    for name, value in perturbations(result).items():
        arrays[f"perturbation/{name}"] = value
    np.savez_compressed(path, **arrays)


# ------------------------------------------------------------------------------ driver


#: Seeds are 32-bit: ``jax.random.key`` takes ``0 <= seed < 2**32``.
SEED_LIMIT = 2**32
#: Most save times per sample (``n_save``); far more than any plot needs.
MAX_N_SAVE = 1_000_000
#: Most samples of one call: results are gathered on the host, a few kB per sample.
MAX_N = 100_000_000


def _available_memory() -> int | None:
    """Bytes of memory available to this process (Linux ``MemAvailable``), or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _check_sizes(robot: Robot, n: int, chunk: int, simulate_kwargs: dict, save_tips: bool):
    """Refuse ``n``/``n_save`` whose records cannot fit, before anything compiles.

    A chunk program holds ``chunk * n_save`` saved states (z, zd, xs, u, outputs: about
    ``3 n + 3 p + m`` floats each) and the host gathers ``n * n_save * N`` tip deflections
    (``save_tips``); both must fit in the memory available now.
    """
    check_int("n", n, 1, MAX_N)
    n_save = simulate_kwargs.get("n_save", 201)
    if simulate_kwargs.get("ts") is None:
        n_save = check_int("n_save", n_save, 2, MAX_N_SAVE)
    else:
        n_save = int(np.size(simulate_kwargs["ts"]))
    per_state = 8 * (3 * robot.n + 3 * robot.p + robot.m)
    need = min(chunk, n) * n_save * per_state + (n * n_save * robot.n_links * 8 if save_tips
                                                 else 0)
    available = _available_memory()
    if available is not None and need > available:
        raise ValueError(
            f"n_save = {n_save} with n = {n} and chunk = {min(chunk, n)} needs about "
            f"{need / 2**30:.3g} GiB for the saved states; expected at most the "
            f"{available / 2**30:.3g} GiB available (lower n_save, chunk or n, or pass "
            "save_tips=False)"
        )


def _global_array(host: np.ndarray, sharding) -> Array:
    """A (possibly multi-host) global array from the same host value on every process."""
    return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def _to_host(tree):
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(tree, tiled=True)
    return jax.device_get(tree)


#: Compiled chunk programs of recent calls, keyed by everything that fixes the program
#: (the static parts of robot/maneuver/controller/distribution, leaf shapes, t_final,
#: simulate options, devices, chunk size). A second call that differs only in array
#: VALUES (seed, nominal parameters, scatter widths, gains) reuses the program.
_COMPILED: dict = {}
_CACHE_SIZE = 8


def _cache_key(static, params, t_final, save_tips, simulate_kwargs, devices, size):
    leaves, treedef = jax.tree.flatten(params)
    key = (static, treedef, tuple((x.shape, str(x.dtype)) for x in leaves), t_final,
           save_tips, tuple(sorted(simulate_kwargs.items())), tuple(devices), size)
    try:
        hash(key)
    except TypeError:  # an unhashable option (e.g. an array in simulate_kwargs): no cache
        return None
    return key


def _fill_like(nominal: Maneuver, drawn: Maneuver, robot: Robot) -> Maneuver:
    """``nominal`` with the optional fields that ``drawn`` sets filled in (zeros)."""
    q0 = nominal.q0
    if q0 is None and drawn.q0 is not None:
        q0 = jnp.zeros(robot.nq)
    zd0 = nominal.zd0
    if zd0 is None and drawn.zd0 is not None:
        zd0 = jnp.zeros(robot.n)
    return Maneuver(y0=nominal.y0, y_target=nominal.y_target, tau=nominal.tau, q0=q0, zd0=zd0)


def _where(pred, a, b):
    """Leafwise ``where(pred, a, b)`` of two pytrees of the same structure."""
    try:
        return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)
    except ValueError as err:
        raise ValueError(
            "AbstractScatter.sample must return a Sample whose robot and maneuver have the "
            f"structure of the nominal ones (optional q0/zd0 may be set): {err}"
        ) from None


def _make_prepare_fn(static):
    """The jitted per-chunk draw: indices (B,) -> samples and their controller gains.

    It runs on ONE device, apart from the simulation, and one sample at a time
    (``jaxflex/_batch.py``). The simulation program that follows is the one spread
    over the devices.
    """

    def one(index, seed, params):
        robot, maneuver, controller, scatter = eqx.combine(params, static)
        key = jax.random.fold_in(jax.random.key(seed), index)
        drawn = scatter.sample(key, robot, maneuver)
        # A sample whose inputs are non-finite or non-physical is not simulated: the
        # nominal problem runs in its place (no NaN or negative mass reaches the LQR or
        # the solver) and its code says why. So does a sample whose gains come out
        # non-finite (its simulation does not start: jaxflex.simulate integrates no
        # sample with non-finite gains).
        finite = _all_finite(drawn)
        physical = _physical(drawn.robot)
        fallback = Sample(robot=robot, maneuver=_fill_like(maneuver, drawn.maneuver, robot))
        safe = _where(finite & physical, drawn, fallback)
        gains = controller.prepare(safe.robot, safe.maneuver)
        code = jnp.where(~finite, Status.INVALID_INPUT,
                         jnp.where(~physical, Status.NONPHYSICAL,
                                   jnp.where(~_all_finite(gains), Status.GAINS_FAILED,
                                             Status.OK)))
        return drawn, code.astype(jnp.int32), safe, gains

    def draw(indices, seed, params):
        return one_at_a_time(lambda i: one(i, seed, params), indices)

    return jax.jit(draw, compiler_options=FORWARD_COMPILER_OPTIONS)


def _make_chunk_fn(static, t_final, save_tips, simulate_kwargs, mesh):
    """The jitted chunk program: samples and gains (B,) -> per-sample outputs, sharded
    over ``mesh``."""

    def one(code, safe, gains, params):
        controller = eqx.combine(params, static)[2]
        traj = simulate(safe.robot, safe.maneuver, Prepared(controller, gains), t_final,
                        throw=False, **simulate_kwargs)
        simulated = code == Status.OK
        status = jnp.where(simulated, traj.status, code).astype(jnp.int32)
        traj = eqx.tree_at(lambda t: t.status, traj, status)
        metrics = trajectory_metrics(safe.robot, safe.maneuver, traj)
        tips = jnp.where(simulated, traj.tip_deflection, jnp.nan) if save_tips else None
        steps = jnp.where(simulated, traj.num_steps, NOT_SIMULATED)
        return metrics, status, steps, tips, traj.ts

    def local(code, safe, gains, params):
        return jax.vmap(one, in_axes=(0, 0, 0, None))(code, safe, gains, params)

    sharded = jax.shard_map(
        local,
        mesh=mesh,
        in_specs=(PartitionSpec(_BATCH), PartitionSpec(_BATCH), PartitionSpec(_BATCH),
                  PartitionSpec()),
        out_specs=PartitionSpec(_BATCH),
        check_vma=False,
    )
    return jax.jit(sharded, compiler_options=_CHUNK_COMPILER_OPTIONS)


def monte_carlo(
    robot: Robot,
    controller: AbstractController,
    n: int,
    *,
    maneuver: Maneuver | None = None,
    seed: int = 0,
    t_final: float = 20.0,
    chunk: int = 256,
    distribution: AbstractScatter | None = None,
    devices: Sequence | None = None,
    progress: bool = True,
    save_tips: bool = True,
    batch_max_steps: int | None = None,
    **simulate_kwargs,
) -> MonteCarloResult:
    """Simulate ``n`` scattered maneuvers and collect their metrics (never aborts).

    Args:
        robot: the nominal robot.
        controller: the controller; its gains are re-solved for every sample's robot
            and target inside the simulation (e.g. ``jaxflex.paper_controller(robot)``).
        n: number of samples.
        maneuver: the nominal maneuver; default ``jaxflex.Maneuver.paper()``.
        seed: the random seed, ``0 <= seed < 2**32``; sample ``i`` uses
            ``fold_in(key(seed), i)``.
        t_final: end time of every simulation, s.
        chunk: samples per compiled batch (rounded up to a multiple of the device
            count; smaller when ``n`` is smaller). Memory grows with it.
        distribution: the scatter; default :class:`Scatter()` (see its defaults).
        devices: the devices to spread each chunk over; default ``jax.devices()``.
        progress: show a tqdm bar (maneuvers/s and ETA, updated per chunk).
        save_tips: keep the tip deflection time series of every sample (for the
            envelope plot), ``n * n_save * N`` floats.
        batch_max_steps: step budget of a sample inside a chunk (per phase); a sample
            that exhausts it is simulated again alone, with ``max_steps``, after the
            chunks (see "Stragglers" above). Default ``1000 * t_final``, at least
            2,000, at most ``max_steps``; ``batch_max_steps >= max_steps`` turns the
            re-runs off.
        **simulate_kwargs: passed to :func:`jaxflex.simulate` (``n_save``, ``rtol``,
            ``atol``, ``solver``, ``dt``, ``max_steps``, ...). ``n_save`` is at most
            ``MAX_N_SAVE``, and the per-sample records that come back to the host
            (``n * n_save`` states' worth with ``save_tips``) must fit in memory.

    Returns:
        A :class:`MonteCarloResult`; ``summary["timing"]`` holds the compile and run
        times (wall clock and process CPU, s) and the throughput (maneuvers/s of wall
        clock after compilation), ``summary["sharding"]`` how a chunk was laid out
        over this process's devices (``[device id, samples]`` per shard). Results are
        reproducible as the module's
        "Determinism" section says: the samples bitwise everywhere; on the same
        number of devices the statuses and step counts bitwise and the metrics to
        1e-10, whatever the chunk size; across device counts the metrics to the
        solver's tolerance.

    Raises:
        ValueError: malformed arguments (before anything is compiled or integrated).
    """
    job = _checked_job(robot, controller, n, maneuver, seed, t_final, chunk, distribution,
                       devices, save_tips, batch_max_steps, simulate_kwargs)
    from tqdm.auto import tqdm

    bar = tqdm(total=job.n, unit="maneuvers", disable=not progress, dynamic_ncols=True,
               smoothing=0.3)
    bar.set_description("compiling")
    t0, c0 = time.perf_counter(), time.process_time()
    draw, sim = _compile(job)
    compile_s, compile_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    bar.set_description("simulating")
    bar.reset(total=job.n)  # the rate and ETA count from here, not from the compile

    t1, c1 = time.perf_counter(), time.process_time()
    outputs, stragglers, layout = _run_chunks(job, draw, sim, bar)
    run_s, run_cpu_s = time.perf_counter() - t1, time.process_time() - c1
    bar.close()
    merged = jax.tree.map(lambda *xs: np.concatenate(xs, axis=0)[:job.n], *outputs)

    t2 = time.perf_counter()
    _rerun_stragglers(job, stragglers, merged, progress)
    rerun_s = time.perf_counter() - t2
    timing = {
        "compile_s": compile_s,
        "compile_cpu_s": compile_cpu_s,
        "run_s": run_s,
        "run_cpu_s": run_cpu_s,
        "maneuvers_per_s": job.n / (run_s + rerun_s) if run_s + rerun_s > 0 else None,
        "batch_max_steps": job.batch_max_steps,
        "n_rerun": len(stragglers),
        "rerun_s": rerun_s,
    }
    return _result(job, merged, layout, timing)


# The steps of monte_carlo: the checks (_checked_job), the two compiled programs
# (_compile), the chunks (_run_chunks), the stragglers (_rerun_stragglers) and the
# result (_result).


@dataclasses.dataclass
class _Job:
    """A checked :func:`monte_carlo` call: what every later step reads."""

    robot: Robot
    maneuver: Maneuver
    controller: AbstractController
    distribution: AbstractScatter
    n: int
    seed: int
    t_final: float
    save_tips: bool
    simulate_kwargs: dict  # the options of simulate, max_steps left out
    max_steps: int
    batch_max_steps: int
    devices: list
    size: int  # samples per compiled chunk, a multiple of the device count

    # Derived from the fields above:
    params: object = dataclasses.field(init=False)  # the array leaves of the four inputs
    static: object = dataclasses.field(init=False)  # everything else (fixes the programs)
    draw_fn: object = dataclasses.field(init=False)  # the jitted draw (_make_prepare_fn)
    seed_host: np.ndarray = dataclasses.field(init=False)
    mesh: Mesh = dataclasses.field(init=False)  # the devices as a 1-D mesh

    def __post_init__(self):
        self.params, self.static = eqx.partition(
            (self.robot, self.maneuver, self.controller, self.distribution), eqx.is_array)
        self.draw_fn = _make_prepare_fn(self.static)
        self.seed_host = np.asarray(self.seed, dtype=np.uint32)
        self.mesh = Mesh(np.asarray(self.devices), (_BATCH,))

    @property
    def n_chunks(self) -> int:
        return -(-self.n // self.size)

    def indices(self, c: int) -> np.ndarray:
        """The sample indices of chunk ``c``, the last chunk padded with its last index."""
        idx = np.arange(c * self.size, (c + 1) * self.size)
        return np.minimum(idx, self.n - 1).astype(np.int32)

    def compile_sim(self, simulate_kwargs: dict, mesh: Mesh, batch: int):
        """The chunk program for ``batch`` samples sharded over ``mesh``, compiled."""
        sharding = NamedSharding(mesh, PartitionSpec(_BATCH))
        replicated = NamedSharding(mesh, PartitionSpec())

        def spec(x):
            return jax.ShapeDtypeStruct((batch,) + x.shape[1:], x.dtype, sharding=sharding)

        drawn0 = jax.eval_shape(self.draw_fn, self.indices(0), self.seed_host, self.params)
        fn = _make_chunk_fn(self.static, self.t_final, self.save_tips, simulate_kwargs, mesh)
        params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                             sharding=replicated), self.params)
        return fn.lower(*jax.tree.map(spec, drawn0[1:]), params).compile()

    def cache_key(self, simulate_kwargs: dict, devices, size: int):
        return _cache_key(self.static, self.params, self.t_final, self.save_tips,
                          simulate_kwargs, devices, size)


def _checked_job(robot, controller, n, maneuver, seed, t_final, chunk, distribution, devices,
                 save_tips, batch_max_steps, simulate_kwargs) -> _Job:
    """Every argument of :func:`monte_carlo` checked, before anything compiles."""
    check_instance("robot", robot, Robot, "a jaxflex.Robot")
    validate_robot(robot)
    check_instance("controller", controller, AbstractController,
                   "a jaxflex controller (e.g. jaxflex.paper_controller(robot))")
    n = check_int("n", n, 1)
    chunk = check_int("chunk", chunk, 1)
    seed = check_int("seed", seed, 0, SEED_LIMIT - 1)
    t_final = check_number("t_final", t_final, 0, low_open=True, note="s")
    if maneuver is None:
        if robot.n_links != 2:
            raise ValueError(
                f"maneuver = None uses the paper maneuver (2 links); robot has "
                f"{robot.n_links} links: pass a jaxflex.Maneuver"
            )
        maneuver = Maneuver.paper()
    check_instance("maneuver", maneuver, Maneuver, "a jaxflex.Maneuver")
    maneuver.check(robot)
    controller.check(robot, maneuver, t_final)
    distribution = Scatter() if distribution is None else distribution
    check_instance("distribution", distribution, AbstractScatter,
                   "a jaxflex.Scatter (or an AbstractScatter)")
    distribution.check(robot, maneuver)
    simulate_kwargs = dict(simulate_kwargs)
    if "throw" in simulate_kwargs:
        raise ValueError("throw is not an option of monte_carlo: failed samples are reported")
    max_steps = check_int("max_steps", simulate_kwargs.pop("max_steps", DEFAULT_MAX_STEPS), 1)
    _check_sizes(robot, n, chunk, simulate_kwargs, save_tips)
    if batch_max_steps is None:
        batch_max_steps = min(max_steps, max(2_000, int(np.ceil(1_000 * t_final))))
    batch_max_steps = min(check_int("batch_max_steps", batch_max_steps, 1), max_steps)
    devices = list(jax.devices() if devices is None else devices)
    if not devices:
        fail("devices", devices, "at least one jax device")
    size = -(-min(chunk, n) // len(devices)) * len(devices)
    return _Job(robot=robot, maneuver=maneuver, controller=controller,
                distribution=distribution, n=n, seed=seed, t_final=t_final,
                save_tips=save_tips, simulate_kwargs=simulate_kwargs, max_steps=max_steps,
                batch_max_steps=batch_max_steps, devices=devices, size=size)


def _cached(key, build):
    """``_COMPILED[key]``, built by ``build()`` on a miss (``key = None``: never cached)."""
    program = _COMPILED.get(key) if key is not None else None
    if program is None:
        program = build()
        if key is not None:
            _COMPILED[key] = program
            while len(_COMPILED) > _CACHE_SIZE:
                _COMPILED.pop(next(iter(_COMPILED)))
    return program


def _compile(job: _Job):
    """The draw and the chunk program of ``job``, compiled (or from ``_COMPILED``).

    The two compile one after the other: XLA already compiles the simulation on
    every core of a small CPU, and a second compile beside it only competes for them.
    """
    batch_kwargs = dict(job.simulate_kwargs, max_steps=job.batch_max_steps)
    key = job.cache_key(batch_kwargs, job.devices, job.size)
    return _cached(key, lambda: (
        job.draw_fn.lower(job.indices(0), job.seed_host, job.params).compile(),
        job.compile_sim(batch_kwargs, job.mesh, job.size)))


def _run_chunks(job: _Job, draw, sim, bar):
    """Every chunk through the draw and the simulation, each fetched while the next runs.

    Returns the per-chunk host outputs ``(drawn, metrics, status, num_steps, tips, ts)``,
    the stragglers ``(index, inputs with a leading axis of 1)`` (samples that ran out of
    the step budget) and the layout of a chunk (``[device id, samples]`` per shard).
    """
    batch_sharding = NamedSharding(job.mesh, PartitionSpec(_BATCH))
    replicated = NamedSharding(job.mesh, PartitionSpec())
    params_dev = jax.tree.map(lambda x: _global_array(np.asarray(x), replicated), job.params)
    outputs, stragglers = [], []

    def fetch(pending):
        c, drawn, inputs, out, count = pending
        metrics, status, num_steps, tips, ts = _to_host(out)
        outputs.append((drawn, metrics, status, num_steps, tips, ts))
        if job.batch_max_steps < job.max_steps:
            for i in np.flatnonzero(np.asarray(status)[:count] == Status.MAX_STEPS):
                stragglers.append((c * job.size + int(i),
                                   jax.tree.map(lambda x, i=i: x[i:i + 1], inputs)))
        bar.update(count)

    pending = None
    for c in range(job.n_chunks):
        # The draw runs on this process's default device (every process draws the same
        # chunk: the samples depend on (seed, index) only); the simulation is spread
        # over the mesh.
        drawn, code, safe, gains = jax.device_get(draw(job.indices(c), job.seed_host,
                                                       job.params))
        inputs = (code, safe, gains)
        placed = jax.tree.map(lambda x: _global_array(np.asarray(x), batch_sharding), inputs)
        if c == 0:  # how a chunk is laid out: (device id, samples) per shard
            layout = [[int(s.device.id), int(s.data.shape[0])]
                      for s in placed[0].addressable_shards]
        out = sim(*placed, params_dev)
        if pending is not None:  # fetch the previous chunk while this one runs
            fetch(pending)
        pending = (c, drawn, inputs, out, min(job.size, job.n - c * job.size))
    fetch(pending)
    return outputs, stragglers, layout


def _rerun_stragglers(job: _Job, stragglers, merged, progress: bool) -> None:
    """Simulate each straggler alone with the full ``max_steps``; write it into ``merged``.

    They run on one device of this process (with several hosts, each host re-runs
    them: its inputs are the same).
    """
    if not stragglers:
        return
    from tqdm.auto import tqdm

    _, metrics, status, num_steps, tips, _ = merged
    local = [d for d in job.devices if d.process_index == jax.process_index()][:1]
    local = local or jax.local_devices()[:1]
    alone = Mesh(np.asarray(local), (_BATCH,))
    alone_sharding = NamedSharding(alone, PartitionSpec(_BATCH))
    alone_kwargs = dict(job.simulate_kwargs, max_steps=job.max_steps)
    sim1 = _cached(job.cache_key(alone_kwargs, local, 1),
                   lambda: job.compile_sim(alone_kwargs, alone, 1))
    params1 = jax.tree.map(
        lambda x: _global_array(np.asarray(x), NamedSharding(alone, PartitionSpec())),
        job.params)
    for index, inputs in tqdm(stragglers, desc="re-running alone", unit="maneuvers",
                              disable=not progress, dynamic_ncols=True):
        out = jax.device_get(sim1(*jax.tree.map(
            lambda x: _global_array(np.asarray(x), alone_sharding), inputs), params1))
        for merged_leaves, new in ((metrics, out[0]), (status, out[1]),
                                   (num_steps, out[2]), (tips, out[3])):
            jax.tree.map(lambda a, b: a.__setitem__(index, b[0]), merged_leaves, new)


def _result(job: _Job, merged, layout, timing: dict) -> MonteCarloResult:
    """The :class:`MonteCarloResult` of the merged outputs, with its summary."""
    drawn, metrics, status, num_steps, tips, ts = merged
    status = np.asarray(status, dtype=np.int32)
    reasons = tuple(status_message(s) for s in status)
    summary = summarize(metrics, status, reasons, job.robot)
    summary.update(
        seed=job.seed,
        t_final=job.t_final,
        chunk=job.size,
        devices=[str(d) for d in job.devices],
        sharding=layout,
        timing=dict(timing, num_steps_mean=float(np.mean(num_steps)),
                    num_steps_max=int(np.max(num_steps))),
    )
    return MonteCarloResult(
        samples=drawn,
        metrics=metrics,
        status=status,
        reasons=reasons,
        num_steps=np.asarray(num_steps),
        ts=np.asarray(ts[0]),
        tip_deflection=None if tips is None else np.asarray(tips),
        robot=job.robot,
        maneuver=job.maneuver,
        seed=job.seed,
        summary=summary,
    )
