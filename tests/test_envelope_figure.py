"""Fig. 1: tilt-infeasible attitudes have their own colour, distinct from low chi and the square."""

import numpy as np
from matplotlib.colors import to_rgba

from tiltsil.allocator import plots
from tiltsil.allocator.envelope import summarize
from tiltsil.config import load_vehicle


def test_fig1_tilt_infeasible_is_its_own_colour():
    s = summarize(load_vehicle("inhouse_hw"))
    assert (~np.isfinite(s.grid.chi)).any()  # the upward-only vehicle has tilt-infeasible attitudes
    fig = plots.fig_envelope(s)
    ax = fig.axes[0]
    legend = {t.get_text(): h for t, h in zip(ax.get_legend().get_texts(), ax.get_legend().legend_handles)}
    tilt = next(h for k, h in legend.items() if k.startswith("tilt-infeasible"))
    square = next(h for k, h in legend.items() if k.startswith("largest square"))
    mesh = ax.collections[0]  # the chi map
    low = mesh.cmap(0.0)
    c = to_rgba(tilt.get_facecolor())
    assert np.linalg.norm(np.subtract(c[:3], low[:3])) > 0.3
    assert np.linalg.norm(np.subtract(c[:3], to_rgba(square.get_facecolor())[:3])) > 0.3
