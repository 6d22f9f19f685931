"""The interactive explorer of the closed loop: :func:`explore` (ipywidgets, matplotlib).

:func:`explore` returns an ipywidgets interface (an :class:`Explorer`, a ``VBox``)
that works in JupyterLab and classic notebooks. Its controls pick the stabilizer and
set the gains (``t_s``, ``lambda_e``, the velocity gain ``lambda``, log10 multipliers
of the LQR weights' diagonals), the perturbation of the robot (relative factors on
the masses, the stiffness EI and the payload), the reference duration ``tau`` and the
horizon. Every change re-simulates with :func:`jaxflex.simulate` and redraws one
figure: the outputs against the reference, the tip deflections, the inputs, snapshots
of the deformed robot and the closed-loop eigenvalues at the target, with the
settling times below it.

Compiled programs. Every gain, parameter and ``tau`` is an array leaf of the
controller, robot or maneuver handed to ``jaxflex.simulate``, whose jitted program
traces them, so a change of value reuses the compiled program. What fixes a program
is the stabilizer (static in :class:`PaperController`), the robot's shape and the
horizon (``t_final`` is static in ``jaxflex.simulate``): the horizon is therefore one
of a few fixed values, and the first run of each stabilizer at each horizon compiles
(after :func:`jaxflex.configure`, JAX's persistent cache keeps the program for the
next session). The analysis (gains,
eigenvalues, metrics) is one more small jitted program per stabilizer and horizon.
All arithmetic on the settings is NumPy on the host, so no change of value traces anything.

Drawing. The figure's axes and artists are made once; a redraw sets the artists'
data. The axes keep their limits while a new run fits them (and fills a good part of
them), so that a change reads against the last run; while they are kept, a redraw
restores the drawn axes (frames, ticks, labels, titles) as a bitmap and draws only
the curves and markers on it, as matplotlib's blitting does. When the limits of some
axes change, those axes alone are drawn anew on it.

Latest wins. A change stores its settings in a single pending slot and, unless a
simulation is running, starts one (in a worker thread, or in the caller's thread
with ``sync=True``). A change that arrives while a simulation runs replaces the
pending settings, so a burst of slider moves costs at most one more simulation.

Bad combinations (``t_s`` beyond the horizon, a Riccati solve that fails, a diverging
run, any refused input) are shown as a message in the interface; nothing raises
into the notebook.
"""

from __future__ import annotations

import contextlib
import dataclasses
import html
import io
import math
import threading
import time

import equinox as eqx
import ipywidgets as widgets
import jax
import jax.numpy as jnp
import numpy as np

from .._controllers import PaperController, paper_controller
from .._linearize import decoupled_model, linearize
from .._maneuver import Maneuver
from .._mechanics import input_matrix
from .._metrics import SETTLE_TIP, Metrics, trajectory_metrics
from .._robot import Robot
from .._simulate import Status, Trajectory, simulate, status_message

#: The stabilizers the explorer offers (the paper's switched designs).
EXPLORER_STABILIZERS = ("composite", "decoupled", "velocity")
#: The explorer's solver: by phase (``jaxflex.simulate``'s default, ``"per_phase"``: a
#: stiff solver after the composite LQR's switch), named here so that a redraw never
#: waits for the explicit solver's stability-bound steps, whatever simulate's default.
SOLVER = "per_phase"

_DEG = 180.0 / math.pi


@dataclasses.dataclass(frozen=True)
class Settings:
    """One position of the explorer's controls.

    Attributes:
        stabilizer: one of :data:`EXPLORER_STABILIZERS`.
        t_switch: switching time ``t_s``, s.
        lambda_e: triple pole of the inverse controller's error dynamics, 1/s.
        velocity_gain: ``lambda`` of the velocity feedback, N m s.
        log_q, log_r: log10 of the multipliers of the base diagonals of ``Q`` and
            ``R`` (composite) or ``Q_f`` and ``R_f`` (decoupled).
        mass: factor on the platform mass and inertia and on every link mass.
        EI: factor on every link's bending stiffness.
        payload: factor on the payload mass.
        tau: duration of the reference, s.
        horizon: simulated horizon ``t_final``, s.
    """

    stabilizer: str = "composite"
    t_switch: float = 5.0
    lambda_e: float = 1.0
    velocity_gain: float = 1.0
    log_q: float = 0.0
    log_r: float = 0.0
    mass: float = 1.0
    EI: float = 1.0
    payload: float = 1.0
    tau: float = 5.0
    horizon: float = 20.0


@dataclasses.dataclass
class Run:
    """The outcome of one position of the controls.

    Attributes:
        settings: the :class:`Settings` simulated.
        robot, maneuver, controller: what was handed to :func:`jaxflex.simulate`
            (``None`` where the settings were refused before that).
        trajectory: the :class:`~jaxflex.Trajectory` (``None`` if not simulated).
        metrics: its :func:`~jaxflex.trajectory_metrics` (``None`` if not simulated).
        eigenvalues: closed-loop eigenvalues at the target of the active design after
            the switch, 1/s (the LQR loop for composite; the flexible-mode loop for
            decoupled and velocity feedback, whose rigid outputs keep the inverse
            controller's triple pole ``-lambda_e``).
        message: why the run is not usable ("" when it is).
        seconds: wall time of the simulation and its analysis, s.
        timings: wall times of the parts of the run, s: ``"problem"`` (the robot,
            maneuver and controller of the settings), ``"simulate"`` (the
            simulation, gains included), ``"analysis"`` (eigenvalues, metrics),
            ``"transfer"`` (the results to NumPy) and ``"draw"`` (the figure and the
            summary).
    """

    settings: Settings
    robot: Robot | None = None
    maneuver: Maneuver | None = None
    controller: PaperController | None = None
    trajectory: Trajectory | None = None
    metrics: Metrics | None = None
    eigenvalues: np.ndarray | None = None
    message: str = ""
    seconds: float = float("nan")
    timings: dict = dataclasses.field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether the run was simulated and succeeded."""
        return not self.message and self.trajectory is not None


def _analyze(robot, maneuver, controller, traj):
    """Gains finite?, closed-loop eigenvalues at the target, metrics (jitted below)."""
    prepared = controller.prepare(robot, maneuver)
    leaves = jax.tree.leaves(prepared)
    gains_ok = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    y_star = maneuver.y_target
    if controller.stabilizer == "composite":
        A, B = linearize(robot, y_star)
        F = jnp.where(gains_ok, prepared["F"], 0.0)
        eig = jnp.linalg.eigvals(A - B @ F)
    else:
        model = decoupled_model(robot, y_star)
        if controller.stabilizer == "decoupled":
            K = jnp.where(gains_ok, prepared["K_f"], 0.0)
        else:  # u_f = -lambda E22^T q' with E at the target
            p = robot.p
            z_star = jnp.concatenate([y_star, jnp.zeros(robot.nq)])
            E22 = input_matrix(robot, z_star)[p:, p:]
            K = jnp.concatenate(
                [jnp.zeros((robot.n_actuators, robot.nq)), controller.velocity_gain * E22.T],
                axis=1,
            )
        eig = jnp.linalg.eigvals(model.A_f - model.B_f @ K)
    eig = jnp.where(gains_ok, eig, jnp.nan)
    return gains_ok, eig, trajectory_metrics(robot, maneuver, traj)


_analyze_jit = eqx.filter_jit(_analyze)


def _settle_after(ts, inside) -> float:
    """First save time after which ``inside`` holds to the end (inf if it does not)."""
    if not inside[-1]:
        return math.inf
    outside = np.flatnonzero(~inside)
    return float(ts[0] if outside.size == 0 else ts[outside[-1] + 1])


def _finite(x) -> np.ndarray:
    """``x`` as a float array with its non-finite entries (a diverged run) set to NaN,
    which matplotlib leaves out."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(np.isfinite(x), x, np.nan)


