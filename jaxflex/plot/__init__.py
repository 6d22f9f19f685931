"""Plotting: every figure of ``reproduce``, ``montecarlo``, ``tune`` and ``animate``.

Each function takes results (a :class:`jaxflex.Trajectory`, a Monte Carlo result, a
tuning history, ...) and returns a ``matplotlib.figure.Figure`` (or an animation),
so figures can be composed, restyled and saved by the caller. The notebook explorer
(:func:`jaxflex.explore`, ``_explore.py``: widgets around these drawings) lives here
too, loaded only when it is called, since it needs ipywidgets. The library itself
never imports this package.
"""

from ._animate import animate as animate
from ._montecarlo import plot_metric_histograms as plot_metric_histograms
from ._montecarlo import plot_metric_scatter as plot_metric_scatter
from ._montecarlo import plot_tip_envelope as plot_tip_envelope
from ._reproduce import plot_eigenvalues as plot_eigenvalues
from ._reproduce import plot_inputs as plot_inputs
from ._reproduce import plot_outputs as plot_outputs
from ._reproduce import plot_snapshots as plot_snapshots
from ._reproduce import plot_tip_deflections as plot_tip_deflections
from ._tuning import plot_holdout_histograms as plot_holdout_histograms
from ._tuning import plot_loss_history as plot_loss_history
from ._tuning import plot_maneuver_comparison as plot_maneuver_comparison
