"""The in-flight display of ``tiltsil mission run`` (rich, on stderr).

One panel, refreshed at most ``refresh_hz`` times per second of wall time (display only: the
mission logic never waits on it): phase and step, attitude and position error, per-rotor
thrust ratio and tilt (from the autopilot's actuator outputs), saturation events and the
current envelope margin. Without a terminal (or with ``--json``) it prints only the events,
one line each (``t = 12.34 s  steps[1] takeoff: done ...``), which scripts and tests can wait for.
"""

from __future__ import annotations

import math
import sys
import time


class LiveDisplay:
    def __init__(self, title: str, *, live: bool | None = None, quiet: bool = False, refresh_hz: float = 5.0, stream=None):
        self.stream = stream or sys.stderr
        self.title = title
        self.quiet = quiet
        self.live_on = (self.stream.isatty() if live is None else live) and not quiet
        self.period = 1.0 / refresh_hz
        self._next = 0.0
        self._live = None
        self.events: list[str] = []
        self.saturation_events = 0
        self.state: dict = {}

    def __enter__(self) -> "LiveDisplay":
        if self.live_on:
            from rich.console import Console
            from rich.live import Live

            self._live = Live(self._render(), console=Console(file=self.stream), refresh_per_second=4, transient=False)
            self._live.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._live is not None:
            self._live.update(self._render())
            self._live.stop()
            self._live = None

    def event(self, time_us: int, text: str) -> None:
        line = f"t = {time_us * 1e-6:7.2f} s  {text}"
        self.events.append(line)
        if self._live is None and not self.quiet:
            print(line, file=self.stream, flush=True)

    def update(self, **state) -> None:
        self.state.update(state)
        if self._live is None:
            return
        now = time.monotonic()
        if now >= self._next:
            self._next = now + self.period
            self._live.update(self._render())

    def _render(self):
        from rich.console import Group
        from rich.table import Table

        s = self.state
        head = Table.grid(padding=(0, 2))
        head.add_row(f"[bold]{self.title}[/]", f"phase [cyan]{s.get('phase', '-')}[/]", f"step {s.get('step', '-')}",
                     f"t = {s.get('t_s', 0.0):.2f} s")
        head.add_row(f"attitude error {_f(s.get('att_err_deg'))} deg", f"position error {_f(s.get('pos_err_m'))} m",
                     f"envelope margin {_f(s.get('margin'))}", f"saturation events {self.saturation_events}")
        rot = Table(title=f"rotors ({s.get('actuator_source', 'no actuator telemetry yet')})", expand=False)
        rot.add_column("rotor")
        rot.add_column("thrust / F_max", justify="right")
        rot.add_column("tilt deg", justify="right")
        thr = s.get("thrust_ratio") or [float("nan")] * 4
        tilt = s.get("tilt_deg") or [float("nan")] * 4
        for i in range(4):
            style = "bold red" if thr[i] >= 0.995 else ""
            rot.add_row(str(i + 1), f"[{style}]{_f(thr[i])}[/]" if style else _f(thr[i]), _f(tilt[i], 1))
        ev = "\n".join(self.events[-6:])
        return Group(head, rot, ev)


def _f(v, nd: int = 3) -> str:
    if v is None:
        return "-"
    try:
        v = float(v)
    except (TypeError, ValueError):
        return str(v)
    return f"{v:.{nd}f}" if math.isfinite(v) else "-"