def _fmt_time(t) -> str:
    t = float(t)
    return "never" if not math.isfinite(t) else f"{t:.2f} s"


def _fmt_eig(e) -> str:
    if abs(e.imag) < 1e-9 * max(1.0, abs(e.real)):
        return f"{e.real:.3g}"
    return f"{e.real:.3g} &plusmn; {abs(e.imag):.3g}j"


#: Snapshots of the deformed robot in the figure: four over the motion, one at the end.
_N_SNAPSHOTS = 5


def _range(*values) -> tuple[float, float]:
    """The smallest and largest finite entry of ``values`` (NaN, NaN if none is)."""
    x = np.concatenate([np.ravel(np.asarray(v, dtype=np.float64)) for v in values])
    x = x[np.isfinite(x)]
    return (float(x.min()), float(x.max())) if x.size else (math.nan, math.nan)


def _held_limits(old, lo: float, hi: float) -> tuple[float, float]:
    """Axis limits for data in ``[lo, hi]``: ``old`` while the data stay inside it and
    fill at least 40 % of it, else round numbers (ticks of a 4-tick locator) around
    the data. Held limits keep the axes still from one run to the next, so a change
    reads against the last run, and let a redraw reuse the drawn background."""
    from matplotlib.ticker import MaxNLocator

    if not (math.isfinite(lo) and math.isfinite(hi)):
        return old if old is not None else (0.0, 1.0)
    if old is not None and old[0] <= lo and hi <= old[1] and hi - lo >= 0.4 * (old[1] - old[0]):
        return old
    pad = 0.04 * (hi - lo) if hi > lo else max(0.1 * abs(lo), 1.0)
    ticks = MaxNLocator(4).tick_values(lo - pad, hi + pad)
    return float(ticks[0]), float(ticks[-1])


def _equal_aspect(xlim, ylim, ratio: float):
    """``xlim, ylim`` with one of them widened about its centre so that a unit spans the
    same length in x and y on axes ``ratio`` times as high as wide."""
    (x0, x1), (y0, y1) = xlim, ylim
    if (y1 - y0) < ratio * (x1 - x0):
        mid, half = 0.5 * (y0 + y1), 0.5 * ratio * (x1 - x0)
        return (x0, x1), (mid - half, mid + half)
    mid, half = 0.5 * (x0 + x1), 0.5 * (y1 - y0) / ratio
    return (mid - half, mid + half), (y0, y1)


def _decade(x: float) -> float:
    """The power of ten at or above ``x`` (> 0)."""
    return 10.0 ** math.ceil(math.log10(x))


def _eig_limits(eig, extra=None):
    """Limits of the symlog eigenvalue axes: decades around the poles (and ``extra``,
    the inverse controller's pole), so that they move only when a pole crosses one."""
    re = np.append(eig.real, [] if extra is None else [extra])
    left = _decade(1.2 * max(-re.min(initial=0.0), 0.1))
    right = _decade(1.2 * re.max(initial=0.0)) if re.max(initial=0.0) > 0.05 else 0.1
    top = _decade(1.2 * max(np.abs(eig.imag).max(initial=0.0), 0.1))
    return (-left, right), (-top, top)


