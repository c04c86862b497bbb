"""Fig. 1: an image whose colours are the colour bar's (no overlay recolours it: the largest square
is an outline), tilt-infeasible attitudes in their own colour, the vehicle's limit on the colour bar."""

import numpy as np
from matplotlib.colors import to_rgba
from matplotlib.lines import Line2D

from tiltsil.allocator import plots
from tiltsil.allocator.envelope import summarize
from tiltsil.config import load_vehicle


def test_fig1_tilt_infeasible_is_its_own_colour_and_the_square_an_outline():
    s = summarize(load_vehicle("inhouse_hw"))
    assert (~np.isfinite(s.grid.chi)).any()  # the upward-only vehicle has tilt-infeasible attitudes
    fig = plots.fig_envelope(s)
    ax, cax = fig.axes[0], fig.axes[1]
    legend = {t.get_text(): h for t, h in zip(ax.get_legend().get_texts(), ax.get_legend().legend_handles)}
    tilt = next(h for k, h in legend.items() if k.startswith("tilt-infeasible"))
    square = next(h for k, h in legend.items() if k.startswith("largest square"))
    (img,) = ax.images  # the chi map: one image, opaque, nothing filled over it
    assert img.get_alpha() in (None, 1.0) and not ax.patches
    assert isinstance(square, Line2D)
    low = img.cmap(0.0)
    c = to_rgba(tilt.get_facecolor())
    assert np.linalg.norm(np.subtract(c[:3], low[:3])) > 0.3
    assert np.allclose(to_rgba(img.cmap.get_bad())[:3], c[:3])  # the chi = inf cells are drawn in the legend's colour
    assert np.linalg.norm(np.subtract(c[:3], to_rgba(square.get_color())[:3])) > 0.3
    labels = [t.get_text() for t in cax.get_yticklabels()]
    assert f"limit {s.grid.limit:g}" in labels
    assert getattr(fig, "tiltsil_fixed_layout", False)  # drawn once when saved (no bbox_inches="tight" second pass)
