"""Flight plots a researcher can read: the margin of an attitude no tilt can hold is drawn outside
(not at 0), rotor tilts are unwrapped, equal x/y setpoints both visible, and near |pitch| = 90 deg the
attitude plot leads with the tilt angle and the quaternion."""

from __future__ import annotations

import math

import numpy as np

from tiltsil.logs import plots
from tiltsil.logs.flight_data import SLICES, FlightData
from tiltsil.logs.transit_figures import PathSegment


def _data(n=200, pitch_deg=10.0):
    d = FlightData(n)
    t = np.arange(n) * 0.02
    for k in range(n):
        r = d.row()
        r[:] = 0.0
        r[SLICES["t"]] = t[k]
        r[SLICES["pos"]] = (t[k], t[k], -5.0)
        r[SLICES["pos_sp"]] = (4.0, 4.0, -5.0)
        r[SLICES["euler"]] = (0.0, math.radians(pitch_deg) * min(1.0, t[k]), 0.0)
        r[SLICES["euler_ref"]] = (0.0, math.radians(pitch_deg), 0.0)
        r[SLICES["tilt"]] = ((170.0 + 40.0 * t[k] / t[-1] + 180.0) % 360.0 - 180.0,) * 4  # crosses +-180
        r[SLICES["margin"]] = np.nan
        r[SLICES["step"]] = 0
    d.raw[50:60, SLICES["margin"].start] = -np.inf  # chi = inf: outside
    d.raw[100:110, SLICES["margin"].start] = 0.01
    return d


def _figs(monkeypatch, d, **kw):
    figs = {}

    def keep(fig, path, **_):
        figs[path.name] = fig
        return path

    monkeypatch.setattr(plots, "save_png", keep)
    plots.make_plots(d, "/tmp/unused-plots", "m", **kw)
    return figs


def test_unwrap_keeps_nan_rows_and_removes_the_360_jump():
    a = np.array([[170.0], [np.nan], [179.0], [-179.0], [-170.0]])
    u = plots.unwrap_deg(a)
    assert np.isnan(u[1, 0]) and np.allclose(u[[0, 2, 3, 4], 0], [170.0, 179.0, 181.0, 190.0])


def test_outside_margin_drawn_outside_and_tilts_unwrapped(monkeypatch):
    figs = _figs(monkeypatch, _data(), segments=[PathSegment(0, "goto", (0, 0, -5), (4, 4, -5))])
    inputs = figs["m_inputs.png"]
    ax_tilt, ax_m = inputs.axes[1], inputs.axes[2]
    tilt = ax_tilt.get_lines()[0].get_ydata()
    assert np.max(np.abs(np.diff(tilt))) < 5.0 and tilt[-1] > 180.0  # continuous through 180 deg
    outside = next(ln for ln in ax_m.get_lines() if ln.get_label().startswith("outside, margin −∞"))
    assert outside.get_transform() is not ax_m.transData  # drawn at the axis' bottom edge, not at margin 0
    assert np.allclose(outside.get_ydata(), 0.02)
    assert ax_m.get_ylim()[0] < 0.0 < ax_m.get_ylim()[1]
    pos = figs["m_position.png"]
    ax = pos.axes[0]
    sx = next(ln for ln in ax.get_lines() if ln.get_label() == "x setpoint")
    sy = next(ln for ln in ax.get_lines() if ln.get_label() == "y setpoint")
    assert np.array_equal(sx.get_ydata(), sy.get_ydata())  # the same values ...
    assert sx.get_linewidth() > sy.get_linewidth() and sx._dash_pattern != sy._dash_pattern  # ... both visible
    assert len(pos.axes) == 3 and "off the straight path" in pos.axes[2].get_ylabel()


def test_near_pitch_90_the_attitude_plot_leads_with_tilt_and_quaternion(monkeypatch):
    att = _figs(monkeypatch, _data(pitch_deg=90.0))["m_attitude.png"]
    assert "tilt from vertical" in att.axes[0].get_ylabel() and "quaternion" in att.axes[1].get_ylabel()
    assert "Euler" in att.axes[3].get_ylabel()
    att = _figs(monkeypatch, _data(pitch_deg=40.0))["m_attitude.png"]
    assert "Euler" in att.axes[0].get_ylabel()