class Explorer(widgets.VBox):
    """The explorer's interface (a ``VBox``): controls, status, message, figure, summary.

    Build it with :func:`explore`. Set a control's ``value`` from Python exactly as a
    click would (``explorer.controls["t_switch"].value = 6.0``); :attr:`result` is
    then the latest :class:`Run` (after :meth:`wait` when the explorer runs in the
    background).

    Attributes:
        controls: the control widgets by :class:`Settings` field name.
        status: says "simulating..." while a simulation runs, else what the last one
            took.
        message: the reason the current settings give no usable run ("" otherwise).
        image: the figure, a PNG redrawn after every run.
        summary: settling times, peaks and eigenvalues of the last run (HTML).
        key: the colours of the figure's lines (HTML).
        animation: where "animate" shows its animation.
        gains_path: the file "export" writes.
        export_button, animate_button: the two buttons.
        result: the latest :class:`Run` (``None`` before the first one ends).
        runs: number of simulations done.
    """

    def __init__(self, robot: Robot, maneuver: Maneuver, *, base: PaperController,
                 horizons: tuple[float, ...], n_save: int, rtol: float, atol: float,
                 max_steps: int, sync: bool, gains_path: str, animation_frames: int, dpi: float):
        super().__init__()
        self._robot0, self._maneuver0 = robot, maneuver
        self._base = {k: np.diag(np.asarray(getattr(base, k), dtype=np.float64))
                      for k in ("Q", "R", "Q_f", "R_f")}
        self._horizons, self._n_save = horizons, int(n_save)
        self._rtol, self._atol, self._max_steps = float(rtol), float(atol), int(max_steps)
        self._sync, self._frames, self._dpi = bool(sync), int(animation_frames), float(dpi)
        self._lock = threading.Lock()
        self._pending: Settings | None = None
        self._busy = False
        self._held = 0
        self._worker: threading.Thread | None = None
        self._compiled: set = set()
        self._figure = None
        self.result: Run | None = None
        self.runs = 0
        self._build_widgets(base, gains_path)
        self._request()

    # ------------------------------------------------------------------ widgets
    def _build_widgets(self, base: PaperController, gains_path: str) -> None:
        H = max(self._horizons)
        tau = float(self._maneuver0.tau)
        slider = dict(continuous_update=False, style={"description_width": "110px"},
                      layout=widgets.Layout(width="360px"))
        c = {
            "stabilizer": widgets.ToggleButtons(
                options=EXPLORER_STABILIZERS, value=base.stabilizer, description="stabilizer",
                style={"button_width": "90px"}),
            "horizon": widgets.SelectionSlider(
                options=[(f"{h:g} s", h) for h in self._horizons],
                value=self._horizons[(len(self._horizons) - 1) // 2], description="horizon",
                **slider),
            "t_switch": widgets.FloatSlider(
                value=float(base.t_switch), min=0.0, max=H, step=0.05, readout_format=".2f",
                description="t_s, s", **slider),
            "lambda_e": widgets.FloatSlider(
                value=float(base.lambda_e), min=0.1, max=5.0, step=0.05,
                description="λ_e, 1/s", **slider),
            "velocity_gain": widgets.FloatSlider(
                value=float(base.velocity_gain), min=0.0, max=10.0, step=0.05,
                description="λ (velocity)", **slider),
            "log_q": widgets.FloatSlider(value=0.0, min=-3.0, max=3.0, step=0.1,
                                         description="log10 Q scale", **slider),
            "log_r": widgets.FloatSlider(value=0.0, min=-3.0, max=3.0, step=0.1,
                                         description="log10 R scale", **slider),
            "mass": widgets.FloatSlider(value=1.0, min=0.5, max=2.0, step=0.05,
                                        description="masses ×", **slider),
            "EI": widgets.FloatSlider(value=1.0, min=0.25, max=4.0, step=0.05,
                                      description="EI ×", **slider),
            "payload": widgets.FloatSlider(value=1.0, min=0.0, max=5.0, step=0.1,
                                           description="payload ×", **slider),
            "tau": widgets.FloatSlider(value=tau, min=min(0.5, tau), max=max(H, tau),
                                       step=0.1, description="τ (reference), s", **slider),
        }
        self.controls = c
        self.status = widgets.HTML()
        self.message = widgets.HTML()
        self.image = widgets.Image(format="png", layout=widgets.Layout(max_width="100%"))
        self.summary = widgets.HTML()
        self.key = widgets.HTML()
        self.animation = widgets.Output()
        self.gains_path = widgets.Text(value=str(gains_path), description="gains file",
                                       layout=widgets.Layout(width="330px"))
        self.export_button = widgets.Button(description="export", icon="save",
                                            tooltip="write the current gains (tuned.json format)")
        self.animate_button = widgets.Button(description="animate", icon="play",
                                             tooltip="show the current run as an animation")
        self.export_button.on_click(lambda _: self.export())
        self.animate_button.on_click(lambda _: self.animate())
        for w in c.values():
            w.observe(self._on_change, names="value")
        self._enable_for(base.stabilizer)
        gains = widgets.VBox([widgets.HTML("<b>controller</b>"), c["t_switch"], c["lambda_e"],
                              c["velocity_gain"], c["log_q"], c["log_r"]])
        plant = widgets.VBox([widgets.HTML("<b>robot and maneuver</b>"), c["mass"], c["EI"],
                              c["payload"], c["tau"], c["horizon"]])
        buttons = widgets.HBox([self.gains_path, self.export_button, self.animate_button])
        self.children = [c["stabilizer"], widgets.HBox([gains, plant]), buttons, self.status,
                         self.message, self.image,
                         widgets.HBox([self.summary, self.key],
                                      layout=widgets.Layout(justify_content="space-between")),
                         self.animation]

    def _enable_for(self, stabilizer: str) -> None:
        c = self.controls
        c["velocity_gain"].disabled = stabilizer != "velocity"
        c["log_q"].disabled = c["log_r"].disabled = stabilizer == "velocity"
        c["log_q"].description = "log10 Q_f scale" if stabilizer == "decoupled" else (
            "log10 Q scale")
        c["log_r"].description = "log10 R_f scale" if stabilizer == "decoupled" else (
            "log10 R scale")

    def _on_change(self, change) -> None:
        if change["owner"] is self.controls["stabilizer"]:
            self._enable_for(change["new"])
        self._request()

    # ------------------------------------------------------------ the problem
    @property
    def settings(self) -> Settings:
        """The :class:`Settings` the controls show now."""
        return Settings(**{k: (w.value if k == "stabilizer" else float(w.value))
                           for k, w in self.controls.items()})

    def problem(self, settings: Settings) -> tuple[Robot, Maneuver, PaperController]:
        """The robot, maneuver and controller that ``settings`` simulates.

        The perturbed robot is both the plant and the model the gains are solved for
        (as in ``jaxflex montecarlo``). Host arithmetic only (NumPy), so that nothing
        is traced.

        Raises:
            ValueError: a value the library refuses (named in the message).
        """
        r0 = self._robot0

        def scaled(x, f):
            return jnp.asarray(np.asarray(x, dtype=np.float64) * f)

        robot = eqx.tree_at(
            lambda r: (r.platform_mass, r.platform_inertia, r.link_mass, r.EI, r.payload_mass),
            r0,
            (scaled(r0.platform_mass, settings.mass), scaled(r0.platform_inertia, settings.mass),
             scaled(r0.link_mass, settings.mass), scaled(r0.EI, settings.EI),
             scaled(r0.payload_mass, settings.payload)),
        )
        maneuver = eqx.tree_at(lambda m: m.tau, self._maneuver0,
                               jnp.asarray(np.float64(settings.tau)))
        q, r = 10.0 ** settings.log_q, 10.0 ** settings.log_r
        base = self._base
        controller = paper_controller(
            r0, settings.stabilizer, t_switch=settings.t_switch, lambda_e=settings.lambda_e,
            Q=np.diag(base["Q"] * (q if settings.stabilizer == "composite" else 1.0)),
            R=np.diag(base["R"] * (r if settings.stabilizer == "composite" else 1.0)),
            Q_f=np.diag(base["Q_f"] * (q if settings.stabilizer == "decoupled" else 1.0)),
            R_f=np.diag(base["R_f"] * (r if settings.stabilizer == "decoupled" else 1.0)),
            velocity_gain=settings.velocity_gain,
        )
        return robot, maneuver, controller

    def simulate_options(self) -> dict:
        """The keyword arguments of every :func:`jaxflex.simulate` call (with ``t_final``
        = the horizon)."""
        return dict(n_save=self._n_save, rtol=self._rtol, atol=self._atol,
                    max_steps=self._max_steps, throw=False, solver=SOLVER)

    def compute(self, settings: Settings) -> Run:
        """Simulate and analyze ``settings`` in this thread (no drawing); never raises
        for a bad combination: it comes back as :attr:`Run.message`."""
        run = Run(settings)
        if settings.t_switch > settings.horizon:
            run.message = (f"t_s = {settings.t_switch:g} s is beyond the horizon "
                           f"{settings.horizon:g} s: move t_s back or pick a longer horizon.")
            return run
        start = clock = time.perf_counter()

        def lap(name):
            nonlocal clock
            now = time.perf_counter()
            run.timings[name], clock = now - clock, now

        try:
            run.robot, run.maneuver, run.controller = self.problem(settings)
            lap("problem")
            traj = jax.block_until_ready(simulate(
                run.robot, run.maneuver, run.controller, settings.horizon,
                **self.simulate_options()))
            lap("simulate")
            analysis = jax.block_until_ready(
                _analyze_jit(run.robot, run.maneuver, run.controller, traj))
            lap("analysis")
            traj, (gains_ok, eig, metrics) = jax.device_get((traj, analysis))
            lap("transfer")
        except Exception as err:  # noqa: BLE001  (shown in the interface, never raised)
            text = str(err)
            if "care/lqr" in text:  # equinox's raise mode (EQX_ON_ERROR=raise)
                run.message = (f"the Riccati solve failed: {status_message(Status.GAINS_FAILED)}"
                               ". Change the Q or R scale.")
            elif isinstance(err, ValueError):  # refused input, named by the library
                run.message = f"refused: {text}"
            else:
                run.message = f"the run failed: {type(err).__name__}: {text.splitlines()[0]}"
            return run
        run.seconds = time.perf_counter() - start
        self._compiled.add((settings.stabilizer, settings.horizon))
        if not bool(gains_ok):  # jaxflex.simulate integrates nothing then
            run.message = (f"the Riccati solve failed: {status_message(Status.GAINS_FAILED)}. "
                           "Change the Q or R scale.")
            return run
        run.trajectory, run.metrics = traj, metrics
        run.eigenvalues = np.asarray(eig)
        if int(traj.status) != Status.OK:
            run.message = f"the run failed: {status_message(traj.status)}."
        return run

    # ------------------------------------------------------------ latest wins
    def _request(self) -> None:
        """Store the current settings in the pending slot; start a run unless one is on."""
        with self._lock:
            self._pending = self.settings
            busy, start = self._busy, not (self._busy or self._held)
            self._busy = self._busy or start
        if start:
            self._start()
        elif busy:
            self._say("simulating... (a newer change is waiting: it replaces any earlier one)")

    def _start(self) -> None:
        if self._sync:
            self._drain()
        else:
            self._worker = threading.Thread(target=self._drain, name="jaxflex-explore",
                                            daemon=True)
            self._worker.start()

    def _drain(self) -> None:
        while True:
            with self._lock:
                settings, self._pending = self._pending, None
                if settings is None:
                    self._busy = False
                    return
            self._process(settings)

    def process(self) -> bool:
        """Run the pending settings now, in this thread (the synchronous path); False if
        none was pending or a run is already on."""
        with self._lock:
            if self._busy or self._pending is None:
                return False
            self._busy = True
        self._drain()
        return True

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until no run is on or pending; True if so within ``timeout`` s."""
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._lock:
                idle = not self._busy and self._pending is None
                worker = self._worker
            if idle:
                return True
            if end is not None and time.monotonic() >= end:
                return False
            if worker is not None and worker.is_alive():
                worker.join(0.05)
            else:
                time.sleep(0.01)

    @contextlib.contextmanager
    def hold(self):
        """Within it, changes only replace the pending settings; at its end one run
        simulates the last of them (several controls set as one)."""
        with self._lock:
            self._held += 1
        try:
            yield self
        finally:
            with self._lock:
                self._held -= 1
                start = not (self._held or self._busy) and self._pending is not None
                self._busy = self._busy or start
            if start:
                self._start()

    def _process(self, settings: Settings) -> None:
        first = (settings.stabilizer, settings.horizon) not in self._compiled
        self._say("simulating..." + (
            f" (the first run of the {settings.stabilizer} stabilizer at the "
            f"{settings.horizon:g} s horizon compiles its program first)"
            if first else ""))
        try:
            run = self.compute(settings)
        except Exception as err:  # noqa: BLE001  (shown in the interface, never raised)
            run = Run(settings, message=f"the run failed: {type(err).__name__}: {err}")
        start = time.perf_counter()
        try:
            self._draw(run)
            summary = self._summary_html(run)
        except Exception as err:  # noqa: BLE001
            run.message = run.message or f"drawing failed: {type(err).__name__}: {err}"
            summary = ""
        run.timings["draw"] = drawn = time.perf_counter() - start
        self.runs += 1
        self.result = run
        self.message.value = "" if not run.message else (
            '<div style="color:#a00;border:1px solid #a00;padding:4px 8px;border-radius:4px">'
            f"{html.escape(run.message)}</div>")
        self.summary.value = summary
        if math.isfinite(run.seconds):
            self._say(f"simulated in {run.seconds:.2f} s, drawn in {drawn:.2f} s")
        else:
            self._say("not simulated")

    def _say(self, text: str) -> None:
        self.status.value = f"<i>{html.escape(text)}</i>"

    # ------------------------------------------------------------ the figure
    def _setup_figure(self) -> None:
        """The figure, its axes and every artist that shows a run, made once.

        A redraw changes the artists' data only. Everything that shows a run is
        ``animated`` (matplotlib's full draw leaves it out), so the full draw makes
        the background alone: frames, ticks, tick labels, titles, grids. The limits
        are held between runs while the data fit them (:func:`_held_limits`), and a
        redraw whose limits are those of the background restores the background and
        draws only the run's artists on it (matplotlib's blitting); where the limits
        of some axes changed, those are drawn anew on it first (:meth:`_redraw_axes`).
        """
        import matplotlib as mpl
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Polygon
        from matplotlib.ticker import MaxNLocator

        robot = self._robot0
        fig = Figure(figsize=(13.5, 7.2), dpi=self._dpi)
        FigureCanvasAgg(fig)
        grid = fig.add_gridspec(2, 3, left=0.04, right=0.99, bottom=0.07, top=0.91,
                                wspace=0.18, hspace=0.25)
        ax = {name: fig.add_subplot(grid[i, j]) for name, (i, j) in {
            "positions": (0, 0), "angles": (0, 1), "tips": (0, 2), "inputs": (1, 0),
            "snapshots": (1, 1), "eigenvalues": (1, 2)}.items()}
        lines = {}

        def line(axes, key, **style):
            lines[key] = axes.plot([], [], **style)[0]

        for k, name in enumerate(("x0", "y0")):
            line(ax["positions"], ("ref", k), color=f"C{k}", lw=2.5, alpha=0.35)
            line(ax["positions"], ("y", k), color=f"C{k}", lw=1.1, label=name)
        for k in range(2, robot.p):
            line(ax["angles"], ("ref", k), color=f"C{k}", lw=2.5, alpha=0.35)
            line(ax["angles"], ("y", k), color=f"C{k}", lw=1.1, label=f"th_{k - 2}")
        for i in range(robot.n_links):
            line(ax["tips"], ("w", i), lw=1.0, label=f"link {i + 1}")
        for sgn in (1, -1):
            ax["tips"].axhline(sgn * SETTLE_TIP * 1e3, color="k", lw=0.6, ls=":")
        names = (["Fx", "Fy"] + [f"T{i}" for i in range(1, robot.n_links + 2)]
                 + [f"u{k}" for k in range(1, robot.n_actuators + 1)])
        for j, name in enumerate(names):
            line(ax["inputs"], ("u", j), lw=0.9, label=name, ls="-" if j < robot.p else "--")
        # Units in the titles, titles at a fixed height and the line key in HTML (see
        # _key_html): text is most of the cost of a full draw, and this way matplotlib
        # draws no legend and places no axis label around the tick labels.
        titles = {"positions": "positions x0, y0 [m] vs t [s] (thick: reference)",
                  "angles": "angles [deg] vs t [s] (thick: reference)",
                  "tips": "tip deflections [mm] vs t [s] (dotted: 1 mm)",
                  "inputs": "inputs [N, N m] vs t [s] (dashed: link actuators)"}
        for key, title in titles.items():
            a = ax[key]
            a.xaxis.set_major_locator(MaxNLocator(4))
            a.yaxis.set_major_locator(MaxNLocator(4))
            a.set_title(title, y=1.0, fontsize="medium")
            lines[("switch", key)] = a.axvline(0.0, color="0.5", lw=0.8, ls="--", zorder=0)
        e = ax["eigenvalues"]
        line(e, "eig", ls="none", marker="x", color="C0", ms=7, label="the stabilizer's loop")
        line(e, "inverse", ls="none", marker="o", mfc="none", color="C3", ms=9,
             label="inverse control -λ_e (triple)")
        e.axvline(0.0, color="k", lw=0.6)
        e.axhline(0.0, color="k", lw=0.3)
        # Symmetric log axes: the slow rigid and first-mode poles (~0.1 1/s) and the
        # fast actuator-driven ones (~100 1/s) side by side.
        e.set_xscale("symlog", linthresh=0.1)
        e.set_yscale("symlog", linthresh=0.1)
        e.set_title("closed-loop eigenvalues at the target [1/s]: Re, Im (symlog)", y=1.0,
                    fontsize="medium")
        # The snapshots of the deformed robot: per snapshot the platform's outline, the
        # links, their roots and the last tip, coloured dark (early) to light (late).
        snap = ax["snapshots"]
        snap.xaxis.set_major_locator(MaxNLocator(5))
        snap.yaxis.set_major_locator(MaxNLocator(5))
        snap.set_title("snapshots [m] (dark to light: the times in the table below)", y=1.0,
                       fontsize="medium")
        shots = {"path": snap.plot([], [], color="0.7", lw=0.8, ls="--", zorder=0)[0]}
        viridis = mpl.colormaps["viridis"]
        for n in range(_N_SNAPSHOTS):
            color = viridis(n / (_N_SNAPSHOTS - 1))
            shots[("platform", n)] = snap.add_patch(
                Polygon(np.zeros((4, 2)), closed=True, fill=False, ec=color, lw=1.3))
            for i in range(robot.n_links):
                shots[("link", n, i)] = snap.plot([], [], color=color, lw=1.8)[0]
            shots[("roots", n)] = snap.plot([], [], "o", color=color, ms=3)[0]
            shots[("tip", n)] = snap.plot([], [], "s", color=color, ms=4)[0]
        self._factor = snap.text(0.02, 0.98, "", transform=snap.transAxes, va="top",
                                 ha="left", fontsize="small",
                                 bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
        for a in ax.values():
            a.grid(True, lw=0.3)
        self._title = fig.suptitle("", fontsize="medium")
        self._blank = fig.text(0.5, 0.5, "no run for these settings (see the message)",
                               ha="center", va="center", fontsize="large",
                               bbox=dict(fc="white", ec="0.6"))
        self._figure, self._axes, self._lines, self._shots = fig, ax, lines, shots
        # The titles and the magnification change seldom: they are drawn with the
        # background, whose key they are part of (text costs the most to draw).
        self._animated = sorted([*lines.values(), *shots.values()],
                                key=lambda a: a.get_zorder())
        for artist in (*self._animated, self._blank):
            artist.set_animated(True)
        self._limits: dict = {}
        self._magnification = None
        # The empty figure: what the area of an axes drawn anew is reset to.
        for a in ax.values():
            a.set_visible(False)
        fig.canvas.draw()
        self._empty = fig.canvas.copy_from_bbox(fig.bbox)
        for a in ax.values():
            a.set_visible(True)
        self._extents: dict = {}  # each axes' extents as last drawn, pixels
        self._background = None
        self._background_key = None

    def _key_html(self) -> str:
        """The colours of the figure's lines, by panel (the figure draws no legend)."""
        from matplotlib.colors import to_hex

        groups = {"positions": [], "angles": [], "tips": [], "inputs": [], "eigenvalues": []}
        panel = {"ref": None, "y": None, "w": "tips", "u": "inputs"}
        for key, artist in self._lines.items():
            kind, k = key if isinstance(key, tuple) else (key, None)
            if kind == "y":
                groups["positions" if k < 2 else "angles"].append(artist)
            elif kind in ("eig", "inverse"):
                groups["eigenvalues"].append(artist)
            elif panel.get(kind):
                groups[panel[kind]].append(artist)

        def swatch(artist):
            style = "dashed" if artist.get_linestyle() == "--" else "solid"
            mark = artist.get_marker() if artist.get_marker() not in ("None", None, "") else ""
            color = to_hex(artist.get_color())
            sample = (f"<b style='color:{color}'>{html.escape(mark)}</b>" if mark else
                      f"<span style='display:inline-block;width:18px;border-top:2px {style} "
                      f"{color};vertical-align:middle'></span>")
            return f"{sample}&nbsp;{html.escape(artist.get_label())}"

        rows = "".join(f"<tr><td style='padding-right:10px'><i>{name}</i></td><td>"
                       + " &nbsp; ".join(swatch(a) for a in arts) + "</td></tr>"
                       for name, arts in groups.items())
        return f"<table style='font-size:85%'>{rows}</table>"

    def _draw(self, run: Run) -> None:
        """Redraw the figure for ``run`` and put its PNG in :attr:`image`."""
        if self._figure is None:
            self._setup_figure()
            self.key.value = self._key_html()
        lines, limits = self._lines, self._limits
        s, traj = run.settings, run.trajectory
        self._title.set_text(f"{self._robot0.label}; stabilizer {s.stabilizer}, "
                             f"horizon {s.horizon:g} s (dashed: the switch at t_s)")
        self._factor.set_text("")
        self._blank.set_visible(traj is None)
        empty = np.zeros(0)
        if traj is None:
            for artist in self._animated:
                artist.set_visible(False)
        else:
            for artist in self._animated:
                artist.set_visible(True)
            t, y, yr = np.asarray(traj.ts), _finite(traj.y), _finite(traj.y_ref)
            data = {"ref": yr, "y": y, "w": _finite(traj.tip_deflection) * 1e3,
                    "u": _finite(traj.u)}
            for key, artist in lines.items():
                kind, k = key if isinstance(key, tuple) else (key, None)
                if kind in data:
                    scale = _DEG if kind in ("ref", "y") and k >= 2 else 1.0
                    artist.set_data(t, data[kind][:, k] * scale)
            t_s = float(traj.t_switch)
            for key in ("positions", "angles", "tips", "inputs"):
                switch = lines[("switch", key)]
                switch.set_visible(math.isfinite(t_s))
                switch.set_xdata([t_s, t_s])
            band = SETTLE_TIP * 1e3  # the tips' panel shows its 1 mm band
            for key, values in (("positions", (y[:, :2], yr[:, :2])),
                                ("angles", (y[:, 2:] * _DEG, yr[:, 2:] * _DEG)),
                                ("tips", (data["w"], [-band, band])), ("inputs", (data["u"],))):
                limits[key] = ((0.0, s.horizon),
                               _held_limits(limits.get(key, (None, None))[1], *_range(*values)))
            eig = run.eigenvalues
            if eig is not None and np.all(np.isfinite(eig)):
                lines["eig"].set_data(eig.real, eig.imag)
            else:
                eig = np.zeros(0, complex)
                lines["eig"].set_data(empty, empty)
            inverse = s.stabilizer != "composite"
            lines["inverse"].set_data([-s.lambda_e] if inverse else empty,
                                      [0.0] if inverse else empty)
            limits["eigenvalues"] = _eig_limits(eig, -s.lambda_e if inverse else None)
            self._set_snapshots(run)
        # What the background shows: each axes' limits (the snapshots' with their
        # magnification, a text inside them), then the figure's title.
        key = (*((limits.get(name), self._factor.get_text()) if name == "snapshots"
                 else limits.get(name) for name in self._axes), self._title.get_text())
        canvas = self._figure.canvas
        if key != self._background_key:
            old = self._background_key
            changed = [name for k, name in enumerate(self._axes)
                       if old is None or key[k] != old[k]]
            for name in changed:
                lim = limits.get(name)
                if lim is not None:
                    a = self._axes[name]
                    if name == "snapshots":  # equal scales in x and y
                        box = a.get_position()
                        lim = _equal_aspect(*lim, box.height * self._figure.get_figheight()
                                            / (box.width * self._figure.get_figwidth()))
                    a.set_xlim(*lim[0])
                    a.set_ylim(*lim[1])
            if old is not None and key[-1] == old[-1] and len(changed) < len(self._axes):
                self._redraw_axes(changed)
            else:
                canvas.draw()  # the background: the animated artists are left out
                renderer = canvas.get_renderer()
                self._extents = {name: a.get_tightbbox(renderer)
                                 for name, a in self._axes.items()}
            self._background = canvas.copy_from_bbox(self._figure.bbox)
            self._background_key = key
        else:
            canvas.restore_region(self._background)
        for artist in self._animated:
            if artist.get_visible():
                artist.axes.draw_artist(artist)
        if self._blank.get_visible():
            self._figure.draw_artist(self._blank)
        from PIL import Image

        w, h = canvas.get_width_height(physical=True)
        rgba = Image.frombuffer("RGBA", (w, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
        buf = io.BytesIO()
        rgba.convert("RGB").save(buf, format="png", compress_level=1)
        self.image.value = buf.getvalue()

    def _redraw_axes(self, names) -> None:
        """Draw the axes ``names`` anew on the drawn background (their limits changed),
        leaving the others as drawn. The area of each, the union of its extents before
        and after, is first reset to the empty figure; an axes whose extents meet a
        reset area is drawn anew as well."""
        from matplotlib.transforms import Bbox

        canvas = self._figure.canvas
        renderer = canvas.get_renderer()
        width, height = canvas.get_width_height(physical=True)
        boxes = {name: Bbox.union([self._extents[name], self._axes[name].get_tightbbox(
            renderer)]).padded(3) for name in names}
        grown = True
        while grown:  # the neighbours whose drawing a reset would cut into
            grown = False
            for name, extent in self._extents.items():
                if name not in boxes and any(extent.overlaps(b) for b in boxes.values()):
                    boxes[name] = extent.padded(3)
                    grown = True
        canvas.restore_region(self._background)
        for box in boxes.values():
            x0, x1 = max(int(box.x0), 0), min(math.ceil(box.x1), width)
            top, bottom = max(int(height - box.y1), 0), min(math.ceil(height - box.y0), height)
            # (bbox in pixels from the top left; xy places the whole saved region)
            canvas.restore_region(self._empty, bbox=(x0, top, x1, bottom), xy=(0, 0))
        for name in self._axes:  # in the figure's order, as a full draw
            if name in boxes:
                self._axes[name].draw(renderer)
                self._extents[name] = self._axes[name].get_tightbbox(renderer)

    def _snapshot_rows(self, run: Run):
        """The finite save times of ``run``, its finite coordinates and the indices of
        the snapshots among them: four over the motion (to the end of the reference or
        the switch, whichever is later) and one at the end; ``None`` if no state is
        finite."""
        ts, Z = np.asarray(run.trajectory.ts), np.asarray(run.trajectory.z)
        rows = np.flatnonzero(np.all(np.isfinite(Z), axis=1))
        if rows.size == 0:
            return None
        ts, Z, s = ts[rows], Z[rows], run.settings
        span = min(ts[-1], max(s.tau, s.t_switch))
        times = np.append(np.linspace(ts[0], span, _N_SNAPSHOTS - 1), ts[-1])
        return ts, Z, np.abs(ts[None, :] - times[:, None]).argmin(axis=1)

    def _set_snapshots(self, run: Run) -> None:
        """Put ``run``'s snapshots of the deformed robot (:meth:`_snapshot_rows`) in the
        snapshot artists."""
        from ._geometry import nice_factor, robot_geometry

        shots, found = self._shots, self._snapshot_rows(run)
        if found is None:
            for artist in shots.values():
                artist.set_visible(False)
            return
        ts, Z, idx = found
        worst = float(np.max(robot_geometry(run.robot, Z[idx], 1.0)[2]))
        reach = 0.25 * float(np.min(np.asarray(run.robot.link_length)))
        fit = reach / worst if worst > 0 else 1.0  # the largest drawn deflection: reach
        # The last factor is kept while it draws that deflection within 2.5x of reach
        # (a factor changes the background's text, and the same factor from one run to
        # the next compares the deflections).
        factor = self._magnification
        if factor is None or not fit / 2.5 <= factor <= 2.5 * max(fit, 1.0):
            factor = nice_factor(fit)
        self._magnification = factor
        platforms, links, _ = robot_geometry(run.robot, Z[idx], factor)
        shots["path"].set_data(Z[:, 0], Z[:, 1])
        for n in range(_N_SNAPSHOTS):
            shots[("platform", n)].set_xy(platforms[n])
            for i in range(links.shape[1]):
                shots[("link", n, i)].set_data(links[n, i, :, 0], links[n, i, :, 1])
            shots[("roots", n)].set_data(links[n, :, 0, 0], links[n, :, 0, 1])
            shots[("tip", n)].set_data(links[n, -1, -1:, 0], links[n, -1, -1:, 1])
        self._factor.set_text(f"deflections magnified x{factor:g}")
        points = np.concatenate([platforms.reshape(-1, 2), links.reshape(-1, 2), Z[:, :2]])
        old = self._limits.get("snapshots", (None, None))
        self._limits["snapshots"] = tuple(
            _held_limits(old[d], *_range(points[:, d])) for d in (0, 1))

    def _summary_html(self, run: Run) -> str:
        if run.trajectory is None:
            return ""
        traj, m = run.trajectory, run.metrics
        ts = np.asarray(traj.ts)
        w = np.abs(np.asarray(traj.tip_deflection))
        tips = ", ".join(f"link {i + 1}: {_fmt_time(_settle_after(ts, w[:, i] <= SETTLE_TIP))}"
                         for i in range(w.shape[1]))
        with np.errstate(invalid="ignore"):  # a failed run's NaN rows count as not settled
            peak = ", ".join(f"{1e3 * x:.3g}" for x in np.max(np.where(np.isfinite(w), w, 0),
                                                                 axis=0))
        rows = [
            ("status", html.escape(status_message(traj.status))),
            ("settling time (every output in its band, every tip within 1 mm)",
             _fmt_time(m.settling_time)),
            ("tips within 1 mm from", tips),
            ("peak tip deflection, mm", peak),
            ("peak |u|, N / N m", ", ".join(f"{x:.3g}" for x in np.asarray(m.peak_input))),
        ]
        found = self._snapshot_rows(run)
        if found is not None:
            rows.append(("snapshots (dark to light) at t, s",
                         ", ".join(f"{found[0][j]:.3g}" for j in found[2])))
        eig = run.eigenvalues
        if eig is not None and np.all(np.isfinite(eig)):
            upper = sorted({complex(round(e.real, 9), round(abs(e.imag), 9)) for e in eig},
                           key=lambda e: -e.real)
            with np.errstate(divide="ignore", invalid="ignore"):
                zeta = -eig.real / np.abs(eig)
            rows.append(("slowest pole, least damping ratio",
                         f"{eig.real.max():.3g} 1/s, {np.nanmin(zeta):.3g}"))
            rows.append(("eigenvalues (one of each pair), 1/s",
                         ", ".join(_fmt_eig(e) for e in upper)))
        body = "".join(f"<tr><td style='padding-right:12px'>{k}</td><td>{v}</td></tr>"
                       for k, v in rows)
        return f"<table style='font-size:90%'>{body}</table>"

    # ------------------------------------------------------------ buttons
    def export(self, path: str | None = None) -> str | None:
        """Write the current gains as a gains file (the format of ``tuned.json``); the
        path written, or ``None`` with the reason in :attr:`message`."""
        import tuning

        path = self.gains_path.value if path is None else str(path)
        s = self.settings
        try:
            controller = self.problem(s)[2]
            t_lo = min(0.05 * s.horizon, 0.5 * s.t_switch)
            t_hi = max(0.95 * s.horizon, s.t_switch + 0.05 * s.horizon)
            params = tuning.TunableParams.from_controller(controller, (t_lo, t_hi))
            tuning.save_tuned(path, params, source="jaxflex.explore", robot=self._robot0.label,
                              horizon=s.horizon)
        except (ValueError, OSError) as err:
            self.message.value = (f'<div style="color:#a00">export refused: '
                                  f"{html.escape(str(err))}</div>")
            return None
        self.message.value = (f"<div>wrote {html.escape(path)} ({s.stabilizer} gains): "
                              "<code>tuning.load_tuned(path, robot)</code> or "
                              f"<code>jaxflex montecarlo --gains {html.escape(path)}</code> "
                              "read it.</div>")
        return path

    def animate(self) -> bool:
        """Show the current run as an inline animation (HTML/JavaScript); False with the
        reason in :attr:`message` if there is no run to show."""
        run = self.result
        if run is None or run.trajectory is None:
            self.message.value = '<div style="color:#a00">nothing to animate yet.</div>'
            return False
        import matplotlib.pyplot as plt

        from ._animate import animate

        try:
            anim = animate(run.trajectory, run.robot, max_frames=self._frames, dpi=60,
                           title=f"{self._robot0.label}; stabilizer {run.settings.stabilizer}")
        except ValueError as err:
            self.message.value = (f'<div style="color:#a00">nothing to animate: '
                                  f"{html.escape(str(err))}</div>")
            return False
        try:
            page = anim.to_jshtml()
        finally:
            plt.close(anim._fig)
        self.animation.outputs = ({"output_type": "display_data", "metadata": {},
                                   "data": {"text/html": page,
                                            "text/plain": "<jaxflex animation>"}},)
        return True

    def png(self) -> bytes:
        """The figure as drawn now (PNG bytes)."""
        return bytes(self.image.value)

    def picture(self, path=None, *, dpi: float = 100):
        """A static picture of the interface: its controls as set now, drawn by
        matplotlib (not a screenshot of a browser), above the figure as drawn.

        Args:
            path: if given, write the picture there (PNG).
            dpi: resolution of the controls' drawing, dots per inch.

        Returns:
            The :class:`matplotlib.figure.Figure`.
        """
        import matplotlib.image as mpimg
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import FancyBboxPatch, Rectangle

        image = mpimg.imread(io.BytesIO(self.png()), format="png")
        h_img, w_img = image.shape[:2]
        width = w_img / self._dpi
        top = 2.3  # inches of controls above the figure
        fig = Figure(figsize=(width, top + h_img / self._dpi), dpi=dpi)
        FigureCanvasAgg(fig)
        frac = top / (top + h_img / self._dpi)
        ax = fig.add_axes((0, 1 - frac, 1, frac))
        ax.set_xlim(0, width)
        ax.set_ylim(0, top)
        ax.set_axis_off()
        c, s = self.controls, self.settings
        ax.text(0.1, top - 0.2, "jaxflex.explore(): the controls as set (drawn, not a browser "
                "screenshot) and the explorer's figure", fontsize=9, color="0.35", va="center")
        x = 0.1
        ax.text(x, top - 0.5, "stabilizer", fontsize=9, va="center")
        for name in EXPLORER_STABILIZERS:
            on = name == s.stabilizer
            ax.add_patch(FancyBboxPatch((x + 0.8, top - 0.62), 0.95, 0.24,
                                        boxstyle="round,pad=0.02",
                                        fc="#2196f3" if on else "#eeeeee", ec="0.6"))
            ax.text(x + 1.275, top - 0.5, name, ha="center", va="center", fontsize=8,
                    color="white" if on else "black")
            x += 1.0
        for k, label in enumerate(("gains file: " + self.gains_path.value, "export",
                                   "animate")):
            x0 = 4.6 + (0 if k == 0 else 2.9 + 0.9 * (k - 1))
            w = 2.8 if k == 0 else 0.8
            ax.add_patch(FancyBboxPatch((x0, top - 0.62), w, 0.24, boxstyle="round,pad=0.02",
                                        fc="white" if k == 0 else "#eeeeee", ec="0.6"))
            ax.text(x0 + (0.05 if k == 0 else w / 2), top - 0.5, label, fontsize=8,
                    ha="left" if k == 0 else "center", va="center")
        columns = (("t_switch", "lambda_e", "velocity_gain", "log_q", "log_r"),
                   ("mass", "EI", "payload", "tau", "horizon"))
        for col, names in enumerate(columns):
            for row, name in enumerate(names):
                w = c[name]
                y = top - 0.95 - 0.27 * row
                x0 = 0.1 + 5.0 * col
                faded = "0.6" if w.disabled else "black"
                ax.text(x0, y, w.description, fontsize=8, va="center", color=faded)
                track = (x0 + 1.3, x0 + 3.9)
                if name == "horizon":
                    values = [v for _, v in w.options]
                    frac_v = values.index(w.value) / max(len(values) - 1, 1)
                    readout = w.options[values.index(w.value)][0]
                else:
                    frac_v = (w.value - w.min) / (w.max - w.min)
                    readout = f"{w.value:.2f}"
                ax.add_patch(Rectangle((track[0], y - 0.025), track[1] - track[0], 0.05,
                                       fc="0.85", ec="none"))
                ax.plot([track[0] + frac_v * (track[1] - track[0])], [y], "o",
                        color="0.7" if w.disabled else "#2196f3", ms=7)
                ax.text(track[1] + 0.15, y, readout, fontsize=8, va="center", color=faded)
        status = html.unescape(self.status.value.replace("<i>", "").replace("</i>", ""))
        message = self.result.message if self.result is not None else ""
        ax.text(10.3, top - 0.95, "status: " + status, fontsize=8, va="center", style="italic")
        if message:
            ax.text(10.3, top - 1.25, message, fontsize=8, va="center", color="#a00",
                    wrap=True)
        run = self.result
        if run is not None and run.ok:
            lines = [f"settling time: {_fmt_time(run.metrics.settling_time)}",
                     "peak tip deflection: " + ", ".join(
                         f"{1e3 * v:.3g}" for v in np.asarray(run.metrics.peak_tip_deflection))
                     + " mm",
                     f"slowest pole: {run.eigenvalues.real.max():.3g} 1/s"]
            for k, line in enumerate(lines):
                ax.text(10.3, top - 1.25 - 0.27 * (k + bool(message)), line, fontsize=8,
                        va="center")
        low = fig.add_axes((0, 0, 1, 1 - frac))
        low.imshow(image)
        low.set_axis_off()
        if path is not None:
            fig.savefig(path)
        return fig


def explore(robot: Robot | None = None, maneuver: Maneuver | None = None, *,
            base: PaperController | None = None, horizons=None, n_save: int = 201,
            rtol: float = 1e-7, atol: float = 1e-9, max_steps: int = 20_000,
            sync: bool = False,
            gains_path: str = "explored_gains.json", animation_frames: int = 120,
            dpi: float = 72) -> Explorer:
    """An interactive explorer of the closed loop (ipywidgets; JupyterLab and notebooks).

    Display the returned interface in a notebook. Its controls set the stabilizer
    (composite, decoupled, velocity feedback), ``t_s``, ``lambda_e``, the velocity
    gain ``lambda``, log10 multipliers of the base diagonals of ``Q, R`` (composite) or
    ``Q_f, R_f`` (decoupled), relative factors on the masses (platform and links), the
    link stiffness EI and the payload, the reference duration ``tau`` and the horizon.
    Each change simulates with :func:`jaxflex.simulate` and redraws; "export" writes the
    current gains as a gains file (``tuning.load_tuned``, ``jaxflex montecarlo
    --gains``), "animate" shows the run inline.

    Changes of value reuse the compiled programs; the first run of each stabilizer at
    each horizon compiles (see the module docstring).

    Args:
        robot: the nominal robot; default :meth:`Robot.paper`.
        maneuver: the maneuver; default :meth:`Maneuver.paper` (needs a 2-link robot).
        base: the starting gains and the base diagonals the Q/R scales multiply;
            default :func:`jaxflex.paper_controller` (composite, ``t_s = tau``).
        horizons: the horizons offered, s; default 2, 4 and 6 times ``tau``. The
            explorer starts at the middle one (the shorter middle one of an even count).
        n_save: save points per run.
        rtol, atol: tolerances of every simulation.
        max_steps: step limit per phase of every simulation: a design too stiff for it
            (high gains) shows the solver's message instead of stalling the interface;
            the paper's designs need far fewer.
        sync: simulate in the thread that changed a control (tests, scripts) instead
            of a background worker.
        gains_path: the file "export" writes (editable in the interface).
        animation_frames: at most this many frames in "animate".
        dpi: resolution of the figure.

    Returns:
        An :class:`Explorer` (an ``ipywidgets.VBox``). Its first run starts at once.

    Raises:
        ValueError: a maneuver that does not fit the robot, a base controller with an
            unknown stabilizer, bad horizons.
    """
    robot = Robot.paper() if robot is None else robot
    if not isinstance(robot, Robot):
        raise ValueError(f"robot = {robot!r}; expected a jaxflex.Robot")
    if maneuver is None:
        if robot.n_links != 2:
            raise ValueError(f"robot has {robot.n_links} links; Maneuver.paper() is for 2: "
                             "give a maneuver that fits it")
        maneuver = Maneuver.paper()
    if not isinstance(maneuver, Maneuver):
        raise ValueError(f"maneuver = {maneuver!r}; expected a jaxflex.Maneuver")
    maneuver.check(robot)
    tau = float(maneuver.tau)
    if horizons is None:
        horizons = (2.0 * tau, 4.0 * tau, 6.0 * tau)
    try:
        horizons = tuple(sorted({float(h) for h in horizons}))
    except (TypeError, ValueError):
        raise ValueError(f"horizons = {horizons!r}; expected a list of times in s") from None
    if not horizons or not all(math.isfinite(h) and h > 0 for h in horizons):
        raise ValueError(f"horizons = {horizons}; expected positive times in s")
    for name, value, low in (("n_save", n_save, 2), ("max_steps", max_steps, 1),
                             ("animation_frames", animation_frames, 1)):
        if not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} = {value!r}; expected an integer >= {low}")
    if base is None:
        base = paper_controller(robot, "composite", t_switch=min(tau, max(horizons)))
    if not isinstance(base, PaperController) or base.stabilizer not in EXPLORER_STABILIZERS:
        raise ValueError(f"base = {base!r}; expected a jaxflex.PaperController with a "
                         f"stabilizer in {EXPLORER_STABILIZERS}")
    base.check(robot, maneuver, float("inf"))
    return Explorer(robot, maneuver, base=base, horizons=horizons, n_save=n_save, rtol=rtol,
                    atol=atol, max_steps=max_steps, sync=sync, gains_path=gains_path,
                    animation_frames=animation_frames, dpi=dpi)

