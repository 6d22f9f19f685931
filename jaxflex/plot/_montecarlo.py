"""Plots of a Monte Carlo result: metric histograms, tip-deflection envelopes, scatter.

Every function returns a :class:`matplotlib.figure.Figure` built without pyplot (no
global figure state; save it with ``fig.savefig(path)``; a notebook displays it).
Only the successful samples enter the statistics; failed ones are counted in the
titles (and marked in the scatter plots).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.figure import Figure

from .._metrics import metric_names
from .._montecarlo import MonteCarloResult, perturbations

_UNITS = {
    "max_tracking_error": "m | rad",
    "final_error": "m | rad",
    "settling_time": "s",
    "tip_settling_time": "s",
    "peak_tip_deflection": "m",
    "residual_energy": "J",
    "peak_input": "N | N m",
    "control_energy": "N² s",
}


def _default_metrics(names: Sequence[str]) -> list[str]:
    keep = [n for n in names if n.startswith("peak_tip_deflection")]
    keep += [n for n in ("settling_time", "tip_settling_time", "residual_energy",
                         "control_energy") if n in names]
    keep += [n for n in names if n.startswith("max_tracking_error")][:2]
    return keep


def _grid(k: int, width: float = 3.4, height: float = 2.6):
    cols = min(3, k)
    rows = -(-k // cols)
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes[k:]:
        ax.set_visible(False)
    return fig, axes[:k]


def _check_result(result):
    if not isinstance(result, MonteCarloResult):
        raise ValueError(f"result = {type(result).__name__}; expected a MonteCarloResult")


def plot_metric_histograms(result: MonteCarloResult, metrics: Sequence[str] | None = None,
                           *, bins: int = 30) -> Figure:
    """Histograms of metric components over the successful samples.

    Args:
        result: a :func:`jaxflex.monte_carlo` result.
        metrics: component names as in ``results.npz`` (e.g. ``"settling_time"``,
            ``"peak_tip_deflection[link1]"``, ``"peak_input[T2]"``); default the tip
            peaks, settling time, residual and control energy and two tracking errors.
        bins: histogram bins.

    Returns:
        The figure, one panel per metric (median and 5–95% marked).

    Raises:
        ValueError: an unknown metric name.
    """
    _check_result(result)
    table = metric_names(result.metrics, result.robot)
    names = _default_metrics(list(table)) if metrics is None else list(metrics)
    for name in names:
        if name not in table:
            raise ValueError(f"metric {name!r} is unknown; expected one of {sorted(table)}")
    ok = result.ok
    fig, axes = _grid(len(names))
    for ax, name in zip(axes, names):
        v = table[name][ok]
        finite = v[np.isfinite(v)]
        if finite.size:
            ax.hist(finite, bins=bins, color="tab:blue", alpha=0.8)
            lo, med, hi = np.percentile(finite, [5, 50, 95])
            ax.axvline(med, color="k", lw=1.2, label=f"median {med:.3g}")
            ax.axvspan(lo, hi, color="tab:orange", alpha=0.15, label="5–95%")
            ax.legend(fontsize=7, loc="upper right")
        else:
            ax.text(0.5, 0.5, "no finite value", ha="center", va="center",
                    transform=ax.transAxes, fontsize=8, color="0.4")
        base = name.split("[")[0]
        ax.set_xlabel(f"{name} ({_UNITS.get(base, '')})", fontsize=8)
        ax.set_ylabel("samples", fontsize=8)
        extra = []
        if np.isinf(v).any():
            extra.append(f"{int(np.isinf(v).sum())} never settled" if base.endswith("settling_time")
                         else f"{int(np.isinf(v).sum())} inf")
        if (~ok).any():
            extra.append(f"{int((~ok).sum())} failed")
        ax.set_title(", ".join(extra) if extra else f"{int(ok.sum())} samples", fontsize=8)
        ax.tick_params(labelsize=7)
    fig.suptitle(f"Monte Carlo metrics: {result.n} samples, seed {result.seed}", fontsize=10)
    return fig


def plot_tip_envelope(result: MonteCarloResult,
                      percentiles: Sequence[float] = (5, 25, 50, 75, 95)) -> Figure:
    """Percentile bands of every link's tip deflection over time (successful samples).

    Args:
        result: a result run with ``save_tips=True`` (the default).
        percentiles: an odd number of increasing percentiles; the middle one is drawn as
            a line, the pairs around it as nested bands (default 5/25/50/75/95).

    Returns:
        The figure, one panel per link (mm against s).
    """
    _check_result(result)
    if result.tip_deflection is None:
        raise ValueError("result has no tip deflections (it was run with save_tips=False)")
    q = np.asarray(percentiles, dtype=float)
    if q.ndim != 1 or q.size % 2 == 0 or np.any(np.diff(q) <= 0) or q.min() < 0 or q.max() > 100:
        raise ValueError(f"percentiles = {percentiles!r}; expected an odd number of increasing "
                         "values in [0, 100]")
    tips = np.asarray(result.tip_deflection)[result.ok]  # (k, T, N)
    ts = np.asarray(result.ts)
    N = tips.shape[-1] if tips.size else np.asarray(result.tip_deflection).shape[-1]
    fig = Figure(figsize=(7.0, 2.4 * N), layout="constrained")
    axes = fig.subplots(N, 1, squeeze=False, sharex=True).ravel()
    half = q.size // 2
    for i, ax in enumerate(axes):
        if tips.shape[0]:
            bands = np.percentile(1e3 * tips[:, :, i], q, axis=0)  # (len(q), T)
            for k in range(half):
                alpha = 0.15 + 0.25 * k / max(half - 1, 1)
                ax.fill_between(ts, bands[k], bands[-1 - k], color="tab:blue", alpha=alpha,
                                lw=0, label=f"{q[k]:g}–{q[-1 - k]:g}%")
            ax.plot(ts, bands[half], color="k", lw=1.0, label=f"{q[half]:g}% (median)")
        ax.set_ylabel(f"tip {i + 1} (mm)", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        if i == 0:
            ax.legend(fontsize=7, loc="upper right", ncol=half + 1)
    axes[-1].set_xlabel("t (s)", fontsize=8)
    fig.suptitle(f"Tip deflection envelope: {int(result.ok.sum())} of {result.n} samples",
                 fontsize=10)
    return fig


def plot_metric_scatter(result: MonteCarloResult,
                        metric: str = "peak_tip_deflection[link1]",
                        perturbation_names: Sequence[str] | None = None,
                        *, max_panels: int = 12) -> Figure:
    """A metric against each perturbation (one panel per varied input).

    Failed samples are drawn as red crosses on the lower edge of each panel.

    Args:
        result: a :func:`jaxflex.monte_carlo` result.
        metric: a metric component name (see :func:`plot_metric_histograms`).
        perturbation_names: which inputs (keys of :func:`jaxflex.perturbations`);
            default every varied one, up to ``max_panels``.
        max_panels: cap on the number of panels.

    Returns:
        The figure.
    """
    _check_result(result)
    table = metric_names(result.metrics, result.robot)
    if metric not in table:
        raise ValueError(f"metric {metric!r} is unknown; expected one of {sorted(table)}")
    pert = perturbations(result)
    if perturbation_names is None:
        names = list(pert)[:max_panels]
    else:
        names = list(perturbation_names)
        for name in names:
            if name not in pert:
                raise ValueError(f"perturbation {name!r} is unknown or constant; expected one "
                                 f"of {sorted(pert)}")
    if not names:
        raise ValueError("no input varies across the samples: nothing to scatter against")
    y = table[metric]
    ok = result.ok & np.isfinite(y)
    fig, axes = _grid(len(names), 2.8, 2.3)
    for ax, name in zip(axes, names):
        x = pert[name]
        ax.scatter(x[ok], y[ok], s=6, alpha=0.6, color="tab:blue")
        bad = ~result.ok
        if bad.any():
            ylo = np.min(y[ok]) if ok.any() else 0.0
            ax.scatter(x[bad], np.full(bad.sum(), ylo), marker="x", color="tab:red", s=14,
                       label=f"{int(bad.sum())} failed")
            ax.legend(fontsize=6)
        if ok.sum() > 2 and np.ptp(x[ok]) > 0:
            r = np.corrcoef(x[ok], y[ok])[0, 1]
            ax.set_title(f"r = {r:+.2f}", fontsize=8)
        rel = name.split("[")[0] in ("platform_mass", "link_mass", "EI", "payload_mass")
        ax.set_xlabel(name + (" (relative)" if rel else ""), fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel(metric, fontsize=8)
    fig.suptitle(f"{metric} against the perturbations ({result.n} samples)", fontsize=10)
    return fig
