"""Figures of simulated maneuvers (outputs, inputs, tip deflections, snapshots,
eigenvalues) and :func:`jaxflex.reproduce`, which writes the paper's figures and
summaries to a folder.

Every ``plot_*`` function takes results (a :class:`~jaxflex.Trajectory`, a robot, a dict of
eigenvalues) and returns a :class:`matplotlib.figure.Figure`; none calls
``plt.show()``. Figures are created with ``matplotlib.pyplot`` so they display in
notebooks and interactive sessions; close them with ``plt.close(fig)`` when drawing
many. Without a display matplotlib falls back to its Agg backend by itself (the
``jaxflex reproduce`` command selects Agg explicitly).

Units on every axis: positions in m, angles in degrees, tip deflections in mm,
forces in N, torques in N m, time in s.

This module imports the library; the library never imports it.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from .._checks import check_in_range, check_out_dir
from .._maneuver import Maneuver
from .._metrics import input_names
from .._reproduce import (
    EXPERIMENT_TITLES,
    TIP_THRESHOLD,
    _check_run_args,
    _markdown,
    run_experiments,
    summarize,
)
from .._robot import Robot
from ._geometry import nice_factor

_DEG = 180.0 / math.pi


def _pyplot():
    import matplotlib.pyplot as plt

    return plt


def _output_label(k: int) -> tuple[str, str, float]:
    """(label, unit, scale from SI) of output ``k``."""
    if k == 0:
        return "$x_0$", "m", 1.0
    if k == 1:
        return "$y_0$", "m", 1.0
    i = k - 2
    what = "platform" if i == 0 else f"link {i}"
    return rf"$\theta_{i}$ ({what})", "deg", _DEG


def _np(x) -> np.ndarray:
    return np.asarray(x, dtype=float)


def _t_switch(traj) -> float | None:
    ts = float(np.asarray(traj.t_switch))
    return ts if np.isfinite(ts) else None


def _mark_switch(ax, t_s):
    if t_s is not None:
        ax.axvline(t_s, color="0.5", lw=0.8, ls="--", zorder=0)


def _check_traj(traj, name="traj"):
    for field in ("ts", "y", "y_ref", "u", "tip_deflection", "z"):
        if not hasattr(traj, field):
            raise ValueError(f"{name} = {type(traj).__name__}; expected a jaxflex.Trajectory")
    if np.ndim(traj.ts) != 1:
        raise ValueError(
            f"{name}.ts has shape {np.shape(traj.ts)}; expected one unbatched trajectory "
            "(pick one sample of a batch with jax.tree.map(lambda x: x[i], batch))"
        )


def plot_outputs(traj, *, errors: bool = True, title: str | None = None, figsize=None):
    """Outputs against their references, and (optionally) the tracking errors.

    Args:
        traj: a :class:`~jaxflex.Trajectory` (one run).
        errors: add a second row with ``y - y_ref`` (mm for positions, degrees for
            angles).
        title: figure title.
        figsize: matplotlib figure size, inches; default from the number of outputs.

    Returns:
        A :class:`matplotlib.figure.Figure` with one column per output
        ``(x0, y0, th_0 .. th_N)``: positions in m, angles in degrees. The
        switching time, if any, is a dashed vertical line.
    """
    _check_traj(traj)
    plt = _pyplot()
    t, y, yr = _np(traj.ts), _np(traj.y), _np(traj.y_ref)
    p = y.shape[1]
    rows = 2 if errors else 1
    fig = plt.figure(figsize=figsize or (2.9 * p, 2.6 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, p, squeeze=False, sharex=True)
    t_s = _t_switch(traj)
    for k in range(p):
        label, unit, scale = _output_label(k)
        ax = axes[0, k]
        ax.plot(t, yr[:, k] * scale, color="0.55", lw=2.2, label="reference")
        ax.plot(t, y[:, k] * scale, color="C0", lw=1.1, label="output")
        ax.set_title(label)
        ax.set_ylabel(unit)
        _mark_switch(ax, t_s)
        if errors:
            ax = axes[1, k]
            err_scale, err_unit = (1e3, "mm") if k < 2 else (_DEG, "deg")
            ax.plot(t, (y[:, k] - yr[:, k]) * err_scale, color="C3", lw=1.0)
            ax.set_ylabel(f"error, {err_unit}")
            _mark_switch(ax, t_s)
        axes[-1, k].set_xlabel("t, s")
    axes[0, 0].legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def plot_inputs(traj, *, n_links: int | None = None, title: str | None = None, figsize=None):
    """The inputs applied: thrusts, rigid torques and link actuators.

    Args:
        traj: a :class:`~jaxflex.Trajectory` (one run).
        n_links: number of links ``N`` (default: read from ``traj.tip_deflection``).
        title: figure title.
        figsize: matplotlib figure size, inches.

    Returns:
        A :class:`matplotlib.figure.Figure` with three panels: platform thrusts
        ``Fx, Fy`` (N, platform axes), the rigid torques ``T1 .. T_{N+1}`` (N m) and
        the link actuators ``u1 .. us`` (N m) when the robot has any.
    """
    _check_traj(traj)
    plt = _pyplot()
    t, u = _np(traj.ts), _np(traj.u)
    N = int(np.shape(traj.tip_deflection)[1]) if n_links is None else int(n_links)
    n_rigid = 3 + N
    s = u.shape[1] - n_rigid
    names = input_names(N, s)
    groups = [("platform thrust", "N", range(0, 2)), ("rigid torques", "N m", range(2, n_rigid))]
    if s > 0:
        groups.append(("link actuators", "N m", range(n_rigid, n_rigid + s)))
    fig = plt.figure(figsize=figsize or (4.2 * len(groups), 3.4), layout="constrained")
    axes = fig.subplots(1, len(groups), squeeze=False, sharex=True)[0]
    t_s = _t_switch(traj)
    for ax, (label, unit, idx) in zip(axes, groups):
        for j in idx:
            ax.plot(t, u[:, j], lw=1.0, label=names[j])
        ax.set_title(label)
        ax.set_ylabel(unit)
        ax.set_xlabel("t, s")
        ax.legend(loc="best", fontsize="small", ncol=2)
        _mark_switch(ax, t_s)
    if title:
        fig.suptitle(title)
    return fig


def plot_tip_deflections(
    traj_or_dict,
    *,
    log: bool = False,
    threshold: float | None = None,
    title: str | None = None,
    figsize=None,
):
    """Tip deflection ``w_i(l_i)`` of every link, for one run or several.

    Args:
        traj_or_dict: a :class:`~jaxflex.Trajectory`, or a mapping ``name ->
            Trajectory`` to compare runs (one panel per link, one line per run).
        log: plot ``|w|`` on a logarithmic axis (shows the decay rate).
        threshold: draw a horizontal line at this deflection, m (e.g. 1e-3).
        title: figure title.
        figsize: matplotlib figure size, inches.

    Returns:
        A :class:`matplotlib.figure.Figure`; deflections in mm.
    """
    plt = _pyplot()
    if isinstance(traj_or_dict, Mapping):
        runs = dict(traj_or_dict)
        if not runs:
            raise ValueError("traj_or_dict is an empty mapping; expected at least one run")
    else:
        runs = {None: traj_or_dict}
    for name, traj in runs.items():
        _check_traj(traj, "traj" if name is None else f"traj_or_dict[{name!r}]")
    N = int(np.shape(next(iter(runs.values())).tip_deflection)[1])
    fig = plt.figure(figsize=figsize or (5.2 * N, 3.6), layout="constrained")
    axes = fig.subplots(1, N, squeeze=False, sharex=True)[0]
    for i, ax in enumerate(axes):
        for k, (name, traj) in enumerate(runs.items()):
            w = _np(traj.tip_deflection)[:, i] * 1e3
            if log:
                w = np.maximum(np.abs(w), 1e-9)
            ax.plot(_np(traj.ts), w, lw=1.0, color=f"C{k}", label=name)
            if len(runs) == 1:
                _mark_switch(ax, _t_switch(traj))
        if threshold is not None:
            for sgn in ((1,) if log else (1, -1)):
                ax.axhline(sgn * threshold * 1e3, color="k", lw=0.6, ls=":")
        if log:
            ax.set_yscale("log")
        ax.set_title(f"link {i + 1} tip deflection")
        ax.set_ylabel("|w| (mm)" if log else "w (mm)")
        ax.set_xlabel("t, s")
        if len(runs) > 1 and i == 0:
            ax.legend(loc="best", fontsize="small")
    if title:
        fig.suptitle(title)
    return fig


def plot_snapshots(
    robot,
    traj,
    times: Sequence[float] | None = None,
    *,
    magnification: float | None = None,
    ax=None,
    title: str | None = None,
    path: bool = True,
    figsize=None,
):
    """Snapshots of the deformed robot at several times of a run.

    The platform is its rectangle (half-sides ``robot.platform_size``, angle
    ``th_0``); each link is drawn as ``b_i + xi e_i + k w_i(xi) n_i``: the rigid
    chord from its drawn root along ``e(th_i)`` plus the deflection magnified ``k``
    times, links chained root to drawn tip. The factor is written on the figure.

    Args:
        robot: the :class:`~jaxflex.Robot` simulated.
        traj: its :class:`~jaxflex.Trajectory`.
        times: snapshot times, s (each drawn at the nearest saved time); default six
            equally spaced times over the run.
        magnification: deflection factor ``k`` (>= 1); default: a round number that
            makes the largest drawn deflection about a quarter of a link length.
        ax: draw into this matplotlib axes instead of a new figure.
        title: axes title.
        path: draw the path of the platform centre over the whole run.
        figsize: matplotlib figure size, inches (new figure only).

    Returns:
        The :class:`matplotlib.figure.Figure` drawn into. Axes in m, equal aspect.

    Raises:
        ValueError: ``magnification`` < 1 or not finite, ``times`` outside the run.
    """
    from matplotlib.patches import Polygon

    from ._geometry import robot_geometry

    _check_traj(traj)
    ts, Z = _np(traj.ts), _np(traj.z)
    if Z.shape[1] != robot.n:
        raise ValueError(
            f"traj.z has {Z.shape[1]} coordinates; robot {robot.label!r} has n = {robot.n}"
        )
    if times is None:
        times = np.linspace(ts[0], ts[-1], 6)
    times = np.atleast_1d(np.asarray(times, dtype=float))
    if times.ndim != 1 or times.size == 0 or not np.all(np.isfinite(times)):
        raise ValueError(f"times = {times!r}; expected a non-empty list of finite times (s)")
    span = max(ts[-1] - ts[0], 1e-12)
    if times.min() < ts[0] - 1e-9 * span or times.max() > ts[-1] + 1e-9 * span:
        raise ValueError(
            f"times span [{times.min()}, {times.max()}] s; expected within the run "
            f"[{ts[0]}, {ts[-1]}] s"
        )
    idx = [int(np.argmin(np.abs(ts - t))) for t in times]
    if magnification is None:
        worst = float(np.max(robot_geometry(robot, Z[idx], 1.0)[2]))
        target = 0.25 * float(np.min(_np(robot.link_length)))
        magnification = nice_factor(target / worst) if worst > 0 else 1.0
    check_in_range("magnification", magnification, 1.0)
    rects, chains, _ = robot_geometry(robot, Z[idx], magnification)

    if ax is None:
        fig = _pyplot().figure(figsize=figsize or (6.4, 6.0), layout="constrained")
        ax = fig.add_subplot()
    else:
        fig = ax.figure
    import matplotlib as mpl

    cmap = mpl.colormaps["viridis"]
    if path:
        ax.plot(Z[:, 0], Z[:, 1], color="0.7", lw=0.8, ls="--", zorder=0)
    for n, (j, rect, chain) in enumerate(zip(idx, rects, chains)):
        color = cmap(n / max(len(idx) - 1, 1))
        ax.add_patch(Polygon(rect, closed=True, fill=False, ec=color, lw=1.3))
        for i in range(chain.shape[0]):
            ax.plot(chain[i, :, 0], chain[i, :, 1], color=color, lw=1.8,
                    label=f"t = {ts[j]:.2f} s" if i == 0 else None)
            ax.plot(*chain[i, 0], "o", color=color, ms=3)
        ax.plot(*chain[-1, -1], "s", color=color, ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x, m")
    ax.set_ylabel("y, m")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize="x-small")
    ax.text(0.02, 0.98, f"deflections magnified x{magnification:g}", transform=ax.transAxes,
            va="top", ha="left", fontsize="small",
            bbox=dict(boxstyle="round", fc="white", ec="0.7", alpha=0.9))
    if title:
        ax.set_title(title)
    return fig


def plot_eigenvalues(eigs_dict: Mapping, *, title: str | None = None, figsize=None):
    """Closed-loop eigenvalues in the complex plane, one marker set per design.

    Args:
        eigs_dict: mapping ``name -> eigenvalues``, as returned by
            :func:`jaxflex.closed_loop_eigenvalues` (complex arrays) or written in
            ``summary.json`` (lists of ``[re, im]``).
        title: figure title.
        figsize: matplotlib figure size, inches.

    Returns:
        A :class:`matplotlib.figure.Figure`; axes in 1/s (real) and rad/s (imaginary).
    """
    plt = _pyplot()
    if not isinstance(eigs_dict, Mapping) or not eigs_dict:
        raise ValueError(f"eigs_dict = {eigs_dict!r}; expected a non-empty mapping name -> "
                         "eigenvalues")
    fig = plt.figure(figsize=figsize or (6.4, 4.8), layout="constrained")
    ax = fig.add_subplot()
    markers = "xo+^sd"
    for k, (name, eig) in enumerate(eigs_dict.items()):
        arr = np.asarray(eig)
        if arr.ndim == 2 and arr.shape[1] == 2 and not np.iscomplexobj(arr):
            arr = arr[:, 0] + 1j * arr[:, 1]
        arr = arr.astype(complex).ravel()
        ax.plot(arr.real, arr.imag, markers[k % len(markers)], color=f"C{k}",
                mfc="none", ms=7, label=f"{name} ({arr.size})")
    ax.axvline(0.0, color="k", lw=0.6)
    ax.axhline(0.0, color="k", lw=0.3)
    ax.set_xlabel("Re, 1/s")
    ax.set_ylabel("Im, rad/s")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(title or "closed-loop eigenvalues")
    return fig


def _write_figures(path: Path, robot, trajs, summary, progress=False) -> list[str]:
    """All figures as PNG files in ``path``; returns the file names."""
    import matplotlib.pyplot as plt
    from tqdm.auto import tqdm

    files = []

    def save(fig, name):
        fig.savefig(path / name, dpi=110)
        plt.close(fig)
        files.append(name)

    t_s, t_end = summary["t_switch_s"], summary["t_final_s"]
    exps = summary["experiments"].values()
    quarter = 0.25 * float(np.min(np.asarray(robot.link_length)))

    def factor(key):  # one magnification for all experiments: drawings compare
        peak = max(max(e[key].values()) for e in exps)
        return nice_factor(quarter / peak) if peak > 0 else 1.0

    k_during = factor("peak_tip_deflection_m")
    k_after = factor("peak_tip_deflection_after_switch_m")
    during = np.linspace(0.0, t_s, 6)
    after = np.array([t for t in (t_s, t_s + 0.5, t_s + 1.0, t_s + 2.0, t_s + 3.0, t_s + 5.0)
                      if t <= t_end])
    for name, traj in tqdm(trajs.items(), desc="figures", unit="run", disable=not progress):
        title = f"{name}: {EXPERIMENT_TITLES[name]}"
        save(plot_outputs(traj, title=title), f"{name}_outputs.png")
        save(plot_inputs(traj, n_links=robot.n_links, title=title), f"{name}_inputs.png")
        save(plot_tip_deflections(traj, threshold=TIP_THRESHOLD, title=title),
             f"{name}_tip_deflections.png")
        fig = plt.figure(figsize=(12.0, 5.6), layout="constrained")
        left, right = fig.subplots(1, 2)
        plot_snapshots(robot, traj, during, magnification=k_during, ax=left,
                       title=f"along the maneuver, 0 - {t_s:g} s")
        plot_snapshots(robot, traj, after, magnification=k_after, ax=right, path=False,
                       title=f"at the target, {after[0]:g} - {after[-1]:g} s")
        fig.suptitle(title)
        save(fig, f"{name}_snapshots.png")
    save(plot_tip_deflections(trajs, threshold=TIP_THRESHOLD,
                              title="tip deflection, all experiments"),
         "tip_deflection_comparison.png")
    save(plot_tip_deflections(trajs, log=True, threshold=TIP_THRESHOLD,
                              title="|tip deflection|, all experiments (log scale)"),
         "tip_deflection_comparison_log.png")
    save(plot_eigenvalues(summary["eigenvalues"],
                          title=f"closed-loop eigenvalues at the target, {robot.label}"),
         "eigenvalues.png")
    return files


def reproduce(
    out_dir="reproduction",
    *,
    printed_stiffness: bool = False,
    t_final: float = 20.0,
    n_save: int = 401,
    progress: bool = True,
) -> dict:
    """Run the paper's five experiments and write figures and summaries to ``out_dir``.

    The experiments (see ``jaxflex._reproduce.EXPERIMENTS``) run on ``Robot.paper()`` (calibrated
    EI = 60 N m²) or, with ``printed_stiffness``, ``Robot.paper_printed()`` (EI = 120),
    with ``Maneuver.paper()`` and the paper's gains, switching at 5 s. Written into
    ``out_dir`` (created if needed):

    - ``<experiment>_outputs.png``, ``_inputs.png``, ``_tip_deflections.png``,
      ``_snapshots.png`` (deformed robot, deflections magnified, factor labelled);
    - ``tip_deflection_comparison.png`` (and ``_log.png``), ``eigenvalues.png``;
    - ``summary.json`` and ``summary.md``: per experiment the max ``|y - y_ref|`` per
      output before and after the switch, peak tip deflections, the times after which
      tip deflections stay below 1 mm and outputs within 1 mm / 0.1° of the target
      (``null`` / "never" when not within ``t_final``), peak ``|u|`` per actuator and
      the solver status; the closed-loop eigenvalues of both LQR designs; the robot.

    Args:
        out_dir: output folder.
        printed_stiffness: use the paper's printed EI = 120 N m² instead of the
            calibrated 60.
        t_final: simulated horizon, s (> 5).
        n_save: save points over ``[0, t_final]``.
        progress: show progress (tqdm) with the time of each experiment.

    Returns:
        The summary (the content of ``summary.json``).

    Raises:
        ValueError: ``out_dir`` not writable, ``t_final`` <= 5 s, bad ``n_save``
            (before any simulation).
    """
    start = time.perf_counter()
    _check_run_args(t_final, n_save)
    path = check_out_dir("out_dir", out_dir)
    robot = Robot.paper_printed() if printed_stiffness else Robot.paper()
    maneuver = Maneuver.paper()
    trajs, seconds = run_experiments(robot, maneuver, t_final=t_final, n_save=n_save,
                                     progress=progress)
    summary = summarize(robot, maneuver, trajs, seconds, t_final=t_final, n_save=n_save)
    t_fig = time.perf_counter()
    summary["figures"] = _write_figures(path, robot, trajs, summary, progress)
    summary["figure_time_s"] = time.perf_counter() - t_fig
    summary["wall_time_s"] = time.perf_counter() - start
    with open(path / "summary.json", "w") as fh:
        json.dump(summary, fh, indent=2)
        fh.write("\n")
    (path / "summary.md").write_text(_markdown(summary))
    return summary

