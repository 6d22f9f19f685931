"""The paper's five experiments: their runs and their summaries (``summary.json``, ``summary.md``).

The experiments (docs/model.md §6–§7) on the paper robot and the paper maneuver:

- ``none``: the inverse controller alone;
- ``composite``: inverse control, then the composite LQR from ``t_s = 5`` s;
- ``composite_only``: the composite LQR alone from ``t = 0``;
- ``decoupled``: inverse control throughout, decoupled flexible-mode LQR from 5 s;
- ``velocity``: inverse control throughout, velocity feedback ``lambda = 1`` from 5 s.

The five laws are the library's :class:`~jaxflex.PaperController` objects. They
run behind one traced experiment index, so the closed loop is compiled once and
run five times (on a 2-core machine a compile costs far more than a run). Every
experiment is integrated in two phases joined at 5 s, the switching time and the
end of the reference; for ``none`` and ``composite_only`` the law is the same in
both phases, so the join only restarts the step-size controller there.

Their figures and :func:`jaxflex.reproduce`, which writes figures and summaries to a
folder, live in the plotting layer (``jaxflex/plot/_reproduce.py``).
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._checks import check_int, check_number
from ._controllers import AbstractController, PaperController
from ._controllers import paper_controller as _paper_controller
from ._custom_types import Array, Float, Int
from ._linearize import _decoupled_model, _linearize
from ._maneuver import Maneuver
from ._metrics import input_names, output_names
from ._riccati import lqr
from ._robot import Robot
from ._simulate import Trajectory, simulate, status_message

#: The five experiments, in the order they are run and reported.
EXPERIMENTS = ("none", "composite", "composite_only", "decoupled", "velocity")

EXPERIMENT_TITLES = {
    "none": "inverse controller alone",
    "composite": "inverse control, composite LQR from t_s",
    "composite_only": "composite LQR alone from t = 0",
    "decoupled": "inverse control + decoupled flexible-mode LQR from t_s",
    "velocity": "inverse control + velocity feedback (lambda = 1) from t_s",
}

#: Paper switching time, s.
T_SWITCH = 5.0
#: Settling thresholds: tip deflection (m), position outputs (m), angle outputs (rad).
TIP_THRESHOLD = 1e-3
POSITION_THRESHOLD = 1e-3
ANGLE_THRESHOLD = math.radians(0.1)


class _PaperExperiments(AbstractController):
    """The five paper laws behind one traced index ``index`` (internal).

    ``laws[k].control`` is the law of experiment ``EXPERIMENTS[k]``; ``lax.switch``
    runs only the selected one. The LQR gains ``F`` (composite, shared by
    ``composite`` and ``composite_only``, which carry the same weights) and ``K_f``
    (decoupled) are solved once outside the simulation and passed in as leaves, so
    the compiled closed loop holds no Riccati solver. Two phases joined at
    ``t_switch`` for every experiment.
    """

    laws: tuple[PaperController, ...]
    index: Int[Array, ""]
    t_switch: Float[Array, ""]
    F: Float[Array, "m 2n"]
    K_f: Float[Array, "s 2nq"]
    # Four of the five laws invert D, and the index is traced: D's health is checked
    # for every experiment.
    uses_inverse: ClassVar[bool] = True

    def switch_time(self):
        return self.t_switch

    def check(self, robot, maneuver, t_final):
        for law in self.laws:
            law.check(robot, maneuver, t_final)

    def prepare(self, robot, maneuver):
        return {"F": self.F, "K_f": self.K_f}

    def control(self, phase, t, z, zd, xs, robot, maneuver, prepared, plant):
        def branch(law):
            return lambda ph: law.control(ph, t, z, zd, xs, robot, maneuver, prepared, plant)

        return jax.lax.switch(self.index, [branch(law) for law in self.laws], phase)


@eqx.filter_jit
def _lqr_designs(robot, maneuver, laws):
    """``(composite, decoupled)`` :class:`~jaxflex.LQRResult` of the paper laws.

    The same computation as :func:`jaxflex.closed_loop_eigenvalues` (``lqr`` of the
    linearization and of the decoupled model at the target), solved as
    :meth:`PaperController.prepare` solves it inside a simulation: under ``jit``, so
    ``lqr``'s eager value checks do not run. Its stabilizability (PBH) test rejects
    the printed-stiffness robot's composite problem, which SciPy solves to a stable
    closed loop (see the report); non-finite solutions are still caught by ``lqr``.
    """
    comp = laws[EXPERIMENTS.index("composite")]
    dec = laws[EXPERIMENTS.index("decoupled")]
    A, B = _linearize(robot, maneuver.y_target)
    model = _decoupled_model(robot, maneuver.y_target)
    return lqr(A, B, comp.Q, comp.R), lqr(model.A_f, model.B_f, dec.Q_f, dec.R_f)


def _paper_gains(robot, maneuver, laws):
    """``(F, K_f)``: the composite and decoupled LQR gains of the paper laws."""
    composite, decoupled = _lqr_designs(robot, maneuver, laws)
    return composite.K, decoupled.K


def _check_run_args(t_final, n_save, t_switch=T_SWITCH) -> None:
    """``ValueError`` naming the argument unless ``0 < t_switch < t_final`` and
    ``n_save >= 2``."""
    t_switch = check_number("t_switch", t_switch, 0.0, low_open=True, note="s")
    check_number("t_final", t_final, t_switch, low_open=True, note="s, after t_switch")
    check_int("n_save", n_save, 2)


def run_experiments(
    robot: Robot,
    maneuver: Maneuver,
    *,
    t_final: float = 20.0,
    n_save: int = 401,
    t_switch: float = T_SWITCH,
    experiments=EXPERIMENTS,
    progress: bool = True,
) -> tuple[dict[str, Trajectory], dict[str, float]]:
    """Simulate the paper experiments on ``robot``; one compile for all of them.

    Args:
        robot: the robot (the gains are the paper's, sized for it).
        maneuver: the maneuver.
        t_final: end time, s (> ``t_switch``).
        n_save: save points over ``[0, t_final]``.
        t_switch: switching time, s.
        experiments: names out of :data:`EXPERIMENTS`.
        progress: show a tqdm bar with the time of each experiment.

    Returns:
        ``(trajectories, seconds)``: dicts ``name -> Trajectory`` and ``name -> wall
        time`` (s; the first includes the compile).

    Raises:
        ValueError: unknown experiment name, ``t_final`` not above ``t_switch``, bad
            ``n_save``.
    """
    unknown = [e for e in experiments if e not in EXPERIMENTS]
    if unknown or not experiments:
        raise ValueError(f"experiments = {list(experiments)!r}; expected names out of "
                         f"{EXPERIMENTS}")
    _check_run_args(t_final, n_save, t_switch)
    laws = tuple(_paper_controller(robot, name, t_switch) for name in EXPERIMENTS)
    maneuver.check(robot)
    F, K_f = _paper_gains(robot, maneuver, laws)
    trajs, seconds = {}, {}
    from tqdm.auto import tqdm

    bar = tqdm(experiments, desc="experiments", unit="run", disable=not progress)
    for name in bar:
        bar.set_postfix_str(f"{name}" + (" (compiling)" if not trajs else ""))
        ctrl = _PaperExperiments(laws=laws, index=jnp.asarray(EXPERIMENTS.index(name)),
                                 t_switch=jnp.asarray(float(t_switch)), F=F, K_f=K_f)
        start = time.perf_counter()
        traj = simulate(robot, maneuver, ctrl, float(t_final), n_save=int(n_save), throw=False)
        traj = jax.block_until_ready(traj)
        seconds[name] = time.perf_counter() - start
        trajs[name] = traj
        if progress:
            bar.write(f"  {name:<15s} {seconds[name]:6.1f} s  {status_message(traj.status)}")
    bar.close()
    return trajs, seconds


def _settle_time(ts: np.ndarray, ratio: np.ndarray) -> float | None:
    """Time after which ``ratio`` (T,) stays <= 1; linear interpolation of the last
    crossing; ``None`` if the last sample is above 1 (never within the run)."""
    ok = ratio <= 1.0
    if not ok[-1]:
        return None
    bad = np.nonzero(~ok)[0]
    if bad.size == 0:
        return float(ts[0])
    j = int(bad[-1])
    r0, r1 = ratio[j], ratio[j + 1]
    frac = (r0 - 1.0) / (r0 - r1) if r0 != r1 else 1.0
    return float(ts[j] + frac * (ts[j + 1] - ts[j]))


def _per_name(names, values) -> dict:
    return {n: float(v) for n, v in zip(names, values)}


def _experiment_summary(robot, maneuver, traj, t_switch, seconds) -> dict:
    ts = np.asarray(traj.ts, float)
    err = np.abs(np.asarray(traj.tracking_error, float))
    tip = np.abs(np.asarray(traj.tip_deflection, float))
    u = np.abs(np.asarray(traj.u, float))
    y = np.asarray(traj.y, float)
    outs = output_names(robot.n_links)
    before, after = ts <= t_switch, ts > t_switch
    thr = np.array([POSITION_THRESHOLD] * 2 + [ANGLE_THRESHOLD] * (robot.p - 2))
    target_err = np.abs(y - np.asarray(maneuver.y_target, float)[None, :])
    links = [f"link{i + 1}" for i in range(robot.n_links)]
    status = int(traj.status)
    return {
        "title": None,
        "status": status_message(status),
        "status_code": status,
        "max_abs_error_before_switch": _per_name(outs, err[before].max(0)),
        "max_abs_error_after_switch": _per_name(outs, err[after].max(0)),
        "peak_tip_deflection_m": _per_name(links, tip.max(0)),
        "peak_tip_deflection_time_s": _per_name(links, ts[np.argmax(tip, axis=0)]),
        "peak_tip_deflection_after_switch_m": _per_name(links, tip[after].max(0)),
        "final_tip_deflection_m": _per_name(links, tip[-1]),
        "tip_settle_time_s": _settle_time(ts, tip.max(1) / TIP_THRESHOLD),
        "output_settle_time_s": _settle_time(ts, (target_err / thr[None, :]).max(1)),
        "final_output_error": _per_name(outs, target_err[-1]),
        "peak_abs_input": _per_name(input_names(robot.n_links, robot.n_actuators), u.max(0)),
        "solver_steps": int(traj.num_steps),
        "wall_time_s": float(seconds),
    }


def _eig_list(E) -> list[list[float]]:
    E = np.asarray(E, complex)
    E = E[np.lexsort((E.imag, E.real))]
    return [[float(e.real), float(e.imag)] for e in E]


def summarize(robot, maneuver, trajs, seconds, *, t_final, n_save, t_switch=T_SWITCH) -> dict:
    """The summary dict of :func:`reproduce` from simulated trajectories."""
    laws = tuple(_paper_controller(robot, name, t_switch) for name in EXPERIMENTS)
    composite, decoupled = _lqr_designs(robot, maneuver, laws)
    eigs = {"composite": composite.E, "decoupled": decoupled.E}
    experiments = {}
    for name, traj in trajs.items():
        entry = _experiment_summary(robot, maneuver, traj, t_switch, seconds.get(name, 0.0))
        entry["title"] = EXPERIMENT_TITLES[name]
        experiments[name] = entry
    return {
        "robot": {
            "label": robot.label,
            "EI_N_m2": [float(v) for v in np.asarray(robot.EI)],
            "n_links": robot.n_links,
            "n_modes": robot.n_modes,
            "n_actuators": robot.n_actuators,
        },
        "maneuver": {
            "y0": [float(v) for v in np.asarray(maneuver.y0)],
            "y_target": [float(v) for v in np.asarray(maneuver.y_target)],
            "tau_s": float(maneuver.tau),
        },
        "t_final_s": float(t_final),
        "t_switch_s": float(t_switch),
        "n_save": int(n_save),
        "units": {
            "outputs": "x0, y0 in m; th_i in rad (errors likewise)",
            "inputs": "Fx, Fy in N (platform axes); T1.., u1.. in N m",
            "tip_deflection": "m",
            "times": "s; null = never within the simulated horizon",
        },
        "thresholds": {
            "tip_deflection_m": TIP_THRESHOLD,
            "position_m": POSITION_THRESHOLD,
            "angle_deg": math.degrees(ANGLE_THRESHOLD),
        },
        "experiments": experiments,
        "eigenvalues": {k: _eig_list(v) for k, v in eigs.items()},
    }


def _fmt_time(t) -> str:
    return "never" if t is None else f"{t:.2f}"


def _fmt_err(name: str, value: float) -> str:
    """Errors: positions in mm, angles in degrees, 3 significant digits."""
    return f"{value * 1e3:.3g}" if name in ("x0", "y0") else f"{math.degrees(value):.3g}"


def _markdown(summary: dict) -> str:
    rob, exps = summary["robot"], summary["experiments"]
    names = list(exps)
    first = exps[names[0]]
    outs = list(first["max_abs_error_before_switch"])
    links = list(first["peak_tip_deflection_m"])
    inputs = list(first["peak_abs_input"])
    t_s = summary["t_switch_s"]
    lines = [
        "# jaxflex reproduction of the paper's experiments",
        "",
        f"Robot: {rob['label']} (EI = {', '.join(f'{v:g}' for v in rob['EI_N_m2'])} N m^2, "
        f"{rob['n_links']} links x {rob['n_modes']} modes, {rob['n_actuators']} link "
        "actuators). Paper maneuver, reference duration "
        f"{summary['maneuver']['tau_s']:g} s; switch at t_s = {t_s:g} s; "
        f"simulated to {summary['t_final_s']:g} s ({summary['n_save']} save points).",
        "",
        "Settling: tip deflections below "
        f"{summary['thresholds']['tip_deflection_m'] * 1e3:g} mm; outputs within "
        f"{summary['thresholds']['position_m'] * 1e3:g} mm / "
        f"{summary['thresholds']['angle_deg']:g} deg of the target. \"never\" = not within "
        "the simulated horizon.",
        "",
        "## Experiments",
        "",
        "| experiment | description | status | tip settle (s) | output settle (s) |",
        "|---|---|---|---|---|",
    ]
    for n in names:
        e = exps[n]
        lines.append(f"| {n} | {e['title']} | {e['status']} | {_fmt_time(e['tip_settle_time_s'])}"
                     f" | {_fmt_time(e['output_settle_time_s'])} |")
    for key, when in (("max_abs_error_before_switch", f"t <= {t_s:g} s"),
                      ("max_abs_error_after_switch", f"t > {t_s:g} s")):
        lines += ["", f"## Max tracking error |y - y_ref|, {when} (mm for x0, y0; deg for "
                  "angles)", "", "| experiment | " + " | ".join(outs) + " |",
                  "|---" * (len(outs) + 1) + "|"]
        for n in names:
            lines.append(f"| {n} | " + " | ".join(_fmt_err(o, exps[n][key][o]) for o in outs)
                         + " |")
    lines += ["", "## Tip deflections (mm)", "",
              "| experiment | " + " | ".join(f"peak {lk}" for lk in links) + " | "
              + " | ".join(f"peak {lk} after t_s" for lk in links) + " | "
              + " | ".join(f"final {lk}" for lk in links) + " |",
              "|---" * (3 * len(links) + 1) + "|"]
    for n in names:
        e = exps[n]
        cells = ([f"{e['peak_tip_deflection_m'][lk] * 1e3:.3g}" for lk in links]
                 + [f"{e['peak_tip_deflection_after_switch_m'][lk] * 1e3:.3g}" for lk in links]
                 + [f"{e['final_tip_deflection_m'][lk] * 1e3:.3g}" for lk in links])
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    lines += ["", "## Peak |u| per actuator (N for Fx, Fy; N m otherwise)", "",
              "| experiment | " + " | ".join(inputs) + " |", "|---" * (len(inputs) + 1) + "|"]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(f"{exps[n]['peak_abs_input'][i]:.3g}"
                                              for i in inputs) + " |")
    lines += ["", "## Closed-loop eigenvalues at the target (re, im)", ""]
    for k, eig in summary["eigenvalues"].items():
        worst = max(e[0] for e in eig)
        lines.append(f"- {k} ({len(eig)}; max real part {worst:.4g}): "
                     + ", ".join(f"{re:.4g}{im:+.4g}j" for re, im in eig))
    lines += ["", "## Run", "",
              "| experiment | solver steps | wall time (s) |", "|---|---|---|"]
    for n in names:
        lines.append(f"| {n} | {exps[n]['solver_steps']} | {exps[n]['wall_time_s']:.1f} |")
    if "figures" in summary:
        lines += ["", "## Figures", ""] + [f"- [{f}]({f})" for f in summary["figures"]]
    return "\n".join(lines) + "\n"
