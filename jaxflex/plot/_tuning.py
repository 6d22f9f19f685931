"""Figures of a tuning run: the loss history and the maneuver before and after tuning.

Each function returns a ``matplotlib.figure.Figure`` (nothing is shown or saved here).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

_TERMS = ("tracking", "elastic", "effort", "limit", "terminal", "tip")


def _figure(**kwargs):
    from matplotlib.figure import Figure

    return Figure(**kwargs)


def plot_loss_history(history: Sequence[Mapping], *, baseline: Sequence[float] | None = None,
                      baseline_label: str = "random search (best so far)", title: str = ""):
    """Loss and its terms per step (log scale), and the gradient norm.

    Args:
        history: rows with ``step``, ``loss``, the terms (``tracking``, ``elastic``,
            ``effort``, ``limit``, ``terminal``, ``tip``) and ``grad_norm`` (history.csv's rows).
        baseline: optional best-so-far loss of another tuner per evaluation (e.g. the
            random search), drawn against the same x axis.
        title: figure title.

    Returns:
        The Figure (two axes: losses, gradient norm).
    """
    fig = _figure(figsize=(8, 6), layout="constrained")
    ax, ax_g = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    steps = np.array([r["step"] for r in history], dtype=float)
    loss = np.array([r["loss"] for r in history], dtype=float)
    ax.semilogy(steps, loss, "k-", lw=2, label="loss (batch mean)")
    for name in _TERMS:
        if history and name in history[0]:
            vals = np.array([r[name] for r in history], dtype=float)
            if np.any(vals > 0):
                ax.semilogy(steps, np.where(vals > 0, vals, np.nan), lw=1, label=name)
    if baseline is not None:
        b = np.asarray(baseline, dtype=float)
        ax.semilogy(np.arange(1, b.size + 1), b, "k--", lw=1.5, label=baseline_label)
    ax.set_ylabel("loss / weighted term")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(True, which="both", alpha=0.3)
    if title:
        ax.set_title(title)
    gnorm = np.array([r.get("grad_norm", np.nan) for r in history], dtype=float)
    ax_g.semilogy(steps, gnorm, "C0-")
    skipped = np.array([r.get("skipped", 0) for r in history], dtype=bool)
    if np.any(skipped):
        ax_g.plot(steps[skipped], np.ones(skipped.sum()), "rx", label="skipped update")
        ax_g.legend(fontsize=8)
    ax_g.set_ylabel("|gradient|")
    ax_g.set_xlabel("step")
    ax_g.grid(True, which="both", alpha=0.3)
    return fig


def plot_maneuver_comparison(before, after, *, labels: tuple[str, str] = ("paper gains", "tuned"),
                             t_switch: tuple[float, float] | None = None, title: str = ""):
    """The maneuver under two controllers: tracking error, tip deflections, inputs.

    Args:
        before, after: :class:`jaxflex.Trajectory` (or anything with ``ts``, ``y``,
            ``y_ref``, ``tip_deflection`` and ``u``).
        labels: legend labels of the two runs.
        t_switch: the two switching times, s, drawn as vertical lines (default: read
            from the trajectories' ``t_switch`` when they have one).
        title: figure title.

    Returns:
        The Figure (three axes: ``|y - y_r|``, tip deflections, ``max_k |u_k|`` per group).
    """
    fig = _figure(figsize=(9, 8), layout="constrained")
    ax_e, ax_w, ax_u = fig.subplots(3, 1, sharex=True)
    if t_switch is None:
        t_switch = tuple(float(getattr(tr, "t_switch", np.nan)) for tr in (before, after))
    for k, (tr, lab, ls) in enumerate(zip((before, after), labels, ("--", "-"))):
        ts = np.asarray(tr.ts)
        err = np.linalg.norm(np.asarray(tr.y) - np.asarray(tr.y_ref), axis=1)
        ax_e.semilogy(ts, np.maximum(err, 1e-16), ls, color=f"C{k}", label=lab)
        tips = np.asarray(tr.tip_deflection)
        for i in range(tips.shape[1]):
            ax_w.plot(ts, tips[:, i], ls, color=f"C{k}", alpha=1.0 - 0.35 * i,
                      label=f"{lab}, link {i + 1}")
        u = np.abs(np.asarray(tr.u))
        p = np.asarray(tr.y).shape[1]
        ax_u.plot(ts, u[:, :2].max(axis=1), ls, color=f"C{k}", label=f"{lab}: thrust (N)")
        ax_u.plot(ts, u[:, 2:p].max(axis=1), ls, color=f"C{k}", alpha=0.6,
                  label=f"{lab}: joint torques (N m)")
        if u.shape[1] > p:
            ax_u.plot(ts, u[:, p:].max(axis=1), ls, color=f"C{k}", alpha=0.3,
                      label=f"{lab}: link actuators (N m)")
        t_s = t_switch[k]
        if np.isfinite(t_s):
            for ax in (ax_e, ax_w, ax_u):
                ax.axvline(t_s, color=f"C{k}", lw=0.8, ls=":")
    ax_e.set_ylabel("|y - y_r| (m, rad)")
    ax_w.set_ylabel("tip deflection (m)")
    ax_u.set_ylabel("max |u_k| per group")
    ax_u.set_xlabel("t (s)")
    for ax in (ax_e, ax_w, ax_u):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    if title:
        ax_e.set_title(title)
    return fig


def plot_holdout_histograms(per_sample: Mapping[str, Mapping[str, np.ndarray]], *,
                            title: str = ""):
    """Histograms of the held-out maneuvers, one colour per design (e.g. untuned, tuned).

    Args:
        per_sample: ``tuning.HoldoutResult.per_sample``: per design, ``loss``,
            ``status``, ``settling_time``, ``tip_settling_time``, ``peak_tip`` and
            ``peak_u`` (n, m). The
            panel of peak inputs shows each sample's largest peak relative to the first
            design's median peak of that input.
        title: figure title.

    Returns:
        The Figure (six axes: loss, settling time, tip settling time, peak tip
        deflection, relative peak input, and the fraction settled over time). Only
        the samples that every design simulated are drawn.
    """
    names = list(per_sample)
    ok = np.ones(np.shape(per_sample[names[0]]["status"]), dtype=bool)
    for rows in per_sample.values():
        ok &= np.asarray(rows["status"]) == 0
    fig = _figure(figsize=(14, 6.5), layout="constrained")
    axes = fig.subplots(2, 3).ravel()
    ref_u = np.median(np.asarray(per_sample[names[0]]["peak_u"])[ok], axis=0)
    ref_u = np.where(ref_u > 0, ref_u, 1.0)
    panels = [
        ("loss", "loss (tuner's objective)", True, lambda r: np.asarray(r["loss"])),
        ("settling_time", "settling time [s]", False, lambda r: np.asarray(r["settling_time"])),
        ("tip_settling_time", "tip settling time [s]", False,
         lambda r: np.asarray(r.get("tip_settling_time", np.full(len(r["status"]), np.nan)))),
        ("peak_tip", "peak tip deflection [mm]", True,
         lambda r: 1e3 * np.asarray(r["peak_tip"])),
        ("peak_u", f"largest peak |u_k| / {names[0]} median", True,
         lambda r: np.max(np.asarray(r["peak_u"]) / ref_u, axis=1)),
    ]
    for ax, (_, label, log, get) in zip(axes, panels):
        values = {name: get(per_sample[name])[ok] for name in names}
        finite = np.concatenate([v[np.isfinite(v)] for v in values.values()])
        if finite.size == 0:
            ax.set_title(f"{label}: no finite value")
            continue
        lo, hi = finite.min(), finite.max()
        if log and lo > 0:
            bins = np.geomspace(lo, hi if hi > lo else lo * 1.01, 30)
            ax.set_xscale("log")
        else:
            bins = np.linspace(lo, hi if hi > lo else lo + 1e-9, 30)
        for name, v in values.items():
            n_inf = int(np.sum(~np.isfinite(v)))
            tag = f" ({n_inf} never settle)" if n_inf else ""
            ax.hist(v[np.isfinite(v)], bins=bins, alpha=0.55,
                    label=f"{name}: median {np.median(v):.3g}{tag}")
        ax.set_xlabel(label)
        ax.set_ylabel("maneuvers")
        ax.legend(fontsize=8)
    _plot_settled_fraction(axes[len(panels)], per_sample, ok)
    fig.suptitle(title or f"held-out maneuvers ({int(ok.sum())} compared)")
    return fig


def _plot_settled_fraction(ax, per_sample, ok) -> None:
    """The fraction of the compared maneuvers settled by each time, per design: the tips
    alone (solid) and every output with the tips (dashed)."""
    for k, (name, rows) in enumerate(per_sample.items()):
        for key, style in (("tip_settling_time", "-"), ("settling_time", "--")):
            if key not in rows or not ok.any():
                continue
            t = np.sort(np.asarray(rows[key])[ok])
            frac = np.arange(1, t.size + 1) / t.size
            finite = np.isfinite(t)
            ax.step(t[finite], frac[finite], style, where="post", color=f"C{k}",
                    label=f"{name}, {'tips' if key.startswith('tip') else 'all outputs'}")
    ax.axhline(0.95, color="0.5", lw=0.8, ls=":")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("fraction settled")
    ax.set_ylim(0, 1.02)
    ax.legend(fontsize=7)
